"""Every subcommand's --help works, in-process and through the installed console script."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from service.entry import build_parser, main


def subcommands() -> list[str]:
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_expected_subcommands() -> None:
    assert {"train", "evaluate"} <= set(subcommands())


@pytest.mark.parametrize("command", subcommands())
def test_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: shapdrive {command}")


def test_console_script() -> None:
    exe = Path(sys.executable).with_name("shapdrive")
    assert exe.is_file(), "the shapdrive console script is not installed beside python"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=True).stdout
    for command in subcommands():
        assert command in out


def test_bad_policy_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--policy", "nonsense", "--episodes", "1"]) == 2
    assert "unknown policy 'nonsense'" in capsys.readouterr().err


def test_verbose_shows_the_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    """With ``-v`` an error prints where it was raised, then the same one-line message;
    without it, the line alone."""
    argv = ["-v", "evaluate", "--policy", "nonsense", "--episodes", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    line = "shapdrive evaluate: error: unknown policy 'nonsense'"
    assert "Traceback (most recent call last):" in err
    assert err.rstrip().splitlines()[-1].startswith(line)
    assert main([a for a in argv if a != "-v"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith(line)


ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("command", ["record", "analyze"])
def test_executor_flags_are_checked_before_any_work(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A Ray address nobody answers fails in seconds with what to do, and writes nothing;
    an address without ``--executor ray`` is refused."""
    args = (
        ["record", "--model", str(ROOT / "data/models/dqn_paper.zip"), "--drives", "1"]
        if command == "record"
        else ["analyze", str(ROOT / "data/drives/sample.mcap"), "--episodes", "0"]
    )
    out = tmp_path / "out"
    assert (
        main([*args, "--out", str(out), "--executor", "ray", "--ray-address", "127.0.0.1:1"]) == 2
    )
    err = capsys.readouterr().err
    assert "no Ray cluster answers at --ray-address 127.0.0.1:1" in err and "ray start" in err
    assert not out.exists() or not any(out.iterdir())
    assert main([*args, "--out", str(out), "--ray-address", "127.0.0.1:1"]) == 2
    assert "--ray-address needs --executor ray" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--shap-target-se", "-0.1"], "--shap-target-se must be a positive number"),
        (["--shap-target-se", "nan"], "--shap-target-se must be a positive number"),
        (["--shap-estimator", "kernel"], "choose from 'row-permutation', 'permutation'"),
    ],
)
def test_bad_shap_flags_are_clear_and_write_nothing(
    tiny_recording: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    flags: list[str],
    message: str,
) -> None:
    argv = ["analyze", str(tiny_recording), "--out", str(tmp_path / "analysis"), *flags]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own refusal of a choice
        code = e.code
    assert code == 2 and message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())

"""The flags generated from the configs (infra.flags) are the flags the commands had when
they were written by hand: names, defaults, choices, arity and metavars; they build the
same configs; the manifest's ``flags`` are the same; and each flag is defined once."""

from __future__ import annotations

import argparse
import ast
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from infra.flags import from_args
from service.entry import build_parser

ROOT = Path(__file__).resolve().parents[1]

# (default, choices, nargs, required, metavar, kind) of every argument, keyed by its first
# option string (a positional by its name), as the hand-written parsers had them, except:
# train --gamma's default is None (the algorithm's: Table I's 0.5 for DQN), demo --out's
# is Path("out/demo") (it was the string), and demo --cors-origin has a metavar (it was
# hidden, like demo --api-key and --log-level, which now show their help).
EXPECTED: dict[str, dict[str, tuple]] = {
    "analyze": {
        "inputs": (None, None, "+", True, "INPUT", "store"),
        "--out": (None, None, None, True, None, "store"),
        "--background": ("100", None, None, False, "SPEC", "store"),
        "--seed": (0, None, None, False, None, "store"),
        "--shap": ("auto", ("auto", "exact", "sampled", "groups"), None, False, None, "store"),
        "--groups": (None, None, None, False, "NAME=F1+F2,...", "store"),
        "--shap-tolerance": (0.01, None, None, False, "X", "store"),
        "--shap-rounds": (64, None, None, False, "N", "store"),
        "--shap-estimator": (
            "row-permutation",
            ("row-permutation", "permutation"),
            None,
            False,
            None,
            "store",
        ),
        "--shap-target-se": (None, None, None, False, "X", "store"),
        "--select-share": (0.05, None, None, False, "X", "store"),
        "--trees": (100, None, None, False, None, "store"),
        "--max-depth": (8, None, None, False, None, "store"),
        "--episodes": (100, None, None, False, None, "store"),
        "--viper": (True, None, 0, False, None, "negatable"),
        "--viper-iterations": (5, None, None, False, None, "store"),
        "--viper-rollouts": (8, None, None, False, None, "store"),
        "--viper-depth": (6, None, None, False, None, "store"),
        "--viper-depth-sweep": (True, None, 0, False, None, "negatable"),
        "--outcomes": ("crashes", None, None, False, "crashes|all|none|N", "store"),
        "--outcome-importance": (0, None, None, False, "K", "store"),
        "--scene-shap": ("crashes", None, None, False, "crashes|all|none|N", "store"),
        "--scene-players": (8, None, None, False, "K", "store"),
        "--workers": (2, None, None, False, None, "store"),
        "--executor": ("local", ("local", "ray"), None, False, None, "store"),
        "--ray-address": (None, None, None, False, "ADDR", "store"),
        "--timelines": (10, None, None, False, "all|none|N", "store"),
        "--allow-class": (None, None, None, False, "CLASS_PATH", "append"),
        "--overwrite": (False, None, 0, False, None, "switch"),
    },
    "compare": {
        "a": (None, None, None, True, "ANALYSIS_A", "store"),
        "b": (None, None, None, True, "ANALYSIS_B", "store"),
        "--out": (None, None, None, True, None, "store"),
    },
    "demo": {
        "--out": (Path("out/demo"), None, None, False, None, "store"),
        "--episodes": (100, None, None, False, None, "store"),
        "--drives": (40, None, None, False, None, "store"),
        "--no-serve": (False, None, 0, False, None, "switch"),
        "--host": ("127.0.0.1", None, None, False, None, "store"),
        "--port": (8000, None, None, False, None, "store"),
        "--api-key": (None, None, None, False, None, "store"),
        "--cors-origin": (None, None, None, False, "ORIGIN", "append"),
        "--trusted-host": (None, None, None, False, "NAME", "append"),
        "--log-level": ("warning", None, None, False, None, "store"),
    },
    "drives": {
        "inputs": (None, None, "+", True, "DIR", "store"),
    },
    "evaluate": {
        "--policy": (None, None, "+", True, None, "store"),
        "--episodes": (100, None, None, False, None, "store"),
        "--seed": (0, None, None, False, None, "store"),
        "--workers": (2, None, None, False, None, "store"),
        "--target-speeds": (None, None, None, False, None, "store"),
        "--env": ("car-following-v0", None, None, False, "ENV_ID", "store"),
        "--env-config": (None, None, None, False, "JSON|@FILE", "store"),
        "--set": (None, None, None, False, "KEY=JSON", "append"),
        "--json": (None, None, None, False, None, "store"),
        "--markdown": (None, None, None, False, None, "store"),
        "--allow-class": (None, None, None, False, "CLASS_PATH", "append"),
        "--policy-code": (None, None, None, False, "MODULE_OR_FILE", "append"),
    },
    "record": {
        "--model": (None, None, None, True, None, "store"),
        "--env": (None, None, None, False, "ENV_ID", "store"),
        "--env-config": (None, None, None, False, "JSON|@FILE", "store"),
        "--set": (None, None, None, False, "KEY=JSON", "append"),
        "--drives": (40, None, None, False, None, "store"),
        "--seed": (0, None, None, False, None, "store"),
        "--out": (None, None, None, True, None, "store"),
        "--workers": (None, None, None, False, None, "store"),
        "--executor": ("local", ("local", "ray"), None, False, None, "store"),
        "--ray-address": (None, None, None, False, "ADDR", "store"),
        "--epsilon": (0.0, None, None, False, None, "store"),
        "--name": (None, None, None, False, None, "store"),
        "--overwrite": (False, None, 0, False, None, "switch"),
        "--allow-class": (None, None, None, False, "CLASS_PATH", "append"),
    },
    "recover": {
        "files": (None, None, "+", True, "FILE.mcap.part", "store"),
        "--remove-part": (False, None, 0, False, None, "switch"),
    },
    "serve": {
        "--analysis": (None, None, None, True, None, "store"),
        "--host": ("127.0.0.1", None, None, False, None, "store"),
        "--port": (8000, None, None, False, None, "store"),
        "--api-key": (None, None, None, False, None, "store"),
        "--cors-origin": (None, None, None, False, "ORIGIN", "append"),
        "--trusted-host": (None, None, None, False, "NAME", "append"),
        "--compare-with": (None, None, None, False, "DIR", "store"),
        "--log-level": ("warning", None, None, False, None, "store"),
    },
    "timeline": {
        "analysis": (None, None, None, True, "DIR", "store"),
        "--drive": (None, None, None, False, None, "append"),
        "--out": (None, None, None, False, None, "store"),
        "--overwrite": (False, None, 0, False, None, "switch"),
    },
    "train": {
        "--reward": (None, ("paper", "safe-gap"), None, False, None, "store"),
        "--env": ("car-following-v0", None, None, False, "ENV_ID", "store"),
        "--env-config": (None, None, None, False, "JSON|@FILE", "store"),
        "--timesteps": (50000, None, None, False, None, "store"),
        "--gamma": (None, None, None, False, None, "store"),
        "--seed": (0, None, None, False, None, "store"),
        "--algo": ("dqn", ("dqn", "qrdqn", "ppo", "a2c"), None, False, None, "store"),
        "--envs": (2, None, None, False, None, "store"),
        "--allow-class": (None, None, None, False, "CLASS_PATH", "append"),
        "--out": (None, None, None, True, None, "store"),
    },
    "why": {
        "analysis": (None, None, None, True, "DIR", "store"),
        "--drive": (None, None, None, True, None, "store"),
        "--top": (3, None, None, False, None, "store"),
        "--raw-rule": (False, None, 0, False, None, "switch"),
    },
    "view": {
        "analysis": (None, None, None, True, "DIR", "store"),
        "--drive": (None, None, None, False, None, "store"),
        "--web": (False, None, 0, False, None, "switch"),
        "--port": (9090, None, None, False, None, "store"),
        "--save": (None, None, None, False, "PATH", "store"),
    },
}

KINDS = {
    argparse._StoreAction: "store",
    argparse._StoreTrueAction: "switch",
    argparse._AppendAction: "append",
    argparse.BooleanOptionalAction: "negatable",
}


def command_parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for p in sub.choices.values():
        p.populate()
    return dict(sub.choices)


def arguments(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {
        (a.option_strings[0] if a.option_strings else a.dest): a
        for a in p._actions
        if not isinstance(a, argparse._HelpAction)
    }


def test_the_commands_are_those_expected() -> None:
    assert set(command_parsers()) == set(EXPECTED)


@pytest.mark.parametrize("command", sorted(EXPECTED))
def test_the_flags_are_as_they_were(command: str) -> None:
    args = arguments(command_parsers()[command])
    got = {
        name: (
            a.default,
            tuple(a.choices) if a.choices else None,
            a.nargs,
            a.required,
            a.metavar,
            KINDS[type(a)],
        )
        for name, a in args.items()
    }
    assert got == EXPECTED[command]
    for name, a in args.items():  # the namespace attributes the handlers read
        assert a.dest == (name if not a.option_strings else name[2:].replace("-", "_"))
    if command == "analyze":
        assert args["--viper"].option_strings == ["--viper", "--no-viper"]


@pytest.mark.parametrize("command", sorted(EXPECTED))
def test_each_help_gives_the_default(command: str) -> None:
    for name, a in arguments(command_parsers()[command]).items():
        assert a.help and len(a.help) > 10, name
        if a.default not in (None, False) and not a.required:
            assert "(default: " in a.help, (command, name, a.help)


def parse(argv: list[str] | str) -> argparse.Namespace:
    """The namespace of a command line, given as its words or as shell text."""
    return build_parser().parse_args(shlex.split(argv) if isinstance(argv, str) else argv)


def test_train_config_from_flags() -> None:
    from recorder.cli import TrainOptions
    from recorder.train import TrainConfig

    ns = parse(["train", "--out", "m.zip"])
    assert from_args(TrainConfig, ns) == TrainConfig(reward=None)  # the env's own reward
    assert from_args(TrainOptions, ns).out == Path("m.zip")
    ns = parse(
        "train --out m.zip --env cut-in-v0 --gamma 0.8 --reward safe-gap --timesteps 300 "
        """--seed 4 --envs 1 --env-config '{"lanes_count": 2}'"""
    )
    assert from_args(TrainConfig, ns) == TrainConfig(
        reward="safe-gap",
        total_timesteps=300,
        seed=4,
        gamma=0.8,
        n_envs=1,
        env_config={"lanes_count": 2},
        env_id="cut-in-v0",
    )


def test_evaluate_config_from_flags() -> None:
    from recorder.cli import EnvOverrides, EvaluateOptions
    from recorder.evaluate import EvalConfig

    ns = parse(
        """evaluate --policy idm a.zip --episodes 3 --env-config '{"a": 1, "b": 2}' """
        "--set 'b=[3, 4]' --target-speeds 20,25"
    )
    env = from_args(EnvOverrides, ns).merged(ns.env_config)
    assert env == {"a": 1, "b": [3, 4]}
    assert from_args(EvalConfig, ns, env_config=env) == EvalConfig(episodes=3, env_config=env)
    opts = from_args(EvaluateOptions, ns)
    assert opts.policy == ("idm", "a.zip") and opts.target_speeds == (20.0, 25.0)
    assert from_args(EvalConfig, parse(["evaluate", "--policy", "idm"])) == EvalConfig()


def test_record_config_from_flags() -> None:
    from recorder.record import RecordConfig

    ns = parse(
        "record --model m.zip --out s3://b/d --drives 2 --epsilon 0.1 --name x "
        "--env highway-fast-v0 --overwrite"
    )
    assert ns.workers is None, "the command decides: 1, or the Ray cluster's CPUs"
    assert from_args(RecordConfig, ns, workers=1) == RecordConfig(
        model=Path("m.zip"),
        out="s3://b/d",
        drives=2,
        epsilon=0.1,
        name="x",
        env_id="highway-fast-v0",
        overwrite=True,
    )


def test_analyze_config_from_flags() -> None:
    from analyzer.distill import ForestConfig
    from analyzer.pipeline.config import AnalyzeConfig
    from analyzer.selection import SelectionRule
    from analyzer.viper import ViperConfig

    ns = parse(
        "analyze a.mcap s3://b/c --out o --background kmeans:5 --shap sampled --groups g=x+y "
        "--shap-tolerance 0.02 --shap-rounds 32 --select-share 0.1 --trees 20 --max-depth 4 "
        "--episodes 3 --no-viper --viper-iterations 2 --viper-rollouts 3 --viper-depth 5 "
        "--workers 1 --timelines none --overwrite --seed 9"
    )
    assert from_args(AnalyzeConfig, ns) == AnalyzeConfig(
        inputs=(Path("a.mcap"), "s3://b/c"),
        out=Path("o"),
        background="kmeans:5",
        seed=9,
        selection=SelectionRule(min_share=0.1),
        forest=ForestConfig(n_estimators=20, max_depth=4),
        closed_loop_episodes=3,
        viper=ViperConfig(enabled=False, iterations=2, rollouts=3, max_depth=5),
        workers=1,
        overwrite=True,
        shap="sampled",
        groups="g=x+y",
        shap_tolerance=0.02,
        shap_max_rounds=32,
        timelines="none",
    )
    defaults = from_args(AnalyzeConfig, parse(["analyze", "a.mcap", "--out", "o"]))
    assert defaults == AnalyzeConfig(inputs=(Path("a.mcap"),), out=Path("o"))


def test_outcome_importance_and_why_from_flags() -> None:
    from analyzer.cli import WhyOptions
    from analyzer.pipeline.config import AnalyzeConfig

    cfg = from_args(AnalyzeConfig, parse("analyze a.mcap --out o --outcome-importance 4"))
    assert cfg.outcome_importance == 4 and cfg.flags() == ["--outcome-importance", "4"]
    ns = parse("why an/alysis --drive 4e58ccbf-0-0032 --top 5")
    assert from_args(WhyOptions, ns) == WhyOptions("an/alysis", "4e58ccbf-0-0032", 5)
    assert from_args(WhyOptions, parse("why d --drive x")).top == 3


@pytest.mark.parametrize(
    ("argv", "config"),
    [
        ("train --out m.zip", "recorder.train.TrainConfig"),
        ("evaluate --policy idm", "recorder.evaluate.EvalConfig"),
        ("record --model m.zip --out o", "recorder.record.RecordConfig"),
        ("analyze a.mcap --out o", "analyzer.pipeline.config.AnalyzeConfig"),
    ],
)
def test_allow_class_from_flags(argv: str, config: str) -> None:
    """``--allow-class`` on every command that makes envs: repeatable, in order, () if
    absent; it computes nothing, so it is no manifest flag."""
    import importlib

    module, _, name = config.rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    extra = {"workers": 1} if name == "RecordConfig" else {}
    cfg = from_args(cls, parse(f"{argv} --allow-class a.B --allow-class c.d.E"), **extra)
    assert cfg.allow_class == ("a.B", "c.d.E")
    assert from_args(cls, parse(argv), **extra).allow_class == ()
    if name == "AnalyzeConfig":
        assert cfg.flags() == []


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["analyze", "a", "--out", "o", "--timelines", "some"], "argument --timelines: timelines"),
        (["train", "--out", "m.zip", "--env", "lanes_count=2"], "--env takes an env id"),
        (["evaluate", "--policy", "idm", "--set", "x"], "argument --set: expected KEY=JSON"),
        (["evaluate", "--policy", "idm", "--env-config", "[1]"], "must be a JSON object"),
        (["evaluate", "--policy", "idm", "--target-speeds", "a,b"], "comma-separated speeds"),
        (["record", "--model", "m", "--out", "o", "--seed", "x"], "invalid int value: 'x'"),
        (["analyze", "a", "--out", "o", "--shap", "fast"], "invalid choice: 'fast'"),
        (["record", "--model", "m", "--out", "o", "--allow-class", "os"], "takes a class path"),
    ],
)
def test_bad_values_are_usage_errors(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        parse(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def _configs() -> dict[str, object]:
    from analyzer.distill import ForestConfig
    from analyzer.faithfulness import FaithfulnessConfig
    from analyzer.pipeline.config import AnalyzeConfig
    from analyzer.selection import SelectionRule
    from analyzer.viper import ViperConfig

    def cfg(**kw: object) -> AnalyzeConfig:
        return AnalyzeConfig(inputs=(Path("d.mcap"),), out=Path("o"), **kw)  # type: ignore[arg-type]

    return {
        "default": cfg(),
        "conftest": cfg(
            background="40",
            closed_loop_episodes=2,
            viper=ViperConfig(iterations=2, rollouts=2, eval_episodes=2),
        ),
        "quick": cfg(
            closed_loop_episodes=0,
            background="20",
            timelines="none",
            seed=3,
            forest=ForestConfig(n_estimators=20),
        ),
        "all": cfg(
            background="kmeans:10",
            seed=7,
            shap="sampled",
            groups="a=x+y",
            shap_tolerance=0.02,
            shap_max_rounds=32,
            selection=SelectionRule(min_share=0.1),
            forest=ForestConfig(n_estimators=50, max_depth=4, min_samples_leaf=5),
            closed_loop_episodes=10,
            viper=ViperConfig(enabled=False, iterations=3, rollouts=4, max_depth=5),
            workers=1,
            overwrite=True,
            executor="ray",
            ray_address="auto",
            timelines="all",
            faithfulness=FaithfulnessConfig(draws=3),
            instance={"d": 1.0},
        ),
        "no-viper": cfg(viper=ViperConfig(enabled=False)),
        "floats": cfg(shap_tolerance=0.001, selection=SelectionRule(min_share=0.0)),
    }


# What the hand-written AnalyzeConfig.flags() gave for the configs of _configs().
MANIFEST_FLAGS = {
    "default": [],
    "conftest": [
        "--background",
        "40",
        "--episodes",
        "2",
        "--viper-iterations",
        "2",
        "--viper-rollouts",
        "2",
    ],
    "quick": ["--background", "20", "--seed", "3", "--trees", "20", "--episodes", "0"],
    "all": [
        "--background",
        "kmeans:10",
        "--seed",
        "7",
        "--shap",
        "sampled",
        "--groups",
        "a=x+y",
        "--shap-tolerance",
        "0.02",
        "--shap-rounds",
        "32",
        "--select-share",
        "0.1",
        "--trees",
        "50",
        "--max-depth",
        "4",
        "--episodes",
        "10",
        "--viper-iterations",
        "3",
        "--viper-rollouts",
        "4",
        "--viper-depth",
        "5",
        "--no-viper",
    ],
    "no-viper": ["--no-viper"],
    "floats": ["--shap-tolerance", "0.001", "--select-share", "0.0"],
}


@pytest.mark.parametrize("case", sorted(MANIFEST_FLAGS))
def test_the_manifest_flags_are_as_they_were(case: str) -> None:
    assert _configs()[case].flags() == MANIFEST_FLAGS[case]  # type: ignore[attr-defined]


@pytest.mark.parametrize("case", sorted(MANIFEST_FLAGS))
def test_the_manifest_flags_remake_the_analysis(case: str) -> None:
    """The flags, parsed, give the same flags again and, where the config holds only
    settings that flags reach (not conftest's VIPER eval_episodes, nor "all"'s
    faithfulness, instance and min_samples_leaf), the same analysis id settings."""
    from analyzer.pipeline.config import AnalyzeConfig

    cfg = _configs()[case]
    ns = parse(["analyze", "d.mcap", "--out", "o", *cfg.flags()])  # type: ignore[attr-defined]
    again = from_args(AnalyzeConfig, ns)
    assert again.flags() == cfg.flags()  # type: ignore[attr-defined]
    reachable = case not in ("conftest", "all")
    assert (again.id_settings() == cfg.id_settings()) == reachable  # type: ignore[attr-defined]


def test_the_service_flags_default_to_the_settings() -> None:
    from service.cli import ServiceOptions
    from service.settings import Settings

    opts, fields = ServiceOptions(), Settings.model_fields
    assert opts.host == fields["host"].default and opts.port == fields["port"].default
    assert opts.api_key is None and fields["api_key"].default is None
    assert opts.cors_origin is None and fields["cors_origins"].default_factory() == []
    assert opts.trusted_host is None and fields["trusted_hosts"].default_factory() == []


def test_help_imports_no_stage() -> None:
    """``shapdrive --help`` builds every command's parser without importing a config."""
    code = (
        "import sys; from service.entry import build_parser; build_parser(); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('analyzer', 'recorder', 'numpy', 'pydantic', 'tqdm')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout
    assert set(eval(out)) <= {
        "analyzer",
        "analyzer.cli",
        "recorder",
        "recorder.cli",
        "recorder.env_flags",
    }


def _calls(name: str) -> list[tuple[str, ast.Call]]:
    out = []
    for package in ("infra", "recorder", "analyzer", "service"):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call):
                    f = node.func
                    if (isinstance(f, ast.Name) and f.id == name) or (
                        isinstance(f, ast.Attribute) and f.attr == name
                    ):
                        out.append((str(path.relative_to(ROOT)), node))
    return out


def test_each_flag_is_defined_once() -> None:
    """No flag is written by hand but the dispatcher's --verbose (infra/flags.py is the
    generator); each flag name given to :func:`infra.flags.flag` is given once."""
    by_hand = [p for p, _ in _calls("add_argument") if p != "infra/flags.py"]
    assert by_hand == ["service/entry.py"]
    names = [
        c.args[0].value
        for _, c in _calls("flag")
        if c.args and isinstance(c.args[0], ast.Constant) and isinstance(c.args[0].value, str)
    ]
    assert names and len(names) == len(set(names)), sorted(names)

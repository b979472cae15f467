"""``shapdrive demo --no-serve`` runs the whole pipeline end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the whole demo pipeline, in a subprocess


def test_demo_no_serve(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("shapdrive")
    r = subprocess.run(
        [
            str(exe),
            "demo",
            "--no-serve",
            "--out",
            str(tmp_path),
            "--episodes",
            "4",
            "--drives",
            "4",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| dqn_paper |" in r.stdout and "| idm |" in r.stdout
    assert "shapdrive serve --analysis" in r.stdout
    m = json.loads((tmp_path / "analysis" / "manifest.json").read_text())
    assert m["drives"] == 4 and m["selection"]["selected"] == ["d", "ego_vx", "front_vx"]
    assert len(list((tmp_path / "drives").glob("*.mcap"))) == 2  # one per worker
    assert (tmp_path / "analysis" / "figures" / "fig6_tree.png").is_file()


def test_demo_fails_on_a_busy_port_before_the_pipeline(tmp_path: Path) -> None:
    """The port is bound before anything is evaluated or recorded, not after."""
    import socket

    exe = Path(sys.executable).with_name("shapdrive")
    out = tmp_path / "demo"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(
            [str(exe), "demo", "--out", str(out), "--port", str(port), "--episodes", "4"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2
    assert f"port {port} on 127.0.0.1 is in use; pass --port N" in r.stderr
    assert "1/3" not in r.stdout and not out.exists()

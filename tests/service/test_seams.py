"""The service's seams: every backend is a ``Compute``, the routes take what they need
through ``service.deps`` (so a test swaps it with ``dependency_overrides``), and the
settings are read by ``Settings`` alone."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service import deps
from service.analysis import Analysis
from service.cli import _settings
from service.compute import BackendHealth, Compute, make_compute
from service.entry import build_parser
from service.main import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
STATE = {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}


@pytest.fixture(scope="module")
def analysis(tiny_analysis_dir: Path) -> Analysis:
    return Analysis(tiny_analysis_dir)


class FakeCompute:
    """A backend that answers every job with the same bytes and remembers the jobs."""

    def __init__(self) -> None:
        self.jobs: list[tuple[str, tuple]] = []

    async def start(self) -> None:
        """Nothing to start."""

    async def close(self) -> None:
        """Nothing to stop."""

    def health(self) -> BackendHealth:
        return {"mode": "process", "processes": 1, "expected": 2, "restarts": 5}

    async def submit(self, kind: str, *args: Any) -> bytes:
        self.jobs.append((kind, args))
        return b'{"fake": true}'


def test_every_backend_is_a_compute(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    for mode in ("inline", "process", "hybrid"):
        backend = make_compute(mode, analysis, tiny_analysis_dir)
        assert isinstance(backend, Compute), mode
        health = backend.health()  # before start: no process yet
        assert set(health) == BackendHealth.__required_keys__, mode
        assert health["mode"] == mode and health["processes"] == 0, mode
    assert isinstance(FakeCompute(), Compute)
    assert not isinstance(object(), Compute)


def _app_state(node: ast.AST) -> bool:
    """``app.state`` or ``<x>.app.state`` (not a request body's ``state`` field)."""
    if not (isinstance(node, ast.Attribute) and node.attr == "state"):
        return False
    v = node.value
    return (isinstance(v, ast.Attribute) and v.attr == "app") or (
        isinstance(v, ast.Name) and v.id == "app"
    )


def _outside_classes(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node of ``tree`` but those in a class: the routes' ASGI middleware
    (``FastExplain``) has no dependency injection, and reads the app as it must."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        stack.extend(c for c in ast.iter_child_nodes(node) if not isinstance(c, ast.ClassDef))


def app_state_readers(root: Path = ROOT) -> list[str]:
    """Where the routes' functions (endpoints and their helpers) read ``app.state``."""
    return [
        f"{path.name}:{node.lineno}"
        for path in sorted((root / "service" / "routes").glob("*.py"))
        for node in _outside_classes(ast.parse(path.read_text()))
        if _app_state(node)
    ]


def test_no_route_reads_the_app_state() -> None:
    """Every endpoint takes the app's objects as dependencies from ``service.deps``."""
    assert not app_state_readers()


def test_overridden_dependencies_reach_the_routes(
    analysis: Analysis, tiny_analysis_dir: Path
) -> None:
    """The backend, its health, the comparison and the settings come from the overrides.
    (A body with more than ``state`` goes to the route, not to the fast path.)"""
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), analysis)
    fake = FakeCompute()
    app.dependency_overrides[deps.get_compute] = lambda: fake
    app.dependency_overrides[deps.get_backend_health] = fake.health
    app.dependency_overrides[deps.get_comparison] = lambda: {"compared": True}
    app.dependency_overrides[deps.get_app_settings] = lambda: Settings(
        analysis=tiny_analysis_dir, batch_cap=1
    )
    c = TestClient(app, base_url="http://127.0.0.1")
    r = c.post("/explain", json={"state": STATE, "counterfactual": True})
    assert r.status_code == 200 and r.json() == {"fake": True}
    job = ([STATE[f] for f in analysis.artefacts.features], None, None, True, None)
    assert fake.jobs == [("states", (job,))]
    assert c.post("/explain/batch", json={"states": [STATE]}).json() == {"fake": True}
    assert fake.jobs[-1][0] == "batch"
    assert c.post("/explain/batch", json={"states": [STATE, STATE]}).status_code == 413
    health = c.get("/healthz")
    assert health.status_code == 200 and health.json()["status"] == "degraded"
    assert health.json()["compute"] == fake.health()
    assert c.get("/compare").json() == {"compared": True}


def test_an_app_without_a_backend_answers_503(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    """Process mode before its lifespan has run: no backend yet, 503 and no crash."""
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="process"), analysis)
    c = TestClient(app, base_url="http://127.0.0.1")  # not entered: no lifespan
    r = c.post("/explain", json={"state": STATE, "counterfactual": True})
    assert r.status_code == 503 and "not running" in r.json()["detail"]
    assert c.get("/healthz").json()["compute"] is None


def test_serve_settings_are_read_by_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    """Flags win; what no flag gives comes from ``SHAPDRIVE_*``, read by pydantic."""
    parser = build_parser()
    monkeypatch.setenv("SHAPDRIVE_API_KEY", "from-env")
    monkeypatch.setenv("SHAPDRIVE_CORS_ORIGINS", '["http://env.example"]')
    monkeypatch.setenv("SHAPDRIVE_COMPUTE_WORKERS", "3")
    s = _settings(parser.parse_args(["serve", "--analysis", "a"]))
    assert s.api_key is not None and s.api_key.get_secret_value() == "from-env"
    assert s.cors_origins == ["http://env.example"] and s.compute_workers == 3
    assert s.analysis == Path("a") and s.compare_with is None
    s = _settings(
        parser.parse_args(
            ["serve", "--analysis", "a", "--api-key", "flag", "--cors-origin", "http://f"]
        )
    )
    assert s.api_key is not None and s.api_key.get_secret_value() == "flag"
    assert s.cors_origins == ["http://f"]
    monkeypatch.delenv("SHAPDRIVE_API_KEY")
    for key in ([], ["--api-key", ""]):  # an empty flag is no key
        args = parser.parse_args(["serve", "--analysis", "a", "--host", "0.0.0.0", *key])
        with pytest.raises(ValueError, match="API key"):
            _settings(args)


def test_the_service_reads_no_environment_variable_itself() -> None:
    """Only ``service/settings.py`` (through pydantic-settings) reads the environment."""
    readers = []
    for path in sorted((ROOT / "service").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            name = node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", None)
            if name in {"environ", "getenv"}:
                readers.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not readers

"""Compute processes that die: each is replaced, and a request it held is computed again
(the same bytes as the inline computation) or answered 503 with ``Retry-After``.

The tests make a request be in flight deterministically: the compute process is stopped
with SIGSTOP, so it holds the job without answering, and then killed with SIGKILL."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import shutil
import signal
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.analysis import Analysis
from service.compute import ComputeUnavailable, HybridCompute, ProcessCompute
from service.jobs import explain_batch, explain_recorded, explain_states
from service.main import create_app
from service.settings import Settings

STATE = {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}
OTHER = {"d": 30.0, "ego_vx": 25.0, "ego_vy": 0.0, "front_vx": 18.0, "front_vy": 0.0}


@pytest.fixture(scope="module")
def analysis(analysis_dir: Path) -> Analysis:
    return Analysis(analysis_dir)


def _job(analysis: Analysis, state: dict[str, float]) -> tuple:
    return ([state[f] for f in analysis.artefacts.features], None, None, True, None)


async def _until(cond: Callable[[], Any], what: str, timeout: float = 300.0) -> Any:
    """Wait for ``cond()`` to be true (a process starting on a busy machine)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not (value := cond()):
        assert loop.time() < deadline, f"gave up waiting: {what}"
        await asyncio.sleep(0.01)
    return value


def _pids(compute: ProcessCompute) -> list[int]:
    return [w.proc.pid for w in compute._workers]


async def _hold(compute: ProcessCompute, slot: int = 0) -> Any:
    """The (oldest) job that the (stopped) process of ``slot`` holds, once it has one:
    ``(seq, job)``."""
    return await _until(
        lambda: next(
            (w.inflight[0] for w in compute._workers if w.slot == slot and w.inflight), None
        ),
        f"a job in flight in compute process {slot}",
    )


def _stop_all(compute: ProcessCompute) -> None:
    for pid in _pids(compute):
        os.kill(pid, signal.SIGSTOP)


def test_a_killed_process_is_replaced_and_its_request_recomputed(
    analysis: Analysis, analysis_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    want = explain_states(analysis, [_job(analysis, STATE), _job(analysis, OTHER)])

    async def run() -> tuple[list, list[int], list[int], bytes]:
        compute = ProcessCompute(analysis_dir, workers=1)
        await compute.start()
        try:
            before = _pids(compute)
            _stop_all(compute)
            got = asyncio.gather(
                compute.submit("states", _job(analysis, STATE)),
                compute.submit("states", _job(analysis, OTHER)),
            )
            await _hold(compute)
            os.kill(before[0], signal.SIGKILL)
            answers = await got
            after = _pids(compute)
            first = [analysis.catalogue.x[0].tolist()]
            again = await compute.submit("batch", first, None, None, False)
            return answers, before, after, again
        finally:
            await compute.close()

    with caplog.at_level(logging.WARNING, logger="service.compute"):
        answers, before, after, again = asyncio.run(run())
    assert answers == want  # recomputed by the replacement, byte for byte
    assert len(after) == 1 and after != before
    assert again == explain_batch(analysis, [analysis.catalogue.x[0].tolist()], None, None, False)
    text = caplog.text
    assert "lost: it exited; recomputing its job" in text
    assert f"restarted as pid {after[0]}" in text and "exited with code -9" in text


def test_hybrid_recomputes_on_the_event_loop_while_the_process_restarts(
    analysis: Analysis, analysis_dir: Path
) -> None:
    states = [_job(analysis, s) for s in (STATE, OTHER)]
    want = explain_states(analysis, states)
    big = analysis.catalogue.x[:80].tolist()  # a split batch: half to the process, half on the loop

    async def run() -> tuple[list, list[int], list[int], bytes]:
        compute = HybridCompute(analysis, analysis_dir)
        await compute.start()
        try:
            before = _pids(compute)
            _stop_all(compute)
            got = asyncio.gather(*(compute.submit("states", j) for j in states))
            await _hold(compute)  # two queued jobs: the loop gave them to the process
            os.kill(before[0], signal.SIGKILL)
            answers = await got  # the loop computes them; the process is not back yet
            after = await _until(lambda: _pids(compute), "the replacement process")
            split = await compute.submit("batch", big, None, None, False)
            return answers, before, after, split
        finally:
            await compute.close()

    answers, before, after, split = asyncio.run(run())
    assert answers == want
    assert after != before
    assert split == explain_batch(analysis, big, None, None, False)


def test_a_hung_process_is_replaced_and_its_request_recomputed(
    analysis: Analysis, analysis_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A process that holds a job past ``job_timeout`` (here stopped, never killed) is
    taken for hung: killed, replaced, and the job computed by the replacement."""
    want = explain_states(analysis, [_job(analysis, STATE)])

    async def run() -> tuple[list, list[int], list[int], int | None]:
        compute = ProcessCompute(analysis_dir, workers=1, job_timeout=5.0)
        await compute.start()
        try:
            before = _pids(compute)
            old = compute._workers[0].proc
            _stop_all(compute)
            # without the watchdog this would wait forever: fail instead
            answers = await asyncio.wait_for(compute.submit("states", _job(analysis, STATE)), 120)
            await asyncio.get_running_loop().run_in_executor(None, old.join, 30)
            return [answers], before, _pids(compute), old.exitcode
        finally:
            await compute.close()

    with caplog.at_level(logging.WARNING, logger="service.compute"):
        answers, before, after, exitcode = asyncio.run(run())
    assert answers == want
    assert len(after) == 1 and after != before
    assert exitcode == -signal.SIGKILL  # the stopped process was killed, not left behind
    assert "lost: it held one job for over 5 s (hung); recomputing its job" in caplog.text


@pytest.mark.parametrize(("rows", "how"), [((0, 1), "killed"), ((0, 1), "hung"), ((0,), "resumed")])
def test_jobs_in_flight_are_recomputed_in_order_and_a_batch_waits_in_the_queue(
    analysis: Analysis,
    analysis_dir: Path,
    caplog: pytest.LogCaptureFixture,
    rows: tuple[int, ...],
    how: str,
) -> None:
    """A process holding two jobs (``depth`` 2: one computing, one in its pipe) that dies
    or hangs: both are computed again by the replacement, each the inline answer. A batch
    is never sent to a busy process (it could fill the pipe and block the event loop),
    even with room for it: it waits in the queue until the process has answered."""
    states = [analysis.catalogue.x[2].tolist()]
    want = [explain_recorded(analysis, r, None, None, False) for r in rows]
    want.append(explain_batch(analysis, states, None, None, False))

    async def run() -> tuple[list[bytes], list[str]]:
        compute = ProcessCompute(analysis_dir, workers=1, job_timeout=5.0)
        compute.depth = 2
        await compute.start()
        try:
            pid = _pids(compute)[0]
            _stop_all(compute)
            answers = asyncio.gather(
                *(compute.submit("recorded", r, None, None, False) for r in rows),
                compute.submit("batch", states, None, None, False),
            )
            await _until(lambda: len(compute._q.others) == 1, "the batch queued")
            held = [job.kind for _, job in compute._workers[0].inflight]
            os.kill(pid, {"killed": signal.SIGKILL, "resumed": signal.SIGCONT}.get(how, 0))
            return await asyncio.wait_for(answers, 120), held  # hung: the watchdog's 5 s
        finally:
            await compute.close()

    with caplog.at_level(logging.WARNING, logger="service.compute"):
        answers, held = asyncio.run(run())
    assert held == ["recorded"] * len(rows)  # the batch waited in the queue
    assert answers == want
    lost = "; recomputing 2 jobs, starting a replacement" in caplog.text
    assert lost == (how != "resumed")


def test_compute_timeout_reaches_the_backend(analysis: Analysis, analysis_dir: Path) -> None:
    from service.compute import make_compute

    settings = Settings(analysis=analysis_dir, compute="process", compute_timeout=12.5)
    assert settings.compute_timeout == 12.5
    for mode in ("process", "hybrid"):
        backend = make_compute(mode, analysis, analysis_dir, 2, settings.compute_timeout)
        assert backend.job_timeout == 12.5, mode


@contextlib.asynccontextmanager
async def _client(app: Any) -> AsyncIterator[httpx.AsyncClient]:
    """The app with its lifespan run (its compute processes started), over ASGI."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as c:
            yield c


def test_a_request_lost_twice_is_503_with_retry_after(
    analysis: Analysis, analysis_dir: Path
) -> None:
    """Two compute processes (``compute_workers``); the request's first process dies, the
    second takes it and dies too: 503 with Retry-After, never an answer from elsewhere.
    The replacements then answer the same request as the inline service does."""
    settings = Settings(analysis=analysis_dir, compute="process", compute_workers=2)
    inline = create_app(Settings(analysis=analysis_dir, compute="inline"), analysis)

    async def run() -> tuple[httpx.Response, httpx.Response, bytes, int]:
        app = create_app(settings, analysis)
        async with _client(app) as c:
            compute = app.state.compute
            workers = len(compute._workers)
            _stop_all(compute)
            pids = {w.slot: w.proc.pid for w in compute._workers}
            got = asyncio.ensure_future(c.post("/explain", json={"state": STATE}))
            first = await _hold(compute, 0)
            os.kill(pids[0], signal.SIGKILL)
            second = await _hold(compute, 1)  # the same job, in the other process
            assert second[1] is first[1] and second[0] != first[0]
            os.kill(pids[1], signal.SIGKILL)
            lost = await got
            await _until(lambda: len(compute._workers) == 2, "both replacements")
            again = await c.post("/explain", json={"state": STATE})
            health = (await c.get("/healthz")).json()
            metrics = (await c.get("/metrics")).text
        transport = httpx.ASGITransport(app=inline)
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as c:
            want = (await c.post("/explain", json={"state": STATE})).content
        return lost, again, want, workers, health, metrics

    lost, again, want, workers, health, metrics = asyncio.run(run())
    assert health["status"] == "ok"
    assert health["compute"] == {"mode": "process", "processes": 2, "expected": 2, "restarts": 2}
    assert 'shapdrive_compute_restarts_total{mode="process"} 2.0' in metrics
    assert 'shapdrive_compute_processes{mode="process"} 2.0' in metrics
    assert workers == 2  # compute_workers reaches the backend
    assert lost.status_code == 503
    assert int(lost.headers["retry-after"]) >= 1
    assert "two compute processes were lost" in lost.json()["detail"]
    assert again.status_code == 200 and again.content == want


def test_no_process_can_start_503_with_retry_after_then_it_recovers(
    analysis: Analysis, analysis_dir: Path, tmp_path: Path
) -> None:
    """The replacement cannot load the analysis (its folder moved away): the requests it
    held or that waited for it get 503 with Retry-After, and so does the next one until
    Retry-After has passed; then a request starts a process again and is answered."""
    folder = tmp_path / "analysis"
    shutil.copytree(analysis_dir, folder)
    served = Analysis(folder)
    settings = Settings(analysis=folder, compute="process", compute_workers=1)
    batch = {"states": [STATE, OTHER]}

    async def run() -> dict[str, Any]:
        app = create_app(settings, served)
        out: dict[str, Any] = {}
        async with _client(app) as c:
            compute = app.state.compute
            _stop_all(compute)
            pid = _pids(compute)[0]
            fast = asyncio.ensure_future(c.post("/explain", json={"state": STATE}))
            await _hold(compute)
            routed = asyncio.ensure_future(c.post("/explain/batch", json=batch))
            await _until(lambda: compute._q.pending(), "the batch request queued")
            folder.rename(tmp_path / "moved")
            os.kill(pid, signal.SIGKILL)
            out["fast"], out["routed"] = await fast, await routed
            out["next"] = await c.post("/explain", json={"state": STATE})
            out["health"] = await c.get("/healthz")
            (tmp_path / "moved").rename(folder)
            compute._retry_at = 0.0  # as if Retry-After had passed
            out["later"] = await c.post("/explain/batch", json=batch)
        return out

    out = asyncio.run(run())
    for name in ("fast", "routed", "next"):  # the fast path, the route, a new request
        r = out[name]
        assert r.status_code == 503, name
        assert int(r.headers["retry-after"]) >= 1, name
        assert "could not be restarted" in r.json()["detail"], name
    health = out["health"]
    assert health.status_code == 503 and health.json()["status"] == "unavailable"
    assert health.json()["compute"]["processes"] == 0
    later = out["later"]
    assert later.status_code == 200
    assert later.content == explain_batch(
        served,
        [[s[f] for f in served.artefacts.features] for s in batch["states"]],
        None,
        None,
        False,
    )


def test_unavailable_carries_retry_after() -> None:
    e = ComputeUnavailable("down", 7)
    assert e.retry_after == 7 and str(e) == "down"


def test_health_is_degraded_while_the_hybrid_has_no_process(
    analysis: Analysis, analysis_dir: Path
) -> None:
    """Hybrid without its process still answers on the event loop: 200, ``degraded``."""
    from fastapi.testclient import TestClient

    app = create_app(Settings(analysis=analysis_dir, compute="inline"), analysis)
    app.state.compute = HybridCompute(analysis, analysis_dir)  # never started: no process
    r = TestClient(app, base_url="http://127.0.0.1").get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "degraded"
    assert r.json()["compute"] == {"mode": "hybrid", "processes": 0, "expected": 1, "restarts": 0}

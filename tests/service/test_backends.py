"""The compute backends on the event loop that ``shapdrive serve`` runs (uvloop), and how
the hybrid backend shares queued states between the compute process and the loop."""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import pickle
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import uvicorn
import uvloop

from service.analysis import Analysis
from service.compute import HybridCompute, ProcessCompute
from service.compute.hybrid import PROCESS_SHARE
from service.compute.process import _watch
from service.compute.queue import MAX_STATES, Queue
from service.jobs import explain_batch, explain_states


@pytest.fixture(scope="module")
def analysis(tiny_analysis_dir: Path) -> Analysis:
    return Analysis(tiny_analysis_dir)


def _states(analysis: Analysis, n: int) -> list[list[float]]:
    """``n`` distinct what-if states: recorded ones, shifted."""
    x = analysis.catalogue.x[np.arange(n) % len(analysis.catalogue.x)].astype(np.float64)
    x[:, 0] += np.arange(n) * 1e-3
    return x.tolist()


def test_the_service_runs_on_uvloop_and_httptools() -> None:
    """Both are installed, and uvicorn's defaults (as ``shapdrive serve`` configures it)
    pick them over asyncio's loop and h11."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    async def app(scope: dict, receive: object, send: object) -> None:
        pass

    config = uvicorn.Config(app, host="127.0.0.1", port=0, workers=1)
    config.load()
    assert config.get_loop_factory() is uvloop.new_event_loop
    assert config.http_protocol_class is HttpToolsProtocol


def test_a_watched_pipe_reads_a_message_that_arrives_in_parts() -> None:
    """uvloop makes a watched socket non-blocking, and ``Connection.recv`` cannot resume a
    message: half of one, the rest 0.2 s later, must still be read whole (this failed
    with ``BlockingIOError``, and the service took a healthy process for dead)."""
    reader, writer = mp.Pipe()
    message = {"payload": b"x" * 300_000}
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    framed = struct.pack("!i", len(data)) + data  # multiprocessing's framing

    async def run() -> object:
        loop = asyncio.get_running_loop()
        got = loop.create_future()
        _watch(loop, reader, lambda: got.done() or got.set_result(reader.recv()))

        def send() -> None:
            os.write(writer.fileno(), framed[:1000])
            time.sleep(0.2)
            os.write(writer.fileno(), framed[1000:])

        sender = threading.Thread(target=send)
        sender.start()
        try:
            return await asyncio.wait_for(got, 10)
        finally:
            loop.remove_reader(reader.fileno())
            sender.join()

    try:
        assert uvloop.run(run()) == message
    finally:
        reader.close(), writer.close()


def test_a_reply_larger_than_the_socket_buffer_under_uvloop(
    analysis: Analysis, tiny_analysis_dir: Path
) -> None:
    """A reply of several socket buffers, from a real compute process, read whole."""
    states = _states(analysis, 600)
    want = explain_batch(analysis, states, None, None, False)
    a, b = socket.socketpair()
    buffer = a.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    a.close(), b.close()
    assert len(want) > 4 * buffer  # several buffers: the read must wait for the rest

    async def run() -> tuple[list[bytes], int]:
        compute = ProcessCompute(tiny_analysis_dir, workers=1)
        await compute.start()
        try:
            got = [await compute.submit("batch", states, None, None, False) for _ in range(3)]
            return got, compute.restarts
        finally:
            await compute.close()

    got, restarts = uvloop.run(run())
    assert restarts == 0
    assert got == [want] * 3


def test_a_compute_process_never_loads_torch(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    """torch costs a process about 195 MB resident: a compute process that has loaded the
    analysis and answered states, a recorded step and a batch has not mapped libtorch
    (its mappings read from /proc), while answering what the event loop answers."""
    states = _states(analysis, 5)
    want = explain_batch(analysis, states, None, None, False)

    async def run() -> tuple[bytes, str]:
        compute = ProcessCompute(tiny_analysis_dir, workers=1)
        await compute.start()
        try:
            got = await compute.submit("batch", states, None, None, False)
            maps = Path(f"/proc/{compute._workers[0].proc.pid}/maps").read_text()
            return got, maps
        finally:
            await compute.close()

    got, maps = uvloop.run(run())
    assert got == want
    assert "libc" in maps  # the mappings were read
    assert "libtorch" not in maps and "/torch/" not in maps


@pytest.mark.parametrize("share", [0.1, 0.7, 1.0])
def test_a_share_of_the_waiting_states_in_order(share: float) -> None:
    async def run() -> None:
        q = Queue()
        loop = asyncio.get_running_loop()
        for i in range(100):
            q.add("states", (i,), loop.create_future())
        q.add("recorded", ("drive", 0), loop.create_future())
        assert q.next(share).kind == "recorded"  # other jobs first, whole
        taken: list[int] = []
        while (job := q.next(share)) is not None:
            batch, waiting = job.args[0], 100 - len(taken)
            assert len(batch) == min(MAX_STATES, max(1, int(np.ceil(share * waiting))))
            assert len(job.futures) == len(batch)
            taken += batch
        assert taken == list(range(100))  # oldest first, each once
        q.add("batch", ([[0.0]], None, None, False), loop.create_future())
        q.add("recorded", (0, None, None, False), loop.create_future())
        assert q.next(share, light=True) is None  # a batch does not go behind a job
        assert q.next(share).kind == "batch"
        assert q.next(share, light=True).kind == "recorded"

    asyncio.run(run())


def test_the_hybrid_process_takes_its_share_and_the_loop_the_rest(
    analysis: Analysis, tiny_analysis_dir: Path
) -> None:
    """Twenty queued states: the free process takes ``PROCESS_SHARE`` of them as one batch
    and the same share of the rest as its second job, the loop computes what is left
    meanwhile, and every answer is the inline one."""
    jobs = [(s, None, None, True, None) for s in _states(analysis, 20)]
    want = explain_states(analysis, jobs)
    sent: list[int] = []

    async def run() -> list[bytes]:
        compute = HybridCompute(analysis, tiny_analysis_dir)
        await compute.start()
        try:
            conn = compute._workers[0].conn
            send = conn.send

            def spy(msg: tuple | None) -> None:
                if msg is not None:  # None: the stop at close
                    sent.append(len(msg[2][0]))
                send(msg)

            conn.send = spy  # type: ignore[method-assign]
            return await asyncio.gather(*(compute.submit("states", j) for j in jobs))
        finally:
            await compute.close()

    got = uvloop.run(run())
    assert got == want
    first = int(np.ceil(PROCESS_SHARE * 20))
    second = int(np.ceil(PROCESS_SHARE * (20 - first)))  # its second job, in its pipe
    assert sent == [first, second]  # HybridCompute.depth jobs, no more
    assert sum(sent) < 20  # the loop computed the rest

"""``Executor.map``, the one place that picks a process pool or this process (Ray: the
tests in tests/cluster): the same results in job order either way, ``on_result`` once a
job in job order, reports through the channel, and a failing job named in its error."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from infra.executors import Channel, Executor, plain

JOBS = [5, 1, 4, 2, 3, 0]


def square_after_reports(n: int, channel: Channel) -> tuple[int, int]:
    """Reports ``n`` times, then returns ``(n, n * n)``."""
    for _ in range(n):
        channel.progress(1, n)
    return n, n * n


def fail_on_four(n: int) -> int:
    if n == 4:
        raise ValueError(f"four is refused, got {n}")
    return n


@pytest.fixture(scope="module")
def pool() -> Iterator[Executor]:
    with Executor(2) as ex:  # one pool for the module: its start-up takes seconds
        yield ex


def run(ex: Executor) -> tuple[list[tuple[int, int]], list[tuple[int, int]], list[int]]:
    results: list[tuple[int, int]] = []
    reports: list[int] = []
    out = ex.map(
        square_after_reports,
        JOBS,
        results.append,
        on_progress=lambda done, amount: reports.append(amount),
    )
    return out, results, reports


def test_inline_and_pool_give_the_same_results_in_job_order(pool: Executor) -> None:
    inline = run(Executor(1))
    pooled = run(pool)
    expected = [(n, n * n) for n in JOBS]
    assert inline[0] == pooled[0] == expected
    assert inline[1] == pooled[1] == expected  # on_result once a job, in job order
    assert sorted(inline[2]) == sorted(pooled[2]) == sorted(n for n in JOBS for _ in range(n))


def test_one_job_runs_in_this_process_without_a_pool() -> None:
    ex = Executor(4)
    assert ex.map(plain(abs), [-3]) == [3]
    assert ex._pool is None


def test_a_pool_made_for_one_map_is_closed_after_it() -> None:
    ex = Executor(2)
    assert ex.map(plain(abs), [-1, -2, -3]) == [1, 2, 3]
    assert ex._pool is None


@pytest.mark.parametrize("where", ["inline", "pool"])
def test_a_failing_job_keeps_its_error_and_is_named(where: str, pool: Executor) -> None:
    ex = Executor(1) if where == "inline" else pool
    seen: list[int] = []
    with pytest.raises(ValueError, match="four is refused, got 4") as info:
        ex.map(plain(fail_on_four), JOBS, seen.append)
    assert info.value.__notes__ == ["in job 3 of 6: 4"]
    assert seen == [5, 1]  # the jobs before it were handed on, in order


def test_a_requested_stop_reaches_the_channel() -> None:
    ex = Executor(1)
    ex.request_stop()
    assert ex.map(lambda job, channel: channel.stopping(), [0]) == [True]

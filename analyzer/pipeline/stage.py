"""What the stages share: the :class:`Run` they are part of, and the :func:`stage` decorator
that times each one and keeps its manifest section.

A stage is a function ``run(run, *earlier results) -> Result``: it reads the config and the
results of earlier stages, writes only its own artefacts into ``run.folder`` (through
:mod:`analyzer.artefacts`), and returns a result whose ``section`` is its part of
``manifest.json``, built once, when the stage ends. The manifest (:mod:`.manifest`) merges
the sections of the stages that ran, in order; nothing patches them afterwards.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Concatenate, ParamSpec, Protocol, TypeVar

from analyzer.pipeline.config import AnalyzeConfig
from infra.executors import Executor, plain
from infra.jsontypes import JsonObject

if TYPE_CHECKING:
    from analyzer.cluster import RayRunner

log = logging.getLogger(__name__)

J = TypeVar("J")
R = TypeVar("R")
P = ParamSpec("P")

Progress = Callable[[str, int, int], None]
"""``progress(stage, done, total)``: long stages report as they go (the CLI draws bars)."""


class Result(Protocol):
    """What a stage returns: at least its manifest section (possibly empty)."""

    section: JsonObject


@dataclass
class Run:
    """One analysis being built: its config, the folder it is built in (renamed into place
    by the runner once complete), the executor, and what the stages leave for the
    manifest."""

    cfg: AnalyzeConfig
    folder: Path
    progress: Progress | None = None
    ray: RayRunner | None = None
    """The Ray executor (``--executor ray``), or None for this machine's threads."""
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds each stage took, by ``<stage>_s``."""
    sections: list[JsonObject] = field(default_factory=list)
    """The sections of the stages that ran, in order."""

    def warn(self, message: str) -> None:
        """Log ``message`` and keep it for the manifest's ``warnings``."""
        log.warning(message)
        self.warnings.append(message)

    def report(self, stage: str, done: int, total: int) -> None:
        if self.progress is not None:
            self.progress(stage, done, total)

    @property
    def executor(self) -> Executor:
        """Where this run's jobs go: Ray (``--executor ray``), else ``cfg.workers`` local
        processes."""
        return Executor(self.cfg.workers, self.ray)

    def map(
        self, fn: Callable[[J], R], jobs: Sequence[J], on_result: Callable[[R], None] | None = None
    ) -> list[R]:
        """``[fn(job) for job in jobs]`` on this run's executor, which picks Ray, a process
        pool or this process (:meth:`infra.executors.Executor.map`): results in job order,
        and ``on_result`` once a job, in job order, whatever the executor, so the same seed
        gives the same bytes. ``fn`` is a module-level function, so that it pickles."""
        return self.executor.map(plain(fn), jobs, on_result)


def stage(
    name: str,
) -> Callable[[Callable[Concatenate[Run, P], R]], Callable[Concatenate[Run, P], R]]:
    """Make a stage function: its time goes to ``run.timings[name + "_s"]`` and its result's
    section (if it returns one) to ``run.sections``. The function's first argument is the
    :class:`Run`."""

    def wrap(fn: Callable[Concatenate[Run, P], R]) -> Callable[Concatenate[Run, P], R]:
        @functools.wraps(fn)
        def timed(run: Run, /, *args: P.args, **kwargs: P.kwargs) -> R:
            t0 = time.perf_counter()
            result = fn(run, *args, **kwargs)
            run.timings[f"{name}_s"] = time.perf_counter() - t0
            if result is not None:
                run.sections.append(result.section)  # type: ignore[attr-defined]
            return result

        return timed

    return wrap

"""Stage 5, the closed loop: the forest and the DQN drive the same seeded episodes in the
recorded env (:func:`analyzer.distill.closed_loop`), so that the forest's fidelity is
measured where it matters, on the road."""

from __future__ import annotations

from dataclasses import dataclass, field

from analyzer import artefacts as art
from analyzer.distill import closed_loop
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.selection import Selected
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class ClosedLoop:
    summary: JsonObject
    """The DQN's and the forest's driving figures and their agreement (``fidelity.json``'s
    ``closed_loop``, written by the fidelity stage)."""
    section: JsonObject = field(default_factory=dict)


@stage("closed_loop")
def run(run: Run, data: Ingested, sel: Selected, forest: Distilled) -> ClosedLoop | None:
    """The forest distill saved (``surrogate_trees.npz``) against the DQN; None when no
    episodes are asked for (``--episodes 0``)."""
    cfg = run.cfg
    if cfg.closed_loop_episodes <= 0:
        return None
    done = [0]

    def on_episode(n: int) -> None:
        done[0] += n
        run.report("closed loop", done[0], 2 * cfg.closed_loop_episodes)

    summary = closed_loop(
        run.folder / art.SURROGATE_TREES,
        data.model_path,
        sel.idx,
        data.spec.env_id,
        data.ds.env_config,
        cfg.closed_loop_episodes,
        cfg.seed,
        cfg.workers,
        progress=on_episode,
        executor=run.executor,
        allow_classes=cfg.allow_class,
    )
    return ClosedLoop(summary)

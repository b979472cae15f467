"""The scene game stage: which car mattered at a step, for any observation type, by
removing cars from the replayed world (:mod:`analyzer.scene_game`).

``--scene-shap`` chooses the steps as ``--outcomes`` does (``crashes`` by default);
``--scene-players K`` the players, the K other cars nearest the ego. Each drive with
chosen steps is replayed from its seed (:func:`analyzer.replay.replay`, on ``--workers``
processes or Ray), its cars named as the recorder named them (``car_<k>``, in first-seen
order, :class:`recorder.scene.VehicleIds`), and at each chosen decision the ``2^K``
observations are re-made and evaluated in one batch. A drive that does not replay exactly
gets no values. Writes ``scene_shap.parquet`` (``drive``, ``step``, ``vehicle``,
``output``, ``value``) and the manifest's ``scene_shap``, with the rank agreement (Kendall
tau) against ``vehicles.parquet``'s row values where both exist. An observation type the
game cannot re-make is skipped with its reason; the rest of the analysis goes on.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analyzer import artefacts as art
from analyzer.manifest_schema import SceneShap as SceneShapModel
from analyzer.manifest_schema import SceneShapSection
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.outcomes import branch_plan, drive_records
from analyzer.pipeline.stage import Run, stage
from analyzer.pipeline.vehicles import Vehicles
from analyzer.replay import EXACT, DriveRecord, replay
from analyzer.scene_game import SceneStep, kendall_tau, play, unsupported
from infra.jsontypes import JsonObject, as_object

if TYPE_CHECKING:
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv

    from recorder.qnet import PolicyNet

SCHEMA = pa.schema(
    [
        ("drive", pa.string()),
        ("step", pa.uint32()),
        ("vehicle", pa.string()),
        ("output", pa.string()),
        ("value", pa.float64()),
    ]
)
"""``scene_shap.parquet``: one row per (drive, step, player, output), players nearest
first, outputs in the policy's order (the scores, then ``value``)."""

DEFINITIONS = {
    "players": "at a step, the K other vehicles nearest the ego (centre distance; ties by "
    "the recorded id's number); every other vehicle stays; fewer than K where fewer exist",
    "v(C)": "the policy's output on the observation re-made from the replayed world with "
    "the players outside C removed (no background)",
    "value": "the exact Shapley value of the player over the 2^K coalitions; a step's "
    "values sum to v(all) - v(none)",
    "kendall_tau": "tau-b between a step's scene values and vehicles.parquet's row values, "
    "for the recorded action's score, over the cars in both (null: fewer than 2, or all "
    "tied)",
}


@dataclass(frozen=True)
class SceneJob:
    env_id: str
    env_config: JsonObject
    model: str
    record: DriveRecord
    steps: tuple[int, ...]
    players: int
    allow_classes: tuple[str, ...] = ()


@dataclass(frozen=True)
class SceneDrive:
    """One drive's games, kept only if it replayed exactly (``skipped``: the env's
    observation cannot be re-made, and why)."""

    drive: str
    status: str
    steps: tuple[SceneStep, ...]
    observation: str = ""
    skipped: str | None = None


@lru_cache(maxsize=4)
def _policy(model: str) -> PolicyNet:
    from recorder.qnet import load_qnet  # lazy: in the worker process

    return load_qnet(model).policy


def scene_job(job: SceneJob) -> SceneDrive:
    """One drive's replay and games, in whatever process runs it."""
    from recorder.scenario import make_env  # lazy: the simulator, in the worker
    from recorder.scene import VehicleIds  # lazy: as make_env

    env = make_env(job.env_id, job.env_config, allow_classes=job.allow_classes)
    try:
        base: AbstractEnv = env.unwrapped
        name = type(base.observation_type).__name__
        reason = unsupported(base)
        if reason is not None:
            return SceneDrive(job.record.drive, "not replayed", (), name, reason)
        policy = _policy(job.model)
        ids, wanted = VehicleIds(), set(job.steps)
        got: list[SceneStep] = []
        mismatch: list[str] = []

        def visit(env: gym.Env[np.ndarray, int], t: int) -> None:
            ids.name_all(base)  # every step, as the recorder names them
            if t in wanted and not mismatch:
                s = play(base, ids, job.players, policy.explained, t, job.record.states[t])
                if s is None:
                    mismatch.append(f"the re-made observation differs at step {t}")
                else:
                    got.append(s)

        def greedy(obs: np.ndarray) -> int:
            return int(np.argmax(policy.scores.outputs(obs)))

        r = replay(env, job.record, greedy, 1.0, (), visit=visit)
        if not r.exact or mismatch:
            return SceneDrive(r.drive, mismatch[0] if r.exact else r.status, (), name)
        return SceneDrive(r.drive, r.status, tuple(got), name)
    finally:
        env.close()


@dataclass(frozen=True)
class SceneShap:
    drives: list[SceneDrive]
    section: JsonObject


@stage("scene_shap")
def run(run: Run, data: Ingested, cars: Vehicles) -> SceneShap | None:
    cfg = run.cfg
    if cfg.scene_shap == "none":
        return None
    records = drive_records(data.ds, data.x)
    plan = branch_plan(records, cfg.scene_shap, cfg.seed)
    env_id, config, model = data.spec.env_id, dict(data.ds.env_config), str(data.model_path)
    jobs = [
        SceneJob(env_id, config, model, r, s, cfg.scene_players, cfg.allow_class)
        for d, r in records.items()
        if (s := plan.get(d))
    ]
    done = [0]

    def on_drive(_: object) -> None:
        done[0] += 1
        run.report("scene_shap", done[0], len(jobs))

    results = run.map(scene_job, jobs, on_drive)
    outputs = list(data.ds.score_fields) + (["value"] if data.value_net is not None else [])
    record = SceneShapModel(
        policy=str(cfg.scene_shap), players=cfg.scene_players, table=None, outputs=outputs
    )
    skipped = next((r for r in results if r.skipped), None)
    if skipped is not None:
        run.warn(f"scene_shap: skipped, {skipped.skipped}; the rest of the analysis goes on")
        record.skipped, record.observation = skipped.skipped, skipped.observation
        return SceneShap(results, SceneShapSection(scene_shap=record).dump())
    for r in results:
        if r.status != EXACT:
            run.warn(f"scene_shap: drive {r.drive} did not replay ({r.status}): no values")
    table = long_table(results, outputs)
    art.write_parquet(table, run.folder / art.SCENE_SHAP)
    played = [s for r in results for s in r.steps]
    record.table = art.SCENE_SHAP
    record.observation = _method(results[0].observation) if results else None
    record.replays = {r.drive: r.status for r in results}
    record.covered = {r.drive: [s.step for s in r.steps] for r in results if r.steps}
    record.fewer_players = sum(len(s.vehicles) < cfg.scene_players for s in played)
    record.max_efficiency_residual = max((s.residual for s in played), default=0.0)
    record.definitions = DEFINITIONS
    rows = _row_values(run, cars, [r for r in results if r.steps])
    if rows is not None:
        taus = rank_agreement(results, rows, records, data)
        record.kendall_tau = taus
        found = [t for per in taus.values() for t in per.values() if t is not None]
        record.mean_kendall_tau = float(np.mean(found)) if found else None
    return SceneShap(results, SceneShapSection(scene_shap=record).dump())


def _method(name: str) -> str:
    if name == "KinematicObservation":
        return f"{name}: each candidate row computed once, each coalition the nearest kept rows"
    return f"{name}: observed in place with the road's vehicle list swapped (no copy)"


def long_table(results: list[SceneDrive], outputs: list[str]) -> pa.Table:
    """``scene_shap.parquet``'s rows: drive, step, player, output, in that nesting."""
    cols: dict[str, list[object]] = {k: [] for k in SCHEMA.names}
    for r in results:
        for s in r.steps:
            for j, vid in enumerate(s.vehicles):
                for o, name in enumerate(outputs):
                    cols["drive"].append(r.drive)
                    cols["step"].append(s.step)
                    cols["vehicle"].append(vid)
                    cols["output"].append(name)
                    cols["value"].append(float(s.values[j, o]))
    return pa.table(cols, schema=SCHEMA)


def _row_values(run: Run, cars: Vehicles, played: list[SceneDrive]) -> pa.Table | None:
    """``vehicles.parquet``'s rows of the drives played (None: the stage wrote none)."""
    name = as_object(cars.section.get("vehicles") or {}, "the vehicles section").get("table")
    if not played or not isinstance(name, str):
        return None
    drives = [r.drive for r in played]
    return pq.read_table(
        run.folder / name,
        columns=["drive", "step", "vehicle", "action", "value"],
        filters=[("drive", "in", drives)],  # the row groups of those drives only
    )


def rank_agreement(
    results: list[SceneDrive],
    rows: pa.Table,
    records: dict[str, DriveRecord],
    data: Ingested,
) -> dict[str, dict[str, float | None]]:
    """Kendall tau per drive and step: the scene values of the recorded action's score
    against the row values of the same cars for that action."""
    by: dict[tuple[str, int, str, str], float] = {}
    for d, t, v, a, x in zip(*(rows.column(c).to_pylist() for c in rows.column_names), strict=True):
        if v is not None:
            by[(d, int(t), a, v)] = float(x)
    out: dict[str, dict[str, float | None]] = {}
    for r in results:
        for s in r.steps:
            a = int(records[r.drive].actions[s.step])
            act = data.actions[a]
            pairs = [
                (float(s.values[j, a]), by[(r.drive, s.step, act, vid)])
                for j, vid in enumerate(s.vehicles)
                if (r.drive, s.step, act, vid) in by
            ]
            tau = kendall_tau([p[0] for p in pairs], [p[1] for p in pairs])
            out.setdefault(r.drive, {})[str(s.step)] = tau
    return out

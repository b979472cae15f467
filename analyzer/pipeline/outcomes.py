"""The outcomes stage: what each action would have led to, by replay (:mod:`analyzer.replay`),
the decision that caused each crash, and how much seeing each feature contributed to what
happened (:mod:`analyzer.outcome_shapley`).

``--outcomes`` chooses the steps that are branched: ``crashes`` (default: every step of
every crashed drive), ``all``, ``none``, or ``N`` (the crashes' steps plus N seeded random
steps of the other drives). Only the drives with branched steps are replayed; the others
are listed as not replayed. A drive that does not replay exactly gets no outcomes, and a
warning. Drives replay on ``--workers`` processes, or as Ray tasks (one a drive); a drive's
outcomes depend only on its recording, so the split does not change a byte.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pyarrow as pa

from analyzer import artefacts as art
from analyzer import columns
from analyzer.background import Background
from analyzer.ingest import Dataset
from analyzer.manifest_schema import Outcomes as OutcomesModel
from analyzer.manifest_schema import OutcomesSection
from analyzer.outcome_shapley import local_values, sampled_values
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from analyzer.replay import Crash, DriveRecord, Replayed, critical_decision, replay
from analyzer.shapley import MLPShapley
from infra.jsontypes import JsonObject
from recorder.qnet import MLP

OUTCOME_ROUNDS = 32
"""Antithetic permutations a step when the outcome game is sampled (more than 14 players
and no groups); each is one replicate of the standard error."""

DEFAULT_GAMMA = 0.99
"""Stable-baselines3's default discount, for a model whose zip does not record its own."""

NOT_REPLAYED = "not replayed: no branched steps"


@dataclass(frozen=True)
class ReplayJob:
    env_id: str
    env_config: JsonObject
    model: str
    gamma: float
    record: DriveRecord
    steps: tuple[int, ...]
    allow_classes: tuple[str, ...] = ()
    """``--allow-class``: see :func:`recorder.scenario.make_env`."""


@lru_cache(maxsize=4)
def _greedy(model: str) -> Callable[[np.ndarray], int]:
    """The DQN's greedy action, as the recorder took it (one per worker process)."""
    from recorder.qnet import load_qnet  # lazy: in the worker process

    qnet = load_qnet(model).qnet

    def act(obs: np.ndarray) -> int:
        return int(np.argmax(qnet.outputs(obs)))

    return act


def replay_job(job: ReplayJob) -> Replayed:
    """One drive's replay and branches, in whatever process runs it."""
    from recorder.scenario import make_env  # lazy: the simulator, in the worker

    env = make_env(job.env_id, job.env_config, allow_classes=job.allow_classes)
    try:
        return replay(env, job.record, _greedy(job.model), job.gamma, job.steps)
    finally:
        env.close()


@dataclass(frozen=True)
class Outcomes:
    replayed: dict[str, str]
    """Each drive's replay status."""
    crashes: list[Crash]
    section: JsonObject


@stage("outcomes")
def run(run: Run, data: Ingested, values: Shap) -> Outcomes | None:
    cfg = run.cfg
    if cfg.outcomes == "none":
        return None
    records = drive_records(data.ds, data.x)
    plan = branch_plan(records, cfg.outcomes, cfg.seed)
    gamma = _gamma(data)
    env_id, config, model = data.spec.env_id, dict(data.ds.env_config), str(data.model_path)
    jobs = [
        ReplayJob(env_id, config, model, gamma, r, s, cfg.allow_class)
        for d, r in records.items()
        if (s := plan.get(d))
    ]
    done = [0]

    def on_drive(_: object) -> None:
        done[0] += 1
        run.report("outcomes", done[0], len(jobs))

    results = run.map(replay_job, jobs, on_drive)
    status = {d: NOT_REPLAYED for d in records}
    status.update({r.drive: r.status for r in results})
    for r in results:
        if not r.exact:
            run.warn(f"drive {r.drive} did not replay ({r.status}): it gets no outcomes")
    exact = [r for r in results if r.exact]
    crashes = [critical_decision(records[r.drive], r) for r in exact if records[r.drive].crashed]
    _write_outcomes(run, data, records, exact)
    _write_crashes(run, data, crashes, status, records)
    players, kind = outcome_players(data, values)
    shap_info = _write_outcome_shap(run, data, values, exact, players, kind)
    section = OutcomesSection(
        outcomes=OutcomesModel(
            policy=str(cfg.outcomes),
            gamma=gamma,
            drives=len(records),
            replayed=len(results),
            exact=len(exact),
            statuses=dict(sorted(Counter(status.values()).items())),
            not_exact={r.drive: r.status for r in results if not r.exact},
            crashed_drives=sum(r.crashed for r in records.values()),
            crashes_explained=len(crashes),
            crashes_avoidable=sum(c.critical_step is not None for c in crashes),
            branched_steps=sum(len(r.branches) for r in exact),
            branch_env_steps=sum(b.length for r in exact for bs in r.branches.values() for b in bs),
            tables=[art.OUTCOMES, art.OUTCOME_SHAP, art.CRASHES],
            players=kind,
            definitions=DEFINITIONS,
            outcome_shap=shap_info,
        )
    )
    return Outcomes(status, crashes, section.dump())


DEFINITIONS = {
    "replay": "the drive re-simulated from its env, config and seed with the recorded "
    "actions; exact when every state matches to 1e-6 and the terminal flags match",
    "branch": "B(t, a): from the replayed state at step t, action a, then the greedy DQN "
    "until the env ends the episode (a crash or its duration)",
    "critical_step": "the last step at which an action other than the chosen one avoids the "
    "crash (its branch does not crash)",
    "outcome_shap": "local outcome Shapley values: u_t(C) = B(t, argmax_a v_a(C; s_t)), the "
    "return-to-go (outcome_shap_*) or the crash indicator (crash_shap_*) of the action the "
    "coalition C of players seen would take; they sum to u_t(all) - u_t(empty)",
}


def drive_records(ds: Dataset, x: np.ndarray) -> dict[str, DriveRecord]:
    """Each recorded drive's arrays (``x``: the states, ``ds.states()``), in the steps
    table's order (sorted by drive and step, so a drive's rows are contiguous), with its
    seed."""
    steps = ds.steps
    seeds: dict[str, int] = {}
    events = ds.events
    if events is not None and events.num_rows:
        for d, k, s in zip(
            events.column("drive").to_pylist(),
            events.column("kind").to_pylist(),
            events.column("seed").to_pylist(),
            strict=True,
        ):
            if k == 0 and s is not None:
                seeds[d] = int(s)
    cols = {
        c: steps.column(c).to_numpy(zero_copy_only=False)
        for c in ("action", "terminated", "truncated", "reward", "collision")
    }
    out: dict[str, DriveRecord] = {}
    for d, (a, b) in drive_rows(ds).items():
        out[d] = DriveRecord(
            d,
            seeds.get(d),
            cols["action"][a:b].astype(np.int64),
            x[a:b],
            cols["terminated"][a:b].astype(bool),
            cols["truncated"][a:b].astype(bool),
            cols["reward"][a:b].astype(np.float64),
            cols["collision"][a:b].astype(bool),
        )
    return out


def drive_rows(ds: Dataset) -> dict[str, tuple[int, int]]:
    """``[start, end)`` of each drive's rows in the steps table."""
    drives = np.asarray(ds.steps.column("drive").to_pylist(), dtype=object)
    if not len(drives):
        return {}
    starts = np.concatenate([[0], np.flatnonzero(drives[1:] != drives[:-1]) + 1])
    ends = np.concatenate([starts[1:], [len(drives)]])
    return {str(drives[a]): (int(a), int(b)) for a, b in zip(starts, ends, strict=True)}


def branch_plan(
    records: dict[str, DriveRecord], policy: str | int, seed: int
) -> dict[str, tuple[int, ...]]:
    """The steps to branch, by drive: see the module docstring."""
    plan = {
        d: tuple(range(len(r.actions))) for d, r in records.items() if policy == "all" or r.crashed
    }
    if isinstance(policy, int) and policy > 0:
        others = [
            (d, t) for d, r in records.items() if not r.crashed for t in range(len(r.actions))
        ]
        rng = np.random.default_rng([seed, 37])
        pick = rng.choice(len(others), min(policy, len(others)), replace=False)
        extra: dict[str, list[int]] = {}
        for i in sorted(int(i) for i in pick):
            d, t = others[i]
            extra.setdefault(d, []).append(t)
        plan.update({d: tuple(ts) for d, ts in extra.items()})
    return plan


def _gamma(data: Ingested) -> float:
    from recorder.qnet import load_qnet  # lazy: as in _greedy

    gamma = load_qnet(data.model_path).gamma
    return DEFAULT_GAMMA if gamma is None else gamma


def _write_outcomes(
    run: Run, data: Ingested, records: dict[str, DriveRecord], exact: list[Replayed]
) -> None:
    fields = [name for name, _ in art.BRANCH_FIELDS]
    rows: dict[str, list[object]] = {k: [] for k in ("drive", "step", "action", *fields)}
    for r in exact:
        rec = records[r.drive]
        for t in sorted(r.branches):
            for b in r.branches[t]:
                rows["drive"].append(r.drive)
                rows["step"].append(t)
                rows["action"].append(data.actions[b.action])
                rows["recorded"].append(b.action == int(rec.actions[t]))
                for name in fields[1:]:
                    rows[name].append(getattr(b, name))
    schema = pa.schema(
        [("drive", pa.string()), ("step", pa.int64()), ("action", pa.string())]
        + [(name, pa.type_for_alias(kind)) for name, kind in art.BRANCH_FIELDS]
    )
    art.write_parquet(pa.table(rows, schema=schema), run.folder / art.OUTCOMES)


def _write_crashes(
    run: Run,
    data: Ingested,
    crashes: list[Crash],
    status: dict[str, str],
    records: dict[str, DriveRecord],
) -> None:
    """Every crashed drive, explained or not (then with its replay status)."""
    told = {c.drive: c for c in crashes}
    rows: dict[str, list[object]] = {name: [] for name, _ in art.CRASH_FIELDS}
    for d, rec in records.items():
        if not rec.crashed:
            continue
        c = told.get(d)
        chosen = c.chosen_action if c else None
        rows["drive"].append(d)
        rows["crash_step"].append(len(rec.actions) - 1)
        rows["critical_step"].append(c.critical_step if c else None)
        rows["chosen_action"].append(data.actions[chosen] if chosen is not None else None)
        rows["avoiding_actions"].append([data.actions[a] for a in c.avoiding_actions] if c else [])
        rows["replay_status"].append(status[d])
    schema = pa.schema(
        [
            (name, pa.list_(pa.string()) if kind == "list<string>" else pa.type_for_alias(kind))
            for name, kind in art.CRASH_FIELDS
        ]
    )
    art.write_parquet(pa.table(rows, schema=schema), run.folder / art.CRASHES)


def outcome_players(data: Ingested, values: Shap) -> tuple[list[str], str]:
    """The outcome game's players: the groups where the analysis uses groups, else the
    features."""
    if values.method != "exact" and values.groups:
        return list(values.groups), "groups"
    return list(data.features), "features"


def _write_outcome_shap(
    run: Run,
    data: Ingested,
    values: Shap,
    exact: list[Replayed],
    players: list[str],
    kind: str,
) -> JsonObject:
    starts = {d: a for d, (a, _) in drive_rows(data.ds).items()}
    keys = [(r.drive, t) for r in exact for t in sorted(r.branches)]
    branches = {(r.drive, t): r.branches[t] for r in exact for t in r.branches}
    x = data.x[[starts[d] + t for d, t in keys]] if keys else np.zeros((0, len(data.features)))
    a = len(data.actions)
    rtg = np.asarray([[b.return_to_go for b in branches[k]] for k in keys]).reshape(len(keys), a)
    crash = np.asarray([[float(b.crashed) for b in branches[k]] for k in keys]).reshape(
        len(keys), a
    )
    bg = values.background
    cols: dict[str, list[str] | list[int] | np.ndarray] = {
        "drive": [k[0] for k in keys],
        "step": [k[1] for k in keys],
    }
    info: JsonObject = {}
    sampled = kind == "features" and values.method != "exact"
    if not sampled:
        ex = MLPShapley(data.qnet.linears(), bg.states, bg.weights, activation=data.qnet.activation)
        groups = None
        if kind == "groups":
            groups = [[data.features.index(f) for f in values.groups[g]] for g in players]
        v = ex.coalition_values(x, groups) if len(x) else np.zeros((0, 2 ** len(players), 1))
        phi_r = local_values(v, rtg) if len(x) else np.zeros((0, len(players)))
        phi_c = local_values(v, crash) if len(x) else np.zeros((0, len(players)))
        seen = np.argmax(v, axis=-1) if len(x) else np.zeros((0, 2), np.int64)
        cols["action_seeing_none"] = [data.actions[a] for a in seen[:, 0]]
        cols["action_seeing_all"] = [data.actions[a] for a in seen[:, -1]]
        info["method"] = "exact: every coalition of the players"
    else:
        phi_r, se_r, phi_c, se_c = _sampled(data, bg, x, rtg, crash, run.cfg.seed)
        for j, p in enumerate(players):
            cols[columns.outcome_shap_column(p) + "_se"] = se_r[:, j]
            cols[columns.crash_shap_column(p) + "_se"] = se_c[:, j]
        info["method"] = f"sampled: {OUTCOME_ROUNDS} antithetic permutations a step"
    for j, p in enumerate(players):
        cols[columns.outcome_shap_column(p)] = phi_r[:, j]
        cols[columns.crash_shap_column(p)] = phi_c[:, j]
    art.write_parquet(pa.table(cols), run.folder / art.OUTCOME_SHAP)
    if len(x) and not sampled:
        total = np.take_along_axis(rtg, seen[:, -1:], 1) - np.take_along_axis(rtg, seen[:, :1], 1)
        info["max_efficiency_residual"] = float(np.max(np.abs(phi_r.sum(1) - total[:, 0])))
    return info


def _sampled(
    data: Ingested, bg: Background, x: np.ndarray, rtg: np.ndarray, crash: np.ndarray, seed: int
) -> tuple[np.ndarray, ...]:
    """The outcome games sampled, step by step (see :class:`_CoalitionPolicy`)."""
    m = len(data.features)
    out = [np.zeros((len(x), m)) for _ in range(4)]
    for i, xi in enumerate(x):
        policy = _CoalitionPolicy(data.qnet, bg.states, bg.weights, xi)
        for k, outcome in enumerate((rtg[i], crash[i])):
            s = sampled_values(policy.game(outcome), m, OUTCOME_ROUNDS, seed)
            out[2 * k][i], out[2 * k + 1][i] = s.values, s.se
    return out[0], out[1], out[2], out[3]


class _CoalitionPolicy:
    """``pi_C(x)`` for any coalition mask, from its values over the whole background;
    remembered, since both games walk the same permutations (same seed)."""

    def __init__(
        self, qnet: MLP, background: np.ndarray, weights: np.ndarray, x: np.ndarray
    ) -> None:
        self.qnet, self.bg, self.x = qnet, background, x
        self.w = np.asarray(weights, float) / np.sum(weights)
        self.seen: dict[bytes, int] = {}

    def actions(self, masks: np.ndarray) -> np.ndarray:
        todo = [mk for mk in masks if mk.tobytes() not in self.seen]
        if todo:
            m = len(self.x)
            mixed = np.where(np.asarray(todo)[:, None, :], self.x[None, None, :], self.bg[None])
            q = self.qnet.outputs(mixed.reshape(-1, m).astype(np.float32)).astype(np.float64)
            v = np.einsum("b,kba->ka", self.w, q.reshape(len(todo), len(self.bg), -1))
            for mk, a in zip(todo, np.argmax(v, axis=1).tolist(), strict=True):
                self.seen[mk.tobytes()] = a
        return np.asarray([self.seen[mk.tobytes()] for mk in masks])

    def game(self, outcome: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        return lambda masks: outcome[self.actions(masks)]

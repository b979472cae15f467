"""Stage 6, VIPER: one decision tree that is the policy (:mod:`analyzer.viper`), saved
beside the forest, with its open-loop accuracy and its closed loop next to the DQN's, the
forest's and a plain tree's of the same depth.

Depth by outcome: one tree per depth of :data:`analyzer.viper.SWEEP_DEPTHS`, fitted on
Q-DAgger's final aggregated, Q-weighted dataset, drives the analysis' seeded episodes;
the table (depth, collision rate, mean return, agreement, within the goal) and the
smallest depth within the goal go to ``fidelity.json``'s ``viper.depth_sweep``. Where such
a depth exists its tree is the one saved (and ``viper.saved`` says so); else Q-DAgger's
tree of ``--viper-depth``, as before. The depth is chosen on the episodes it is reported
on: the table is a sweep, not a held-out test. A tree equal to another (a cap past the
depth a tree grows to) is driven once. The sweep's time is ``timings.viper_depth_sweep_s``.

Speed (issue 37): the sweep's trees, Q-DAgger's and the plain tree drive each seed's
episode together (:func:`analyzer.viper.drive_together`: one env while they agree, a copy
where they part), and Q-DAgger's episodes are jobs on the run's executor, one pool for the
stage. The figures are the same bits as each tree driving alone (:data:`APART`, the
baseline bench/viper_speed.py times).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, TypeAlias

import numpy as np

from analyzer import artefacts as art
from analyzer import viper as vp
from analyzer.distill import DRIVING_KEYS, ForestPolicy, open_loop
from analyzer.forest import save_tree_skops
from analyzer.pipeline.closed_loop import ClosedLoop
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.selection import Selected
from analyzer.pipeline.stage import Run, stage
from infra.executors import Executor
from infra.executors import plain as channel_free
from infra.jsontypes import JsonMapping, JsonObject, JsonValue, as_int, as_object
from infra.seeding import episode_seeds
from recorder.evaluate import EpisodeStats, run_episodes, summarise
from recorder.policies import env_action_names
from recorder.qnet import load_qnet
from recorder.scenario import make_env

if TYPE_CHECKING:
    # a fitted tree; sklearn is slow to import (and ships no types)
    import gymnasium as gym
    from sklearn.tree import DecisionTreeClassifier as Tree

    from analyzer.forest import FlatForest

CHUNK = 5
"""Episodes a job: small enough to keep the bar moving and the workers even."""


Driving = JsonObject
"""One policy's driving figures on the seeded episodes (:data:`analyzer.distill.DRIVING_KEYS`:
collision rate, mean return, agreement, gaps, ...)."""


@dataclass(frozen=True)
class Engine:
    """How the stage drives its episodes, not what they give: the same seed gives the same
    bits either way (tests/analyzer/test_viper.py), so it is no setting of the analysis."""

    together: bool = True
    """The sweep's trees, Q-DAgger's and the plain tree drive each seed's episode together
    (:func:`analyzer.viper.drive_together`); False: each tree its own episodes."""
    spread_fit: bool = True
    """Q-DAgger's episodes are jobs on the run's executor; False: one after another, here."""


APART = Engine(together=False, spread_fit=False)
"""The stage as it was before issue 37 (each tree alone, Q-DAgger in this process)."""


@dataclass(frozen=True)
class Viper:
    summary: JsonObject
    """``fidelity.json``'s ``viper`` (written by the fidelity stage)."""
    section: JsonObject = field(default_factory=dict)


@stage("viper")
def run(
    run: Run,
    data: Ingested,
    sel: Selected,
    forest: Distilled,
    closed: ClosedLoop | None,
    engine: Engine = Engine(),
) -> Viper | None:
    """The VIPER tree (:mod:`analyzer.viper`), saved as ``surrogate_viper.skops`` and
    flattened, with its open-loop accuracy on the held-out drives and its closed loop
    beside the DQN's, the forest's and a plain tree's of the same depth (fitted on the
    recorded steps without DAgger), on the analysis' seeded episodes; and the depth sweep
    (module docstring). None where the closed loop did not run, or with ``--no-viper``."""
    cfg = run.cfg
    vc = cfg.viper
    if not vc.enabled or closed is None:
        return None
    with run.executor as ex:
        return _run(run, ex, data, sel, forest, closed, engine)


def _run(
    run: Run,
    ex: Executor,
    data: Ingested,
    sel: Selected,
    forest: Distilled,
    closed: ClosedLoop,
    engine: Engine,
) -> Viper:
    """:func:`run`'s work, every episode on ``ex`` (one pool for the stage)."""
    cfg = run.cfg
    vc = cfg.viper
    features, actions = sel.features, data.actions
    y = data.ds.steps.column("action").to_numpy().astype(np.int64)
    test = forest.test
    dagger, info, final = _extract(run, ex, data, sel, test, engine)
    dqn = as_object(closed.summary["dqn"], "closed loop dqn")
    drive = partial(_drive_together if engine.together else _drive, run, ex, data, sel)
    xs = data.x[:, sel.idx]

    def plain_tree(depth: int) -> Tree:
        return vp.fit_tree(xs[~test], y[~test], None, features, depth, cfg.seed)

    # driven with the sweep's trees, where they share steps: the trees saved and compared
    # unless a depth is within the goal (then the sweep's tree, and a plain one of its depth)
    guess = [dagger, plain_tree(vc.max_depth)] if engine.together else []
    swept, distinct, driven, table, chosen = _sweep(run, final, features, drive, dqn, guess)
    saved = _saved(vc, chosen, info)
    tree = dict(swept)[chosen] if chosen is not None else dagger
    cap = as_int(saved["depth"], "viper depth")
    plain = guess[1] if guess and cap == vc.max_depth else plain_tree(cap)
    viper_drive, plain_drive = _drive_both(drive, distinct, driven, tree, plain)

    save_tree_skops(tree, run.folder / art.SURROGATE_VIPER)
    flat = vp.flatten(tree, features, actions)
    flat.save_npz(run.folder / art.SURROGATE_VIPER_TREE)
    pred, plain_pred = _predict(flat, xs), _predict(vp.flatten(plain, features, actions), xs)
    summary: JsonObject = {
        "depth": int(tree.get_depth()),
        "leaves": int(tree.get_n_leaves()),
        "features": list(features),
        "files": [art.SURROGATE_VIPER, art.SURROGATE_VIPER_TREE],
        **info,
        "saved": saved,
        "open_loop": open_loop(y[test], pred[test], actions),
        "closed_loop": {
            "episodes": cfg.closed_loop_episodes,
            "seed": cfg.seed,
            "viper": viper_drive,
            "plain_tree": plain_drive,
            "dqn": dqn,
            "forest": closed.summary["surrogate"],
        },
        "plain_tree": {
            "description": f"a DecisionTreeClassifier of depth {cap} fitted on the "
            "recorded training drives, unweighted, without DAgger",
            "depth": int(plain.get_depth()),
            "leaves": int(plain.get_n_leaves()),
            "open_loop": open_loop(y[test], plain_pred[test], actions),
        },
        "forest_open_loop_accuracy": forest.open_loop["accuracy"],
        "goal": dict(_goal(int(tree.get_depth()), viper_drive, dqn)),
        "depth_sweep": _sweep_record(
            run, table, chosen, len(final.y), len(_distinct([t for _, t in swept])), dqn
        ),
    }
    return Viper(summary)


def _extract(
    run: Run, ex: Executor, data: Ingested, sel: Selected, test: np.ndarray, engine: Engine
) -> tuple[Tree, JsonObject, vp.Aggregated]:
    """Q-DAgger's tree of ``--viper-depth``, its record and its final dataset, its
    episodes on ``ex`` where the engine spreads them."""
    cfg = run.cfg

    def on_iteration(done: int, total: int) -> None:
        run.report("viper", done, total)

    return vp.extract(
        data.qnet,
        data.spec.env_id,
        data.ds.env_config,
        sel.idx,
        sel.features,
        data.actions,
        cfg.viper,
        cfg.seed,
        on_iteration,
        recorded=data.x[~test] if cfg.viper.start_from_recorded else None,
        allow_classes=cfg.allow_class,
        visit=partial(_visit, ex, data, sel, cfg.allow_class) if engine.spread_fit else None,
    )


def _predict(flat: FlatForest, xs: np.ndarray) -> np.ndarray:
    """A flattened tree's action at each of the selected-feature states ``xs``."""
    chosen: np.ndarray = np.asarray(flat.classes)[flat.predict(xs)]
    return chosen


Drive: TypeAlias = "Callable[[Sequence[Tree], str], list[Driving]]"
""":func:`_drive` with its run, data and selection bound: trees and a bar's label."""


def _sweep(
    run: Run,
    final: vp.Aggregated,
    features: Sequence[str],
    drive: Drive,
    dqn: Driving,
    also: Sequence[Tree] = (),
) -> tuple[list[tuple[int, Tree]], list[Tree], list[Driving], list[JsonObject], int | None]:
    """The depth sweep: one tree a depth of :data:`analyzer.viper.SWEEP_DEPTHS` fitted on
    Q-DAgger's ``final`` dataset, each distinct tree driven once, with the trees ``also``
    (driven beside them, not in the table); ``(swept, distinct, driven, table, chosen
    depth or None)``. Its time is ``timings.viper_depth_sweep_s``."""
    t0 = time.perf_counter()
    cfg = run.cfg
    depths = vp.SWEEP_DEPTHS if cfg.viper.depth_sweep else ()
    swept = [(d, vp.fit_tree(final.x, final.y, final.w, features, d, cfg.seed)) for d in depths]
    distinct = _distinct([t for _, t in swept] + list(also))
    driven = drive(distinct, "viper depths")
    table = _sweep_table(swept, distinct, driven, dqn)
    chosen = vp.choose_depth(table)
    run.timings["viper_depth_sweep_s"] = time.perf_counter() - t0
    return swept, distinct, driven, table, chosen


def _drive_both(
    drive: Drive,
    distinct: Sequence[Tree],
    driven: Sequence[Driving],
    tree: Tree,
    plain: Tree,
) -> tuple[Driving, Driving]:
    """The saved tree's and the plain tree's driving figures; a tree driven already is not
    driven again."""
    known = [
        next((driven[i] for i, u in enumerate(distinct) if vp.same_tree(u, t)), None)
        for t in (tree, plain)
    ]
    todo = [t for t, k in zip((tree, plain), known, strict=True) if k is None]
    got = iter(drive(todo, "viper closed loop"))
    mine, theirs = (k if k is not None else next(got) for k in known)
    return mine, theirs


def _saved(vc: vp.ViperConfig, chosen: int | None, info: JsonMapping) -> JsonObject:
    """``viper.saved``: which tree is saved (the sweep's, where a depth is within the goal,
    else Q-DAgger's) and why, in words."""
    if chosen is not None:
        return {
            "tree": "depth_sweep",
            "depth": chosen,
            "text": f"the depth sweep's tree of depth cap {chosen}, fitted on Q-DAgger's final "
            "dataset: the smallest depth within the goal's closed-loop margins (Q-DAgger's "
            f"own tree of depth {vc.max_depth} was not saved)",
        }
    return {
        "tree": "q_dagger",
        "depth": vc.max_depth,
        "text": f"Q-DAgger's tree of iteration {info['chosen_iteration']} (--viper-depth "
        f"{vc.max_depth}): "
        + (
            "no depth of the sweep is within the goal's margins"
            if vc.depth_sweep
            else "the depths were not swept"
        ),
    }


def _goal(depth: int, viper: Driving, dqn: Driving) -> dict[str, bool]:
    """The paper's goal for the tree: depth at most 6, the DQN's collision rate within one
    point, its mean return within 2 %, and 95 % agreement; ``met`` if all four hold."""
    goal = {
        "depth_at_most_6": depth <= 6,
        "collision_rate_within_1_point": vp.collisions_within(
            vp.driving_number(viper, "collision_rate"), vp.driving_number(dqn, "collision_rate")
        ),
        "mean_return_within_2_percent": vp.return_within(
            vp.driving_number(viper, "mean_return"), vp.driving_number(dqn, "mean_return")
        ),
        "agreement_at_least_95_percent": (vp.driving_number(viper, "agreement") or 0.0) >= 0.95,
    }
    goal["met"] = all(goal.values())
    return goal


def _sweep_record(
    run: Run,
    table: list[JsonObject],
    chosen: int | None,
    states: int,
    trees: int,
    dqn: Driving,
) -> JsonObject:
    """``viper.depth_sweep``: the table, the depth chosen, and the rule, in words."""
    cfg = run.cfg
    return {
        "table": list(table),
        "chosen_depth": chosen,
        "choice": (
            f"depth {chosen}: the smallest within the goal"
            if chosen is not None
            else f"none: no depth from {vp.SWEEP_DEPTHS[0]} to {vp.SWEEP_DEPTHS[-1]} is "
            "within the goal"
            if cfg.viper.depth_sweep
            else "not swept (--no-viper-depth-sweep)"
        ),
        "rule": f"the smallest depth whose collision rate is within "
        f"{vp.COLLISION_POINTS * 100:g} point of the DQN's and whose mean return is within "
        f"{vp.RETURN_SHARE:.0%} of the DQN's, on the analysis' {cfg.closed_loop_episodes} "
        "seeded episodes (the episodes the table reports: a sweep, not a held-out test)",
        "fitted_on": f"Q-DAgger's final aggregated dataset: {states} states, labelled "
        "with the DQN's action, weighted by l(s); one tree a depth, no DAgger rerun",
        "trees_driven": trees,
        "dqn": {k: dqn[k] for k in ("collision_rate", "mean_return")},
    }


def _distinct(trees: Sequence[Tree]) -> list[Tree]:
    out: list[Tree] = []
    for t in trees:
        if not any(vp.same_tree(t, u) for u in out):
            out.append(t)
    return out


def _index(distinct: Sequence[Tree], tree: Tree) -> int:
    return next(i for i, t in enumerate(distinct) if vp.same_tree(t, tree))


def _sweep_table(
    swept: Sequence[tuple[int, Tree]],
    distinct: Sequence[Tree],
    driven: Sequence[Driving],
    dqn: Driving,
) -> list[JsonObject]:
    rows: list[JsonObject] = []
    for d, t in swept:
        s = driven[_index(distinct, t)]
        first = next(e for e, u in swept if vp.same_tree(u, t))
        rows.append(
            {
                "depth": d,
                "tree_depth": int(t.get_depth()),
                "leaves": int(t.get_n_leaves()),
                "collision_rate": s["collision_rate"],
                "mean_return": s["mean_return"],
                "agreement": s["agreement"],
                "within_goal": vp.within_goal(s, dqn),
                "same_tree_as_depth": first if first != d else None,
            }
        )
    return rows


def _drive(
    run: Run, ex: Executor, data: Ingested, sel: Selected, trees: Sequence[Tree], label: str
) -> list[Driving]:
    """Each tree on the analysis' seeded episodes, every tree's episodes in one pool (or as
    Ray tasks); the driving figures of each (:data:`DRIVING_KEYS`). An episode depends only
    on its tree and its seed, so the split does not change the results."""
    if not trees:
        return []
    cfg = run.cfg
    seeds = episode_seeds(cfg.seed, cfg.closed_loop_episodes)
    npzs = []
    for i, t in enumerate(trees):
        npzs.append(run.folder / f".viper_drive_{i}.npz")
        vp.flatten(t, sel.features, data.actions).save_npz(npzs[-1])
    jobs = [
        (i, str(npz), str(data.model_path), tuple(sel.idx), seeds[j : j + CHUNK])
        for i, npz in enumerate(npzs)
        for j in range(0, len(seeds), CHUNK)
    ]
    config, env_id = dict(data.ds.env_config), data.spec.env_id
    work = [(*job, config, env_id, cfg.allow_class) for job in jobs]
    results: dict[tuple[int, int], EpisodeStats] = {}
    total = len(trees) * len(seeds)

    def take(out: tuple[int, list[EpisodeStats]]) -> None:
        i, stats = out
        results.update({(i, s.seed): s for s in stats})
        run.report(label, len(results), total)

    try:
        ex.map(channel_free(_episodes), work, take)
    finally:
        for npz in npzs:
            npz.unlink(missing_ok=True)
    return _figures([[results[(i, seed)] for seed in seeds] for i in range(len(trees))])


def _drive_together(
    run: Run, ex: Executor, data: Ingested, sel: Selected, trees: Sequence[Tree], label: str
) -> list[Driving]:
    """:func:`_drive`'s figures, from each seed's episode driven by all ``trees`` together
    (:func:`analyzer.viper.drive_together`), a job a chunk of seeds."""
    if not trees:
        return []
    cfg = run.cfg
    seeds = episode_seeds(cfg.seed, cfg.closed_loop_episodes)
    flats = tuple(vp.flatten(t, sel.features, data.actions) for t in trees)
    model, cols, config = str(data.model_path), tuple(sel.idx), dict(data.ds.env_config)
    jobs: list[TogetherJob] = [
        (flats, model, cols, tuple(seeds[j : j + CHUNK]), config, data.spec.env_id, cfg.allow_class)
        for j in range(0, len(seeds), CHUNK)
    ]
    done = [0]

    def take(out: list[list[EpisodeStats]]) -> None:
        done[0] += sum(map(len, out))
        run.report(label, done[0], len(trees) * len(seeds))

    got = ex.map(channel_free(_together), jobs, take)
    return _figures([[s for part in got for s in part[i]] for i in range(len(trees))])


def _figures(episodes: Sequence[Sequence[EpisodeStats]]) -> list[Driving]:
    """Each driver's :data:`DRIVING_KEYS`, from its episodes in seed order."""
    summaries = [summarise(list(e)) for e in episodes]
    return [{k: _figure(d[k], k) for k in DRIVING_KEYS} for d in map(dict, summaries)]


def _figure(value: object, key: str) -> JsonValue:
    """One driving figure as :func:`recorder.evaluate.summarise` made it: a number, null,
    or a map of numbers (by reward, by action)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return as_object(value, key)


EpisodesJob = tuple[int, str, str, tuple[int, ...], Sequence[int], JsonObject, str, tuple[str, ...]]
"""(tree, its npz, the model, the selected columns, seeds, env config, env id, classes)"""


def _episodes(job: EpisodesJob) -> tuple[int, list[EpisodeStats]]:
    """One chunk of one tree's episodes, in whatever process runs it."""
    i, npz, model, cols, seeds, config, env_id, allow = job
    factory = partial(ForestPolicy, npz, model, cols)
    return i, run_episodes(factory, list(seeds), config, env_id=env_id, allow_classes=allow)


TogetherJob = tuple[
    tuple["FlatForest", ...],
    str,
    tuple[int, ...],
    tuple[int, ...],
    JsonObject,
    str,
    tuple[str, ...],
]
"""(the flattened trees, the model, the selected columns, seeds, env config, env id, classes)"""


_ENV: list[tuple[str, gym.Env[np.ndarray, int]]] = []
"""This process's last env and its key: a new env's first ``reset`` takes about 150 ms, a
job's episodes a second or less; an episode depends only on its seed, not on the env's past."""


def _env(env_id: str, config: JsonObject, allow: tuple[str, ...]) -> gym.Env[np.ndarray, int]:
    """An env of ``env_id`` and ``config``, this process's last one where it is the same."""
    key = json.dumps([env_id, config, allow], sort_keys=True)
    if not _ENV or _ENV[0][0] != key:
        while _ENV:
            _ENV.pop()[1].close()
        _ENV.append((key, make_env(env_id, config, allow_classes=allow)))
    return _ENV[0][1]


def _together(job: TogetherJob) -> list[list[EpisodeStats]]:
    """Every tree's episodes on one chunk of seeds, driven together, in whatever process."""
    flats, model, cols, seeds, config, env_id, allow = job
    env = _env(env_id, config, allow)
    qnet = load_qnet(model).qnet
    return vp.drive_together(env, flats, qnet, cols, seeds, env_action_names(env))


VisitJob = tuple[
    "FlatForest | None", str, tuple[int, ...], tuple[int, ...], JsonObject, str, tuple[str, ...]
]
"""(the flattened tree or None for the DQN, the model, the columns, seeds, env config, env
id, classes)"""


def _visit(
    ex: Executor,
    data: Ingested,
    sel: Selected,
    allow: tuple[str, ...],
    flat: FlatForest | None,
    groups: Sequence[Sequence[int]],
) -> list[vp.Visited]:
    """A :data:`analyzer.viper.Visit` on ``ex``: the seeds dealt round to one job a worker
    (on a busy machine each job's round trip costs up to 0.1 s, an episode 0.2 to 0.4 s),
    the visits in the order asked."""
    config, env_id = dict(data.ds.env_config), data.spec.env_id
    model, cols = str(data.model_path), tuple(sel.idx)
    seeds = [s for group in groups for s in group]
    n = max(1, min(ex.workers, len(seeds)))
    jobs: list[VisitJob] = [
        (flat, model, cols, tuple(seeds[k::n]), config, env_id, allow) for k in range(n)
    ]
    got = ex.map(channel_free(_visit_job), jobs)
    episodes = iter([got[i % n][i // n] for i in range(len(seeds))])
    return [vp.joined([next(episodes) for _ in group]) for group in groups]


def _visit_job(job: VisitJob) -> list[vp.Visited]:
    """One job of :func:`_visit`, in whatever process runs it: a visit an episode."""
    flat, model, cols, seeds, config, env_id, allow = job
    env = _env(env_id, config, allow)
    policy = vp.driver(flat, load_qnet(model).qnet, cols)
    return [vp.visit_episodes(env, policy, [seed]) for seed in seeds]

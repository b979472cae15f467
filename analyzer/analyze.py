"""``shapdrive analyze``: from recorded drives to explanations, a surrogate forest and
its fidelity, written as one analysis folder (its layout: :mod:`analyzer.artefacts`).

The work is a sequence of named stages, each returning what it made and the manifest
section it owns, so that every number in ``manifest.json`` can be traced to its stage:

1. :func:`ingest_stage`: drives, names and the attached model, checked;
2. :func:`shap_stage`: exact SHAP of every action's Q (Eq. 8-11);
3. :func:`selection_stage`: the features D* (Sec. IV-B);
4. :func:`distill_stage`: the forest and its open-loop fidelity (Sec. IV-C);
5. :func:`closed_loop_stage`: the forest and the DQN driving the same seeded episodes;
6. :func:`write_tables`, :func:`write_timelines`, :func:`write_figures`;
7. :func:`build_manifest`.

The folder is built under a temporary name beside ``--out`` and renamed at the end, so
an interrupted run leaves nothing that looks complete. The same inputs and seed give the
same ``steps.parquet``, byte for byte.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from analyzer import artefacts as art
from analyzer.pipeline.config import AnalyzeConfig
from analyzer.sampling import ESTIMATOR, MIN_ROUNDS, RESOLUTION
from infra.files import DiskFullError, atomic_dir, is_full
from infra.versions import ANALYSIS, package_versions

log = logging.getLogger(__name__)

MIN_TEST_DRIVES = 5
"""Fewer held-out drives than this and the open-loop accuracy gets a warning: one drive's
accuracy says little about the policy."""

Progress = Callable[[str, int, int], None]


def analyze(cfg: AnalyzeConfig, progress: Progress | None = None) -> Path:
    """Run the whole analysis; returns the analysis folder (the URI, for a URI ``out``).

    ``progress(stage, done, total)`` reports long stages: ``shap`` (states) and
    ``closed loop`` (episodes).
    """
    from infra.storage import is_uri

    if is_uri(cfg.out):
        return _analyze_to_uri(cfg, progress)  # type: ignore[return-value]
    out = Path(cfg.out)
    try:
        with atomic_dir(out, overwrite=cfg.overwrite) as tmp:
            _run(cfg, tmp, progress)
    except OSError as e:
        if is_full(e):
            raise DiskFullError(
                f"the analysis could not be written to {out.parent}: {e.strerror or e} "
                "(the disk, a quota or a file-size limit is full). Nothing was left behind; "
                "free some space, or give --out a folder on another disk, and run it again",
                e.errno,
            ) from e
        raise
    return out


def _analyze_to_uri(cfg: AnalyzeConfig, progress: Progress | None) -> str:
    """Build the folder on local disk, then upload it with ``manifest.json`` last, so an
    interrupted upload leaves a folder every reader refuses as incomplete."""
    from dataclasses import replace

    from infra import storage

    uri = str(cfg.out)
    if storage.exists(uri) and not cfg.overwrite:
        raise FileExistsError(f"{uri} exists; choose another --out or pass --overwrite")
    with tempfile.TemporaryDirectory(prefix="shapdrive-out-") as d:
        local = analyze(replace(cfg, out=Path(d) / "analysis", overwrite=False), progress)
        storage.upload_folder(local, uri, last=art.MANIFEST, replace=cfg.overwrite)
    return uri


def _run(cfg: AnalyzeConfig, tmp: Path, progress: Progress | None) -> None:
    timings: dict[str, float] = {}
    runner = None
    if cfg.executor == "ray":
        from analyzer.cluster import RayRunner

        runner = RayRunner(cfg.ray_address)
        if runner.nodes > 1 and cfg.closed_loop_episodes > 0 and _is_private(tmp):
            raise ValueError(
                f"the analysis is being built in {tmp.parent}, on this machine's temporary "
                "disk, which the closed-loop tasks on the cluster's other nodes cannot read: "
                "give --out a path every node sees (or --episodes 0)"
            )

    def timed(name: str, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter()
        result = fn(*args)
        timings[name] = time.perf_counter() - t0
        return result

    data = timed("ingest_s", ingest_stage, cfg, tmp, runner)
    shap = timed("shap_s", shap_stage, cfg, data, progress, tmp, runner)
    sel = selection_stage(cfg, data, shap)
    forest = timed("distill_s", distill_stage, cfg, data, sel, tmp)
    closed = timed("closed_loop_s", closed_loop_stage, cfg, data, sel, tmp, progress, runner)
    faith = timed("faithfulness_s", faithfulness_stage, cfg, data, shap, forest, tmp, progress)
    viper = timed("viper_s", viper_stage, cfg, data, sel, forest, closed, tmp, progress, runner)
    if viper is not None:
        closed = {**closed, "viper": viper} if closed else None
    tables = timed("write_s", write_tables, tmp, data, shap, sel, forest, closed)
    aid = art.analysis_id(
        data.ds.model_sha256, [s.sha256 for s in data.ds.sources], cfg.id_settings()
    )
    if cfg.timelines != "none":
        timed("timelines_s", write_timelines, cfg, tmp, data, tables, aid)
    timed("figures_s", write_figures, cfg, tmp, data, shap, sel, forest)
    manifest = build_manifest(cfg, tmp, aid, data, shap, sel, forest, closed, timings, tables)
    manifest["faithfulness"] = {k: v for k, v in faith.items() if k != "curves"}
    (tmp / art.MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def _is_private(tmp: Path) -> bool:
    """Whether ``tmp`` is the local build folder of a URI ``--out``."""
    return tmp.parent.name.startswith("shapdrive-out-")


# -- 1. ingest ---------------------------------------------------------------------------


@dataclass
class Ingested:
    """The recorded steps, their scenario, and the attached model that explains them."""

    ds: Any  # analyzer.ingest.Dataset
    model_path: Path
    qnet: Any
    x: np.ndarray  # (n, M) float64
    q: np.ndarray  # (n, A): the model's Q-values, float64
    q_drift: float

    @property
    def features(self) -> tuple[str, ...]:
        return self.ds.features

    def warn(self, message: str) -> None:
        """Log ``message`` and keep it in the manifest's ``warnings``."""
        log.warning(message)
        self.ds.warnings.append(message)

    @property
    def actions(self) -> tuple[str, ...]:
        return self.ds.actions

    def manifest(self) -> dict[str, Any]:
        ds, spec = self.ds, self.ds.spec
        return {
            "inputs": [
                {
                    "path": str(s.path),
                    "sha256": s.sha256,
                    "steps": s.steps,
                    "drives": s.drives,
                    "status": s.status,
                    "recovered": s.recovered,
                }
                for s in ds.sources
            ],
            "warnings": ds.warnings,
            "model_sha256": ds.model_sha256,
            "env_id": spec.env_id,
            "env_config": ds.env_config,
            "observation": spec.observation,
            "step_seconds": spec.dt,
            "features": list(self.features),
            "feature_specs": [f.to_dict() for f in spec.features],
            "groups": spec.groups,
            "actions": list(self.actions),
            "reward_terms": list(spec.reward_terms),
            "steps": len(self.x),
            "drives": len(np.unique(ds.steps.column("drive").to_numpy(zero_copy_only=False))),
        }


def ingest_stage(cfg: AnalyzeConfig, tmp: Path, runner: Any = None) -> Ingested:
    """Load the drives (:func:`analyzer.ingest.load`) and check that the attached model,
    loaded with the recording's sizes, reproduces the recorded Q-values."""
    from analyzer.ingest import load
    from recorder.qnet import load_qnet

    ds = load(cfg.inputs, workers=cfg.workers, file_map=runner.file_map if runner else None)
    model_path = tmp / art.MODEL
    model_path.write_bytes(ds.model)
    model = load_qnet(
        model_path,
        inputs=len(ds.features),
        outputs=len(ds.actions),
        against=f"the recording ({ds.spec.env_id})",
    )
    if model.sha256 != ds.model_sha256:
        raise ValueError("the attached model's sha256 does not match the recording")
    x = ds.states()
    q = model.qnet.q_values(x.astype(np.float32)).astype(np.float64)
    drift = float(np.max(np.abs(q - ds.q_values())))
    if drift > 1e-4:
        raise ValueError(
            f"the attached model does not reproduce the recorded Q-values (max "
            f"difference {drift:.2e}); the recording or the model is damaged"
        )
    return Ingested(ds, model_path, model.qnet, x, q, drift)


# -- 2. SHAP -----------------------------------------------------------------------------

EXACT_BUDGET = 2**14 * 100
"""``--shap auto`` enumerates exactly while 2^M x background rows is at most this many
network evaluations a state (14 features over 100 rows); beyond, it samples, and
enumerates the groups exactly where the features form groups."""

SHAP_METHODS = ("auto", "exact", "sampled", "groups")


def parse_groups(text: str, features: tuple[str, ...]) -> dict[str, list[str]]:
    """``--groups name=f1+f2,name2=f3``: groups in feature order; the features no group
    names form one more group, ``other``."""
    from recorder.scenario import check_names

    groups: dict[str, list[str]] = {}
    seen: dict[str, str] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        name, sep, members = item.partition("=")
        if not sep or not members:
            raise ValueError(f"--groups item {item!r} is not NAME=FEATURE+FEATURE+...")
        names = [f.strip() for f in members.split("+")]
        for f in names:
            if f not in features:
                raise ValueError(
                    f"--groups: unknown feature {f!r}; the features are {list(features)}"
                )
            if f in seen:
                raise ValueError(f"--groups: {f!r} is in both {seen[f]!r} and {name!r}")
            seen[f] = name
        groups[name] = names
    rest = [f for f in features if f not in seen]
    if rest:
        if "other" in groups:
            raise ValueError("--groups: 'other' holds the features no group names; rename yours")
        groups["other"] = rest
    check_names(list(groups), "group")
    return {g: [f for f in features if f in set(fs)] for g, fs in groups.items()}


def choose_method(requested: str, m: int, rows: int, has_groups: bool) -> str:
    """The method ``--shap`` resolves to (see :data:`EXACT_BUDGET`)."""
    if requested not in SHAP_METHODS:
        raise ValueError(f"--shap must be one of {list(SHAP_METHODS)}, got {requested!r}")
    if requested == "auto":
        if 2**m * rows <= EXACT_BUDGET:
            return "exact"
        return "groups" if has_groups else "sampled"
    if requested == "groups" and not has_groups:
        raise ValueError(
            "--shap groups needs groups of features: the recording defines none (highway-env's "
            "Kinematics rows do); give them with --groups NAME=F1+F2,..."
        )
    if requested == "exact" and 2**m * rows > 64 * EXACT_BUDGET:
        raise ValueError(
            f"exact SHAP over {m} features and {rows} background rows takes 2^{m} x {rows} "
            "network evaluations a state; use --shap sampled or --shap groups"
        )
    return requested


@dataclass
class Shap:
    """Shapley values of every action's Q for every step (Eq. 8-11): exact by enumeration,
    or sampled with standard errors; and, where the features form groups, the groups'
    exact values.

    The values of all steps are not held here: they are computed in batches and written
    as they come (:class:`ShapSink`), so the stage's memory does not grow with the steps.
    What later stages need is kept: the mean |phi| (selection), the residuals, and the
    values of a seeded sample of at most :data:`FIGURE_STEPS` steps (the figures)."""

    background: Any  # analyzer.background.Background
    method: str
    requested: str
    base: np.ndarray  # (A,)
    groups: dict[str, list[str]]
    importance: np.ndarray  # (A, M) mean |phi| over all steps
    residual: float
    group_residual: float | None
    evaluations: int
    dummy_share: np.ndarray | None  # (M,), exact only
    sampling: dict[str, Any] | None
    players: tuple[str, list[str]] | None
    """("features" | "groups", names) of the interactions table, if there is one."""
    sample: np.ndarray  # (k,) sorted step indexes the figures draw
    values: np.ndarray  # (k, A, M) of the sample
    interactions: np.ndarray | None  # (k, A, M, M), exact only, of the sample
    group_values: np.ndarray | None  # (k, A, G) of the sample
    parts: Path  # the per-batch SHAP columns, for write_tables
    batches: list[tuple[int, int]]  # [start, end) of each batch
    interactions_table: str | None  # the interactions table as the manifest names it
    executor: dict[str, Any]

    @property
    def interaction_players(self) -> tuple[str, list[str]] | None:
        return self.players

    def manifest(self, data: Ingested) -> dict[str, Any]:
        n, m = data.x.shape
        bg = self.background
        shap: dict[str, Any] = {
            "method": self.method,
            "requested": self.requested,
            "exact_budget": EXACT_BUDGET,
            "max_efficiency_residual": self.residual,
            "recorded_q_max_abs_diff": data.q_drift,
            "network_evaluations": int(self.evaluations),
            "groups": self.groups,
        }
        if self.method == "exact":
            shap["description"] = "exact interventional Shapley values by coalition enumeration"
            shap["evaluations_without_dummies"] = int(n * (2**m - 1) * len(bg.states))
            assert self.dummy_share is not None
            shap["dummy_share"] = dict(zip(data.features, self.dummy_share.tolist(), strict=True))
        else:
            shap["description"] = (
                "sampled interventional Shapley values: antithetic permutations, one per "
                "background row a round, efficiency exact; standard errors in shap_se_*"
            )
            shap["sampling"] = self.sampling
        if self.group_residual is not None:
            shap["group_description"] = (
                "exact Shapley values with the groups as players, by enumerating the "
                "2^G coalitions of groups; in group_shap_*"
            )
            shap["max_group_efficiency_residual"] = self.group_residual
        players = self.players
        shap["interactions"] = (
            "none (sampled values without groups)"
            if players is None
            else "Shapley interaction index between features, TreeExplainer convention"
            if players[0] == "features"
            else f"Shapley interaction index between the {len(self.groups)} groups (with "
            f"{m} features a pairwise table would be {m}^2 values a step)"
        )
        shap["interaction_players"] = None if players is None else players[0]
        shap["interactions_table"] = self.interactions_table
        return {
            "baseline": {
                "kind": bg.kind,
                "spec": bg.spec,
                "rows": len(bg.states),
                "file": art.BACKGROUND,
                "base_values": dict(zip(data.actions, self.base.tolist(), strict=True)),
                **({"requested": bg.requested} if bg.requested else {}),
            },
            "shap": shap,
            "figure_sample": {
                "steps": len(self.sample),
                "of": n,
                "seed": "the analysis seed",
                "description": "the figures draw every step up to "
                f"{FIGURE_STEPS}, beyond that a seeded sample of {FIGURE_STEPS}",
            },
        }


BATCH_STEPS = 8_192
"""States a SHAP batch: what one thread pool (local) or one Ray actor call explains at a
time. The values do not depend on it (the kernels are batch-invariant)."""

FIGURE_STEPS = 20_000
"""The figures draw at most this many steps (a seeded sample beyond): a scatter of a
million points says no more than one of 20,000, and takes minutes to draw."""


def figure_sample(n: int, seed: int) -> np.ndarray:
    """The sorted step indexes the figures draw: all of them up to :data:`FIGURE_STEPS`."""
    if n <= FIGURE_STEPS:
        return np.arange(n)
    rng = np.random.default_rng([seed, 23])
    return np.sort(rng.choice(n, FIGURE_STEPS, replace=False))


def _explainer_settings(
    cfg: AnalyzeConfig, data: Ingested, bg: Any, groups: dict[str, list[str]], method: str
) -> dict[str, Any]:
    q_range = float(data.q.max() - data.q.min()) if len(data.x) else 0.0
    return {
        "method": method,
        "groups": [[data.features.index(f) for f in fs] for fs in groups.values()],
        "tolerance": cfg.shap_tolerance * q_range,
        "max_rounds": cfg.shap_max_rounds,
        "seed": cfg.seed,
    }


def shap_stage(
    cfg: AnalyzeConfig,
    data: Ingested,
    progress: Progress | None,
    tmp: Path,
    runner: Any = None,
) -> Shap:
    """Explain every step in batches of :data:`BATCH_STEPS`, on this machine's threads or
    on a pool of Ray actors (``runner``, :class:`analyzer.cluster.RayRunner`), writing
    each batch's values as it arrives."""
    from analyzer import background as bgmod
    from analyzer.explainer import Explainer

    bg = bgmod.choose(cfg.background, data.x, data.features, cfg.seed)
    if bg.requested:
        data.warn(
            f"the baseline holds {len(bg.states)} states, not the {bg.requested} asked for: "
            f"the drives hold {len(data.x)} steps ({len(np.unique(data.x, axis=0))} distinct); "
            "record more drives for a baseline of that size"
        )
    features = data.features
    groups = parse_groups(cfg.groups, features) if cfg.groups else dict(data.ds.spec.groups)
    method = choose_method(cfg.shap, len(features), len(bg.states), bool(groups))
    settings = _explainer_settings(cfg, data, bg, groups, method)
    layers = data.qnet.linears()
    explainer = Explainer(layers, bg.states, bg.weights, **settings)
    if not explainer.groups:
        groups = {}
    n = len(data.x)
    batches = [(i, min(i + BATCH_STEPS, n)) for i in range(0, n, BATCH_STEPS)]
    passes = 1 + bool(explainer.groups)
    done = [0]

    def on_states(k: int) -> None:
        done[0] += k
        if progress:
            progress("shap", done[0], passes * n)

    if runner is None:

        def results() -> Any:
            for a, b in batches:
                yield explainer.explain(
                    data.x[a:b], interactions=True, progress=on_states, workers=cfg.workers
                )

        stream, executor = results(), {"kind": "local", "threads": cfg.workers}
    else:
        stream = runner.explain(
            layers,
            bg.states,
            bg.weights,
            settings,
            [data.x[a:b] for a, b in batches],
            on_batch=lambda k: on_states(passes * k),
        )
        executor = runner.describe()
    sink = ShapSink(tmp, data, explainer, batches, groups, cfg.seed)
    for (a, b), e in zip(batches, stream, strict=True):
        sink.add(a, b, e, explainer)
    shap = sink.finish(bg, method, cfg, explainer, executor)
    if shap.sampling is not None:
        from analyzer.calibration import calibrate, warning

        assert explainer.sampler is not None
        if explainer.sampler.min_rounds < MIN_ROUNDS:
            data.warn(
                f"--shap-rounds {cfg.shap_max_rounds} is under the {MIN_ROUNDS} rounds a "
                "standard error needs to be trusted: the error bars rest on few replicates"
            )
        shap.sampling["calibration"] = calibrate(
            explainer.sampler, layers, data.x, settings["groups"], cfg.seed, workers=cfg.workers
        )
        message = warning(shap.sampling["calibration"])
        if message:
            data.warn(message)
    return shap


class ShapSink:
    """Takes each batch's :class:`analyzer.explainer.Explained`, in order: writes its
    per-step columns to a scratch part (joined into the steps table by
    :func:`write_tables`) and its interactions straight into their table, and keeps the
    sums, maxima and figure sample that later stages need."""

    def __init__(
        self,
        tmp: Path,
        data: Ingested,
        explainer: Any,
        batches: list[tuple[int, int]],
        groups: dict[str, list[str]],
        seed: int,
    ) -> None:
        n, m = data.x.shape
        a = len(data.actions)
        self.data, self.batches, self.groups = data, batches, groups
        self.parts = tmp / ".shap-parts"
        self.parts.mkdir()
        self.abs_sum = np.zeros((a, m))
        self.dummy_sum = np.zeros(m) if explainer.method == "exact" else None
        self.residual = 0.0
        self.group_residual: float | None = 0.0 if explainer.groups else None
        self.evaluations = 0
        self.se_max = self.se_sum = 0.0
        self.rounds_sum, self.rounds_max, self.at_cap = 0.0, 0, 0
        self.sample = figure_sample(n, seed)
        self.sampled: dict[str, list[np.ndarray]] = {"values": [], "inter": [], "groups": []}
        self.players: tuple[str, list[str]] | None = None
        if explainer.method == "exact":
            self.players = ("features", [])
        elif explainer.groups:
            self.players = ("groups", list(groups))
        self.inter_sink: art.TableSink | None = None
        if self.players is not None:
            self.inter_sink = art.TableSink(tmp, art.INTERACTIONS, n * a)
        self.base: np.ndarray | None = None
        self.index = 0

    def add(self, start: int, end: int, e: Any, explainer: Any) -> None:
        data = self.data
        q = data.q[start:end]
        self.base = e.base
        self.residual = max(self.residual, _max_residual(e.base, e.values, q))
        if e.group_values is not None:
            self.group_residual = max(
                self.group_residual or 0.0, _max_residual(e.base, e.group_values, q)
            )
        if self.dummy_sum is not None and e.dummies is not None:
            self.dummy_sum += e.dummies.sum(axis=0)
        self.evaluations += int(e.evaluations)
        if e.se is not None and e.rounds is not None and len(e.se):
            self.se_max = max(self.se_max, float(e.se.max()))
            self.rounds_sum += float(e.rounds.sum())
            self.rounds_max = max(self.rounds_max, int(e.rounds.max()))
            assert explainer.sampler is not None
            self.at_cap += int(np.sum(e.rounds >= explainer.sampler.max_rounds))
        lo, hi = np.searchsorted(self.sample, [start, end])
        take = self.sample[lo:hi] - start
        self.sampled["values"].append(e.values[take])
        if e.interactions is not None:
            self.sampled["inter"].append(e.interactions[take])
        if e.group_values is not None:
            self.sampled["groups"].append(e.group_values[take])
        self._write_columns(e)
        if self.inter_sink is not None:
            self.inter_sink.write(self._interactions(start, end, e))
        self.index += 1

    def _write_columns(self, e: Any) -> None:
        import pyarrow.parquet as pq

        features, actions = self.data.features, self.data.actions
        cols: dict[str, Any] = {}
        for k, a in enumerate(actions):
            for j, f in enumerate(features):
                cols[art.shap_column(a, f)] = e.values[:, k, j]
        if e.se is not None:
            for k, a in enumerate(actions):
                for j, f in enumerate(features):
                    cols[art.shap_se_column(a, f)] = e.se[:, k, j]
        if e.group_values is not None:
            for k, a in enumerate(actions):
                for j, g in enumerate(self.groups):
                    cols[art.group_shap_column(a, g)] = e.group_values[:, k, j]
        pq.write_table(pa.table(cols), self.parts / art.part_name(self.index), compression="none")

    def _interactions(self, start: int, end: int, e: Any) -> pa.Table:
        """One row per (step, action): the players' pairwise interaction matrix as columns
        ``pi__pj``; the players are the features (exact SHAP) or the groups (beyond)."""
        assert self.players is not None
        kind, names = self.players
        names = list(self.data.features) if kind == "features" else names
        inter = e.interactions if kind == "features" else e.group_interactions
        assert inter is not None
        n, a = inter.shape[:2]
        steps = self.data.ds.steps.slice(start, end - start)
        cols: dict[str, Any] = {
            "drive": pa.array(np.repeat(np.asarray(steps.column("drive").to_pylist()), a)),
            "step": pa.array(np.repeat(steps.column("step").to_numpy(), a)),
            art.EXPLAINED_ACTION: pa.array(np.tile(np.asarray(self.data.actions), n)),
        }
        flat = inter.reshape(n * a, len(names), len(names))
        for i, pi in enumerate(names):
            for j, pj in enumerate(names):
                cols[art.interaction_column(pi, pj)] = pa.array(flat[:, i, j])
        return pa.table(cols)

    def _column_means(self, explainer: Any) -> None:
        """Mean |phi| and mean SE over all steps, one column at a time from the parts: a
        sum over the whole column, so the bits do not depend on the batches."""
        import pyarrow.parquet as pq

        if not self.index:
            return
        features, actions = self.data.features, self.data.actions
        for k, a in enumerate(actions):
            for j, f in enumerate(features):
                col = pq.read_table(self.parts, columns=[art.shap_column(a, f)]).column(0)
                self.abs_sum[k, j] = np.abs(col.to_numpy()).sum()
                if explainer.sampler is not None:
                    se = pq.read_table(self.parts, columns=[art.shap_se_column(a, f)])
                    self.se_sum += float(se.column(0).to_numpy().sum())

    def finish(
        self, bg: Any, method: str, cfg: AnalyzeConfig, explainer: Any, executor: dict
    ) -> Shap:
        n = len(self.data.x)
        self._column_means(explainer)
        inter_table = None
        if self.inter_sink is not None:
            self.inter_sink.close()
            inter_table = self.inter_sink.relative
        base = self.base if self.base is not None else explainer.base
        sampling = None
        if explainer.sampler is not None:
            sampler = explainer.sampler
            cells = n * len(self.data.actions) * len(self.data.features)
            q_range = float(self.data.q.max() - self.data.q.min()) if n else 0.0
            sampling = {
                "tolerance": cfg.shap_tolerance,
                "tolerance_of": "the range of the recorded Q-values (max - min over steps "
                "and actions)",
                "q_range": q_range,
                "tolerance_abs": cfg.shap_tolerance * q_range,
                "estimator": ESTIMATOR,
                "standard_error": "SE = sqrt((c(R-1) s / sqrt(R))^2 + (eps F)^2): s the "
                "standard deviation of the R rounds' estimates (independent replicates), "
                "c(nu) = t_{nu,0.975} / z_{0.975} the small-sample correction, eps F "
                "float32's resolution times the state's largest |Q| or |base|",
                "stopping_rule": "rounds in pairs; from min_rounds on, a state stops once "
                "its largest SE is at most tolerance_abs, at the latest at max_rounds",
                "resolution": RESOLUTION,
                "min_rounds": sampler.min_rounds,
                "max_rounds": sampler.max_rounds,
                "evaluations_per_round": sampler.evaluations_per_round,
                "cap_evaluations_per_state": sampler.max_rounds * sampler.evaluations_per_round,
                "largest_se": self.se_max,
                "mean_se": self.se_sum / cells if cells else 0.0,
                "rounds_mean": self.rounds_sum / n if n else 0.0,
                "rounds_max": self.rounds_max,
                "share_at_cap": self.at_cap / n if n else 0.0,
                "seed": cfg.seed,
            }

        def joined(key: str) -> np.ndarray | None:
            parts = self.sampled[key]
            return np.concatenate(parts) if parts else None

        values = joined("values")
        return Shap(
            background=bg,
            method=method,
            requested=cfg.shap,
            base=np.asarray(base),
            groups=self.groups,
            importance=self.abs_sum / max(n, 1),
            residual=self.residual,
            group_residual=self.group_residual,
            evaluations=self.evaluations,
            dummy_share=self.dummy_sum / max(n, 1) if self.dummy_sum is not None else None,
            sampling=sampling,
            players=self.players,
            sample=self.sample,
            values=values if values is not None else np.zeros((0, *self.abs_sum.shape)),
            interactions=joined("inter"),
            group_values=joined("groups"),
            parts=self.parts,
            batches=self.batches,
            interactions_table=inter_table,
            executor=executor,
        )


def _max_residual(base: np.ndarray, values: np.ndarray, q: np.ndarray) -> float:
    """max |base + sum(phi) - Q| over a batch (efficiency, Eq. 9)."""
    if not len(values):
        return 0.0
    return float(np.max(np.abs(base[None] + values.sum(2) - q)))


# -- 3. selection ------------------------------------------------------------------------


@dataclass
class Selected:
    importance: np.ndarray  # (A, M) mean |phi|
    selection: dict[str, Any]
    idx: list[int]

    @property
    def features(self) -> list[str]:
        return list(self.selection["selected"])

    def manifest(self, data: Ingested) -> dict[str, Any]:
        return {
            "importance": {
                a: dict(zip(data.features, self.importance[k].tolist(), strict=True))
                for k, a in enumerate(data.actions)
            },
            "selection": self.selection,
        }


def selection_stage(cfg: AnalyzeConfig, data: Ingested, shap: Shap) -> Selected:
    from analyzer.selection import select

    imp = shap.importance
    selection = select(imp, data.features, cfg.selection)
    return Selected(imp, selection, [data.features.index(f) for f in selection["selected"]])


# -- 4. distillation ---------------------------------------------------------------------


@dataclass
class Distilled:
    """The forest on D*, its flattened trees, and its open-loop fidelity."""

    rf: Any
    flat: Any
    pred: np.ndarray  # (n,) the forest's action index for every step
    test: np.ndarray  # (n,) bool: held-out drives
    open_loop: dict[str, Any]
    importance_all: np.ndarray  # (M,) the all-feature forest's impurity importance

    def manifest(self, cfg: AnalyzeConfig, data: Ingested, sel: Selected) -> dict[str, Any]:
        return {
            "forest": {
                "type": "sklearn.ensemble.RandomForestClassifier",
                "params": cfg.forest.sklearn_params(cfg.seed, int(np.sum(~self.test))),
                "config": asdict(cfg.forest),
                "features": sel.features,
                "classes": [data.actions[c] for c in self.rf.classes_],
            }
        }


def distill_stage(cfg: AnalyzeConfig, data: Ingested, sel: Selected, tmp: Path) -> Distilled:
    from analyzer.distill import fit_forest, open_loop, split_by_drive
    from analyzer.forest import FlatForest, save_skops

    x, actions = data.x, data.actions
    steps = data.ds.steps
    drives = np.asarray(steps.column("drive").to_pylist())
    y = steps.column("action").to_numpy().astype(np.int64)
    test = split_by_drive(drives, cfg.forest.test_size, cfg.seed)
    n_test = len(np.unique(drives[test]))
    if n_test < MIN_TEST_DRIVES:
        data.warn(
            f"the held-out accuracy rests on {n_test} drive(s), {int(test.sum())} steps, of "
            f"{len(np.unique(drives))}: record at least "
            f"{math.ceil(MIN_TEST_DRIVES / cfg.forest.test_size)} drives for a figure to trust"
        )
    rf = fit_forest(x[~test][:, sel.idx], y[~test], cfg.forest, cfg.seed, cfg.workers)
    rf_all = fit_forest(x[~test], y[~test], cfg.forest, cfg.seed, cfg.workers)
    flat = FlatForest.from_sklearn(rf, sel.features, [actions[c] for c in rf.classes_])
    pred = np.asarray(rf.classes_)[flat.predict(x[:, sel.idx])]
    ol_sel = open_loop(y[test], pred[test], actions)
    ol_all = open_loop(y[test], rf_all.predict(x)[test], actions)
    fidelity = {
        "accuracy": ol_sel["accuracy"],
        "accuracy_all_features": ol_all["accuracy"],
        "selected": ol_sel,
        "all_features": ol_all,
        "train_accuracy": float(np.mean(pred[~test] == y[~test])),
        "test_drives": len(np.unique(drives[test])),
        "train_drives": len(np.unique(drives[~test])),
    }
    save_skops(rf, tmp / art.SURROGATE)
    flat.save_npz(tmp / art.SURROGATE_TREES)
    return Distilled(rf, flat, pred, test, fidelity, np.asarray(rf_all.feature_importances_))


# -- 5. closed loop ----------------------------------------------------------------------


def closed_loop_stage(
    cfg: AnalyzeConfig,
    data: Ingested,
    sel: Selected,
    tmp: Path,
    progress: Progress | None,
    runner: Any = None,
) -> dict[str, Any] | None:
    """The forest and the DQN drive the same seeded episodes in the recorded env; None
    when no episodes are asked for."""
    from analyzer.distill import closed_loop

    if cfg.closed_loop_episodes <= 0:
        return None
    done = [0]

    def on_episode(n: int) -> None:
        done[0] += n
        if progress:
            progress("closed loop", done[0], 2 * cfg.closed_loop_episodes)

    return closed_loop(
        tmp / art.SURROGATE_TREES,
        data.model_path,
        sel.idx,
        data.ds.spec.env_id,
        data.ds.env_config,
        cfg.closed_loop_episodes,
        cfg.seed,
        cfg.workers,
        progress=on_episode,
        chunk_map=runner.chunk_map if runner else None,
    )


def fidelity_of(forest: Distilled, closed: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {"open_loop": forest.open_loop}
    if closed is not None:
        closed = dict(closed)
        viper = closed.pop("viper", None)
        out["closed_loop"] = closed
        if viper is not None:
            out["viper"] = viper
    return out


# -- 5c. VIPER ---------------------------------------------------------------------------


def viper_stage(
    cfg: AnalyzeConfig,
    data: Ingested,
    sel: Selected,
    forest: Distilled,
    closed: dict[str, Any] | None,
    tmp: Path,
    progress: Progress | None,
    runner: Any = None,
) -> dict[str, Any] | None:
    """The VIPER tree (:mod:`analyzer.viper`), saved as ``surrogate_viper.skops`` and
    flattened, with its open-loop accuracy on the held-out drives and its closed loop
    beside the DQN's, the forest's and a plain tree's of the same depth (fitted on the
    recorded steps without DAgger), on the analysis' seeded episodes."""
    from functools import partial

    from analyzer import viper as vp
    from analyzer.distill import DRIVING_KEYS, ForestPolicy, open_loop
    from analyzer.forest import save_tree_skops
    from recorder.evaluate import EvalConfig, evaluate_policy, summarise

    vc = cfg.viper
    if not vc.enabled or closed is None:
        return None
    features, actions = sel.features, data.actions
    steps = data.ds.steps
    y = steps.column("action").to_numpy().astype(np.int64)
    test = forest.test

    def on_iteration(done: int, total: int) -> None:
        if progress:
            progress("viper", done, total)

    tree, info = vp.extract(
        data.qnet,
        data.ds.spec.env_id,
        data.ds.env_config,
        sel.idx,
        features,
        actions,
        vc,
        cfg.seed,
        on_iteration,
        recorded=data.x[~test] if vc.start_from_recorded else None,
    )
    flat = vp.flatten(tree, features, actions)
    save_tree_skops(tree, tmp / art.SURROGATE_VIPER)
    flat.save_npz(tmp / art.SURROGATE_VIPER_TREE)
    xs = data.x[:, sel.idx]
    pred = np.asarray(flat.classes)[flat.predict(xs)]
    plain = vp.fit_tree(xs[~test], y[~test], None, features, vc.max_depth, cfg.seed)
    plain_flat = vp.flatten(plain, features, actions)
    plain_npz = tmp / ".plain_tree.npz"
    plain_flat.save_npz(plain_npz)
    ev = EvalConfig(
        episodes=cfg.closed_loop_episodes,
        seed=cfg.seed,
        workers=cfg.workers,
        env_config=dict(data.ds.env_config),
        env_id=data.ds.spec.env_id,
    )
    chunk_map = runner.chunk_map if runner else None

    def drive(npz: Path) -> dict[str, Any]:
        factory = partial(ForestPolicy, str(npz), str(data.model_path), tuple(sel.idx))
        s = summarise(evaluate_policy(factory, ev, chunk_map=chunk_map))
        return {k: s[k] for k in DRIVING_KEYS}

    viper_drive = drive(tmp / art.SURROGATE_VIPER_TREE)
    plain_drive = drive(plain_npz)
    plain_npz.unlink()
    plain_pred = np.asarray(plain_flat.classes)[plain_flat.predict(xs)]
    dqn, rf = closed["dqn"], closed["surrogate"]

    def within(a: float | None, b: float | None, rel: float) -> bool:
        return a is not None and b is not None and abs(a - b) <= rel * max(abs(b), 1e-12)

    goal = {
        "depth_at_most_6": int(tree.get_depth()) <= 6,
        "collision_rate_within_1_point": abs(viper_drive["collision_rate"] - dqn["collision_rate"])
        <= 0.01 + 1e-12,
        "mean_return_within_2_percent": within(
            viper_drive["mean_return"], dqn["mean_return"], 0.02
        ),
        "agreement_at_least_95_percent": (viper_drive["agreement"] or 0.0) >= 0.95,
    }
    goal["met"] = all(goal.values())
    return {
        "depth": int(tree.get_depth()),
        "leaves": int(tree.get_n_leaves()),
        "features": list(features),
        "files": [art.SURROGATE_VIPER, art.SURROGATE_VIPER_TREE],
        **info,
        "open_loop": open_loop(y[test], pred[test], actions),
        "closed_loop": {
            "episodes": cfg.closed_loop_episodes,
            "seed": cfg.seed,
            "viper": viper_drive,
            "plain_tree": plain_drive,
            "dqn": dqn,
            "forest": rf,
        },
        "plain_tree": {
            "description": f"a DecisionTreeClassifier of depth {vc.max_depth} fitted on the "
            "recorded training drives, unweighted, without DAgger",
            "depth": int(plain.get_depth()),
            "leaves": int(plain.get_n_leaves()),
            "open_loop": open_loop(y[test], plain_pred[test], actions),
        },
        "forest_open_loop_accuracy": forest.open_loop["accuracy"],
        "goal": goal,
    }


# -- 5b. faithfulness -------------------------------------------------------------------


FAITH_BLOCK = 32
"""Steps whose coalitions go through the network in one call (about 275k rows for the
paper's network)."""


def faithfulness_stage(
    cfg: AnalyzeConfig,
    data: Ingested,
    shap: Shap,
    forest: Distilled,
    tmp: Path,
    progress: Progress | None,
) -> dict[str, Any]:
    """Deletion and insertion AOPC for SHAP's order, random orders and the forest's
    importance order, and AIM, AUM, PGI, PGU (:mod:`analyzer.faithfulness`), on every
    step up to ``max_steps`` (a seeded sample beyond); ``faithfulness.parquet`` and
    ``.json``, and Fig. 7."""
    from analyzer import faithfulness as fm
    from analyzer import figures

    fc = cfg.faithfulness
    n_all = len(data.x)
    pool = shap.sample  # the steps whose phi the SHAP stage kept (all, up to FIGURE_STEPS)
    rng = np.random.default_rng([cfg.seed, 29])
    m = len(data.features)
    bg = shap.background
    # coalitions a step at most: 2 (M + 1) per order, all distinct for a wide network
    per_step = min(2**m, 2 * (m + 1) * (2 + fc.random_orders) + 2) * len(bg.states)
    cap = max(1, min(fc.max_steps, fc.max_rows // per_step))
    pick = np.arange(len(pool))
    if len(pool) > cap:
        pick = np.sort(rng.choice(len(pool), cap, replace=False))
    steps = pool[pick]
    weights = np.asarray(bg.weights if bg.weights is not None else np.ones(len(bg.states)))
    std = data.x.std(axis=0)

    q = fm.mlp(data.qnet.linears())
    forest_order = fm.order_by(forest.importance_all)
    table = data.ds.steps
    rows: dict[str, list[Any]] = {
        k: []
        for k in (
            "drive",
            "step",
            "action",
            *(f"{kind}_aopc_{o}" for kind in ("deletion", "insertion") for o in fm.ORDERS),
            "aim",
            "aum",
            "pgi",
            "pgu",
        )
    }
    sums = {o: {"deletion": np.zeros(m + 1), "insertion": np.zeros(m + 1)} for o in fm.ORDERS}
    drives, step_ids = table.column("drive"), table.column("step")
    for start in range(0, len(steps), FAITH_BLOCK):
        idx = steps[start : start + FAITH_BLOCK]
        acts = [int(np.argmax(data.q[s])) for s in idx]
        phis = np.stack([shap.values[r, a] for r, a in zip(pick[start:], acts, strict=False)])
        orders = [
            {
                "shap": fm.order_by(np.abs(phi)),
                "random": [rng.permutation(m) for _ in range(fc.random_orders)],
                "forest": forest_order,
            }
            for phi in phis
        ]
        results = fm.block_faithfulness(
            q, data.x[idx], phis, acts, orders, bg.states, weights, std, fc, rng
        )
        for step, a, r in zip(idx, acts, results, strict=True):
            rows["drive"].append(drives[int(step)].as_py())
            rows["step"].append(int(step_ids[int(step)].as_py()))
            rows["action"].append(data.actions[a])
            for o in fm.ORDERS:
                for kind in ("deletion", "insertion"):
                    rows[f"{kind}_aopc_{o}"].append(r.aopc(kind, o))
                sums[o]["deletion"] += r.deletion[o][0] - r.deletion[o]
                sums[o]["insertion"] += r.insertion[o] - r.insertion[o][0]
            for k, v in (("aim", r.aim), ("aum", r.aum), ("pgi", r.pgi), ("pgu", r.pgu)):
                rows[k].append(v)
        if progress:
            progress("faithfulness", min(start + FAITH_BLOCK, len(steps)), len(steps))
    n = len(steps)
    _write_parquet(pa.table(rows), tmp / art.FAITHFULNESS)
    curves = {
        o: {kind: (sums[o][kind] / max(n, 1)).tolist() for kind in ("deletion", "insertion")}
        for o in fm.ORDERS
    }
    summary = {
        "steps_evaluated": n,
        "steps_total": n_all,
        "sampled": n < n_all,
        "selection": "every step"
        if n == n_all
        else f"a seeded sample of {n} steps (seed {cfg.seed}) of the {n_all}",
        "settings": asdict(fc) | {"k": max(0, min(fc.top_k, m // 2)), "step_cap": cap},
        "value_function": "v_a(S) = sum_b w_b Q_a(x_S, z_b) over the SHAP background "
        f"({len(bg.states)} rows), as for the SHAP values",
        "action": "the DQN's argmax action at each step",
        "forest_order": [data.features[j] for j in forest_order],
        "means": {
            k: fm.mean_se(np.asarray(v, dtype=np.float64))
            for k, v in rows.items()
            if k not in ("drive", "step", "action")
        },
        "curves": curves,
        "how_to_read": fm.HOW_TO_READ,
    }
    (tmp / art.FAITHFULNESS_SUMMARY).write_text(
        json.dumps(summary, indent=2, sort_keys=True) + "\n"
    )
    figdir = tmp / art.FIGURES
    figdir.mkdir(exist_ok=True)
    if n:
        figures.fig7_faithfulness(
            curves, figdir / "fig7_faithfulness.png", f"mean over {n} steps of {n_all}"
        )
    return summary


# -- 6. artefacts ------------------------------------------------------------------------


def write_tables(
    tmp: Path,
    data: Ingested,
    shap: Shap,
    sel: Selected,
    forest: Distilled,
    closed: dict[str, Any] | None,
) -> dict[str, Any]:
    """``steps`` (joined batch by batch from the recording, the SHAP parts and the forest),
    ``background``, ``importance``, ``scene`` (Parquet) and ``fidelity.json``; the
    interactions were written by the SHAP stage. Returns what the manifest says of them."""
    import pyarrow.parquet as pq

    features, actions = data.features, data.actions
    sink = art.TableSink(tmp, art.STEPS, len(data.x))
    for i, (a, b) in enumerate(shap.batches):
        part = shap.parts / art.part_name(i)
        sink.write(_steps_table(data, pq.read_table(part), forest, shap.base, a, b))
        part.unlink()
    sink.close()
    shap.parts.rmdir()
    bg = shap.background
    bg_table = pa.table(
        {**{f: bg.states[:, i] for i, f in enumerate(features)}, "weight": bg.weights}
    )
    _write_parquet(bg_table, tmp / art.BACKGROUND)
    _write_parquet(
        _importance_table(sel.importance, features, actions, sel.selection),
        tmp / art.IMPORTANCE,
    )
    fidelity = fidelity_of(forest, closed)
    (tmp / art.FIDELITY).write_text(json.dumps(fidelity, indent=2, sort_keys=True) + "\n")
    scene = data.ds.scene
    scene_table = None
    if scene is not None and scene.num_rows:
        scene_sink = art.TableSink(tmp, art.SCENE, scene.num_rows)
        for start in range(0, scene.num_rows, art.ROW_GROUP_ROWS):
            scene_sink.write(scene.slice(start, art.ROW_GROUP_ROWS).drop_columns(["log_time"]))
        scene_sink.close()
        scene_table = scene_sink.relative
    return {
        "steps": sink.relative,
        "interactions": shap.interactions_table,
        "scene": scene_table,
        "row_group_rows": art.ROW_GROUP_ROWS,
        "part_rows": art.PART_ROWS,
    }


def write_timelines(
    cfg: AnalyzeConfig, tmp: Path, data: Ingested, tables: dict[str, Any], aid: str
) -> None:
    """The timelines of the drives ``cfg.timelines`` names (the rest are made on demand)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from analyzer.timeline import write_all

    drives = pc.unique(data.ds.steps.column("drive")).to_pylist()
    if cfg.timelines != "all":
        drives = drives[: int(cfg.timelines)]
    if not drives:
        return
    # only these drives' rows, read back from what write_tables wrote
    where = [("drive", "in", drives)] if cfg.timelines != "all" else None
    steps = pq.read_table(tmp / tables["steps"], filters=where)
    scene = pq.read_table(tmp / tables["scene"], filters=where) if tables["scene"] else None
    write_all(
        steps,
        scene,
        data.features,
        data.actions,
        tmp / art.TIMELINES,
        aid,
        specs=data.ds.spec.features,
        drives=drives,
    )


def _steps_table(
    data: Ingested, shap_part: pa.Table, forest: Distilled, base: np.ndarray, a: int, b: int
) -> pa.Table:
    """Rows ``[a, b)`` of ``steps``: the recording's columns, the batch's SHAP columns, the
    base values and the forest's action."""
    s = data.ds.steps.slice(a, b - a)
    features, actions = data.features, data.actions
    cols: dict[str, Any] = {
        "drive": s.column("drive"),
        "step": s.column("step"),
        "t": s.column("t"),
    }
    for f in features:
        cols[f] = s.column(f)
    for act in actions:
        cols[art.q_column(act)] = s.column(art.q_column(act))
    chosen = s.column("action").to_numpy()
    names = np.asarray(actions)
    cols["action"] = pa.array(names[chosen])
    cols["greedy"] = s.column("greedy")
    cols["reward"] = s.column("reward")
    cols["collision"] = s.column("collision")
    for name in shap_part.column_names:
        cols[name] = shap_part.column(name)
    for k, act in enumerate(actions):
        cols[art.base_column(act)] = pa.array(np.full(b - a, base[k]))
    pred = forest.pred[a:b]
    cols["surrogate_action"] = pa.array(names[pred])
    cols["surrogate_agrees"] = pa.array(pred == chosen)
    cols["split"] = pa.array(np.where(forest.test[a:b], "test", "train"))
    return pa.table(cols)


def _importance_table(
    imp: np.ndarray, features: tuple[str, ...], actions: tuple[str, ...], selection: dict
) -> pa.Table:
    rows: dict[str, list] = {
        "action": [],
        "feature": [],
        "mean_abs_shap": [],
        "share_of_action": [],
        "share_total": [],
        "selected": [],
    }
    for k, a in enumerate(actions):
        total = imp[k].sum()
        for j, f in enumerate(features):
            rows["action"].append(a)
            rows["feature"].append(f)
            rows["mean_abs_shap"].append(float(imp[k, j]))
            rows["share_of_action"].append(float(imp[k, j] / total) if total > 0 else 0.0)
            rows["share_total"].append(selection["share"][f])
            rows["selected"].append(f in selection["selected"])
    return pa.table(rows)


def _write_parquet(table: pa.Table, path: Path) -> None:
    import pyarrow.parquet as pq

    pq.write_table(table, path, compression="zstd", write_statistics=True)


def explained_action(actions: tuple[str, ...], chosen: np.ndarray) -> str:
    """The action whose Q Fig. 5 explains: ``Faster`` as in the paper where there is one
    (any case), else the action the DQN chose most often."""
    for a in actions:
        if a.lower() == "faster":
            return a
    counts = np.bincount(chosen, minlength=len(actions))
    return actions[int(np.argmax(counts))]


def example_state(cfg: AnalyzeConfig, data: Ingested) -> dict[str, float]:
    """The state Fig. 6 follows and the examples show: ``cfg.instance`` (the paper's) if
    the analysis has every feature it names, each within its range, with the other
    features at their median recorded value; else the median recorded state."""
    median = {f: float(v) for f, v in zip(data.features, np.median(data.x, axis=0), strict=True)}
    ranges = {f.name: (f.low, f.high) for f in data.ds.spec.features}

    def fits(f: str, v: float) -> bool:
        lo, hi = ranges.get(f, (None, None))
        return f in median and (lo is None or lo <= v) and (hi is None or v <= hi)

    if cfg.instance and all(fits(f, float(v)) for f, v in cfg.instance.items()):
        return {**median, **{f: float(v) for f, v in cfg.instance.items()}}
    return median


def write_figures(
    cfg: AnalyzeConfig,
    tmp: Path,
    data: Ingested,
    shap: Shap,
    sel: Selected,
    forest: Distilled,
) -> None:
    from analyzer import figures

    figdir = tmp / art.FIGURES
    figdir.mkdir(exist_ok=True)
    features, actions = data.features, data.actions
    x = data.x[shap.sample]  # the steps the figures draw (all, up to FIGURE_STEPS)
    phi = {a: shap.values[:, k, :] for k, a in enumerate(actions)}
    figures.fig4_importance(phi, x, features, figdir / "fig4_importance.png")
    if shap.group_values is not None:
        groups = {a: shap.group_values[:, k, :] for k, a in enumerate(actions)}
        figures.fig4_groups(groups, list(shap.groups), figdir / "fig4_groups.png")
    chosen = data.ds.steps.column("action").to_numpy().astype(np.int64)
    action = explained_action(actions, chosen)
    k = actions.index(action)
    ranked = sorted(sel.features, key=lambda f: -sel.importance[k, features.index(f)])
    figures.fig5_dependence(
        shap.values[:, k, :],
        x,
        shap.interactions[:, k] if shap.interactions is not None else None,
        features,
        figdir / "fig5_dependence.png",
        action=action,
        features=[f for f in sel.features if f in set(ranked[: figures.FIG5_PANELS])],
    )
    example = example_state(cfg, data)
    figures.fig6_tree(
        forest.rf.estimators_[0],
        sel.features,
        [actions[c] for c in forest.rf.classes_],
        {f: example[f] for f in sel.features},
        figdir / "fig6_tree.png",
    )
    if tmp.joinpath(art.SURROGATE_VIPER).is_file():
        from analyzer.forest import load_tree_skops

        vtree = load_tree_skops(tmp / art.SURROGATE_VIPER)
        figures.fig6_tree(
            vtree,
            sel.features,
            [actions[c] for c in vtree.classes_],
            {f: example[f] for f in sel.features},
            figdir / "fig6_viper.png",
            title="Fig. 6b: the VIPER tree, which decides alone",
        )
    figures.fig3_training(_training_figure(data.ds), figdir / "fig3_training.png")


def _training_figure(ds: Any) -> Path | None:
    """Fig. 3 beside the model, if the model file that was recorded is still where it was."""
    name = ds.sources[0].metadata.get("model_name", "")
    for folder in (Path("data/models"), Path(__file__).resolve().parents[1] / "data" / "models"):
        png = folder / Path(name).with_suffix(".png").name
        zip_ = folder / name
        if png.is_file() and zip_.is_file():
            from recorder.qnet import sha256_file

            if sha256_file(zip_) == ds.model_sha256:
                return png
    return None


# -- 7. the manifest ---------------------------------------------------------------------


def build_manifest(
    cfg: AnalyzeConfig,
    tmp: Path,
    aid: str,
    data: Ingested,
    shap: Shap,
    sel: Selected,
    forest: Distilled,
    closed: dict[str, Any] | None,
    timings: Mapping[str, float],
    tables: Mapping[str, Any],
) -> dict[str, Any]:
    """``manifest.json``: each stage's section, the settings, the timings, the package
    versions and the sha256 of every file written (the service refuses an altered one)."""
    return {
        "analysis_version": art.ANALYSIS_VERSION,
        "analysis_id": aid,
        "seed": cfg.seed,
        "flags": cfg.flags(),
        **data.manifest(),
        **shap.manifest(data),
        **sel.manifest(data),
        **forest.manifest(cfg, data, sel),
        "example_drive": str(data.ds.steps.column("drive")[0].as_py()) if len(data.x) else None,
        "fidelity": fidelity_of(forest, closed),
        "example_state": example_state(cfg, data),
        "timings": {k: round(v, 3) for k, v in timings.items()},
        "executor": {**shap.executor, "shap_batches": len(shap.batches)},
        "tables": dict(tables),
        "package_versions": package_versions(ANALYSIS),
        "timelines": _timelines_section(cfg, tmp),
        "artefacts": _artefact_hashes(tmp),
    }


def _timelines_section(cfg: AnalyzeConfig, tmp: Path) -> dict[str, Any]:
    return {
        "written": len(list((tmp / art.TIMELINES).glob("*.rrd"))),
        "policy": str(cfg.timelines),
        "on_demand": True,
        "description": f"{art.TIMELINES}/<drive>.rrd, made from {art.STEPS} and {art.SCENE} "
        "when asked; not in artefacts (not byte-reproducible)",
    }


def _artefact_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file written so far, by path relative to the folder, but for the
    timelines: a cache outside the hashed set (:data:`analyzer.artefacts.UNHASHED`)."""
    from recorder.qnet import sha256_file

    return {
        name: sha256_file(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and art.hashed(name := p.relative_to(folder).as_posix())
    }


__all__ = ["AnalyzeConfig", "analyze"]

"""Stage 2, SHAP: Shapley values of every action's Q for every step (Eq. 8-11), exact by
enumeration or sampled with standard errors, and, where the features form groups, the
groups' exact values; computed in batches on this machine's threads or on Ray actors, and
written as they come (:mod:`.shap_sink`), so that memory does not grow with the steps.

A sampled analysis also measures how well its standard errors cover exact values on a
seeded subset of its steps (:mod:`analyzer.calibration`), and warns when they fall short.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analyzer import artefacts as art
from analyzer import background as bgmod
from analyzer.calibration import calibrate, warning
from analyzer.explainer import Explained, Explainer, ExplainerSettings
from analyzer.manifest_schema import (
    Baseline,
    Calibration,
    Executor,
    FigureSample,
    Sampling,
    ShapMethod,
    ShapSection,
)
from analyzer.manifest_schema import Shap as ShapModel
from analyzer.pipeline.config import AnalyzeConfig
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.shap_sink import FIGURE_STEPS, ShapSink, SinkTotals
from analyzer.pipeline.stage import Run, stage
from analyzer.sampling import RESOLUTION
from infra.jsontypes import JsonObject
from recorder.scenario import check_names

EXACT_BUDGET = 2**14 * 100
"""``--shap auto`` enumerates exactly while 2^M x background rows is at most this many
network evaluations a state (14 features over 100 rows); beyond, it samples, and
enumerates the groups exactly where the features form groups."""

SHAP_METHODS = ("auto", "exact", "sampled", "groups")

BATCH_STEPS = 8_192
"""States a SHAP batch: what one thread pool (local) or one Ray actor call explains at a
time. The values do not depend on it (the kernels are batch-invariant)."""


@dataclass(frozen=True)
class Shap:
    """What later stages need of the SHAP values; the values of all steps are in the
    scratch ``parts`` (one per batch), joined into ``steps.parquet`` by the tables stage."""

    background: bgmod.Background
    method: str
    base: np.ndarray
    """``(A,)``: v(empty) for each action."""
    groups: dict[str, list[str]]
    importance: np.ndarray
    """``(A, M)``: mean |phi| over all steps (selection)."""
    sample: np.ndarray
    """``(k,)``: sorted indexes of the steps the figures draw."""
    values: np.ndarray
    """``(k, A, M)``: the values of the sample."""
    interactions: np.ndarray | None
    """``(k, A, M, M)`` between features (exact only), of the sample."""
    group_values: np.ndarray | None
    """``(k, A, G)`` of the sample."""
    parts: Path
    batches: list[tuple[int, int]]
    """``[start, end)`` of each batch."""
    interactions_table: str | None
    """What the interactions table is called in the folder (None: there is none)."""
    settings: ExplainerSettings
    """The explainer's settings (method, groups as indexes, tolerance, rounds, seed,
    activation), for explaining another output the same way."""
    section: JsonObject


def parse_groups(text: str, features: tuple[str, ...]) -> dict[str, list[str]]:
    """``--groups name=f1+f2,name2=f3``: groups in feature order; the features no group
    names form one more group, ``other``."""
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


def choose_method(requested: str, m: int, rows: int, has_groups: bool) -> ShapMethod:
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
    return "groups" if requested == "groups" else "exact" if requested == "exact" else "sampled"


def target_se(cfg: AnalyzeConfig, output_range: float) -> float:
    """The SE at which a state stops [output units]: ``--shap-target-se``, else
    ``--shap-tolerance`` times the range of the outputs explained."""
    if cfg.shap_target_se is not None:
        return float(cfg.shap_target_se)
    return cfg.shap_tolerance * output_range


@stage("shap")
def run(run: Run, data: Ingested) -> Shap:
    """Explain every step in batches of :data:`BATCH_STEPS`, on this machine's threads or
    on a pool of Ray actors (:class:`analyzer.cluster.RayRunner`), writing each batch's
    values as it arrives."""
    cfg = run.cfg
    bg = _background(run, data)
    features = data.features
    groups = parse_groups(cfg.groups, features) if cfg.groups else dict(data.spec.groups)
    method = choose_method(cfg.shap, len(features), len(bg.states), bool(groups))
    q_range = float(data.q.max() - data.q.min()) if len(data.x) else 0.0
    settings: ExplainerSettings = {
        "method": method,
        "groups": [[features.index(f) for f in fs] for fs in groups.values()],
        "tolerance": target_se(cfg, q_range),
        "max_rounds": cfg.shap_max_rounds,
        "seed": cfg.seed,
        "activation": data.qnet.activation,
        "estimator": cfg.shap_estimator,
    }
    explainer = Explainer(data.qnet.linears(), bg.states, bg.weights, **settings)
    if not explainer.groups:
        groups = {}
    n = len(data.x)
    batches = [(i, min(i + BATCH_STEPS, n)) for i in range(0, n, BATCH_STEPS)]
    stream, executor = _stream(run, data, explainer, bg, settings, batches)
    sink = ShapSink(run.folder, data, explainer, batches, groups, cfg.seed)
    for (a, b), e in zip(batches, stream, strict=True):
        sink.add(a, b, e)
    totals = sink.finish()
    sampling = None
    if explainer.sampler is not None:
        sampling = _sampling(run, data, explainer, totals, q_range, settings["groups"])
    return Shap(
        background=bg,
        method=method,
        base=np.asarray(totals.base),
        groups=groups,
        importance=totals.importance,
        sample=sink.sample,
        values=totals.values,
        interactions=totals.interactions,
        group_values=totals.group_values,
        parts=sink.parts,
        batches=batches,
        interactions_table=totals.interactions_table,
        settings=settings,
        section=_section(
            run, data, bg, method, groups, totals, sampling, executor, batches, len(sink.sample)
        ),
    )


def _background(run: Run, data: Ingested) -> bgmod.Background:
    """The SHAP background ``--background`` names, with a warning where the drives hold
    fewer distinct states than it asks for."""
    bg = bgmod.choose(run.cfg.background, data.x, data.features, run.cfg.seed)
    if bg.requested:
        run.warn(
            f"the baseline holds {len(bg.states)} states, not the {bg.requested} asked for: "
            f"the drives hold {len(data.x)} steps ({len(np.unique(data.x, axis=0))} distinct); "
            "record more drives for a baseline of that size"
        )
    return bg


def _stream(
    run: Run,
    data: Ingested,
    explainer: Explainer,
    bg: bgmod.Background,
    settings: ExplainerSettings,
    batches: list[tuple[int, int]],
) -> tuple[Iterator[Explained], JsonObject]:
    """The batches' values in batch order, computed on this machine's threads or on Ray
    actors, and the manifest's record of where (``executor``, without its batch count)."""
    cfg, n = run.cfg, len(data.x)
    passes = 1 + bool(explainer.groups)
    done = [0]

    def on_states(k: int) -> None:
        done[0] += k
        run.report("shap", done[0], passes * n)

    if run.ray is None:

        def local() -> Iterator[Explained]:
            for a, b in batches:
                yield explainer.explain(
                    data.x[a:b], interactions=True, progress=on_states, workers=cfg.workers
                )

        return local(), {"kind": "local", "threads": cfg.workers}
    stream = run.ray.explain(
        data.qnet.linears(),
        bg.states,
        bg.weights,
        settings,
        [data.x[a:b] for a, b in batches],
        on_batch=lambda k: on_states(passes * k),
    )
    return stream, run.ray.describe()


def _sampling(
    run: Run,
    data: Ingested,
    explainer: Explainer,
    totals: SinkTotals,
    q_range: float,
    groups: list[list[int]],
) -> Sampling:
    """The manifest's ``shap.sampling``: the estimator, the stopping rule, what it reached,
    and the calibration the analysis measured itself."""
    cfg, sampler = run.cfg, explainer.sampler
    assert sampler is not None
    least = sampler.least_rounds()
    if sampler.min_rounds < least:
        run.warn(
            f"--shap-rounds {cfg.shap_max_rounds} is under the {least} rounds a "
            "standard error needs to be trusted: the error bars rest on few replicates"
        )
    if totals.states_not_reached:
        run.warn(
            f"{totals.states_not_reached} of {len(data.x)} states stopped at --shap-rounds "
            f"{sampler.max_rounds} with a standard error above {sampler.tolerance:.3g} "
            "(flagged in steps.parquet's shap_se_reached); raise --shap-rounds or the target"
        )
    calibration = calibrate(
        sampler, data.qnet.linears(), data.x, groups, cfg.seed, workers=cfg.workers
    )
    message = warning(calibration)
    if message:
        run.warn(message)
    return Sampling(
        tolerance=cfg.shap_tolerance,
        tolerance_of="the range of the recorded Q-values (max - min over steps and actions)",
        q_range=q_range,
        tolerance_abs=sampler.tolerance,
        target_se=cfg.shap_target_se,
        estimator=sampler.estimator,
        estimator_flag=cfg.shap_estimator,
        standard_error=STANDARD_ERRORS[cfg.shap_estimator],
        stopping_rule="rounds in pairs; from min_rounds on, a state stops once "
        "its largest SE is at most tolerance_abs (--shap-target-se, else --shap-tolerance "
        "x q_range), at the latest at max_rounds",
        evaluations=totals.sampled_evaluations,
        seconds=totals.sampled_seconds,
        states_not_reached=totals.states_not_reached,
        resolution=RESOLUTION,
        min_rounds=sampler.min_rounds,
        max_rounds=sampler.max_rounds,
        evaluations_per_round=sampler.evaluations_per_round,
        cap_evaluations_per_state=sampler.max_rounds * sampler.evaluations_per_round,
        largest_se=totals.largest_se,
        mean_se=totals.mean_se,
        rounds_mean=totals.rounds_mean,
        rounds_max=totals.rounds_max,
        share_at_cap=totals.share_at_cap,
        seed=cfg.seed,
        calibration=Calibration.model_validate(calibration),
    )


STANDARD_ERRORS = {
    "permutation": "SE = sqrt((c(R-1) s / sqrt(R))^2 + (eps F)^2): s the "
    "standard deviation of the R rounds' estimates (independent replicates), "
    "c(nu) = t_{nu,0.975} / z_{0.975} the small-sample correction, eps F "
    "float32's resolution times the state's largest |Q| or |base|",
    "row-permutation": "SE = sqrt(c(nu)^2 V + (eps F)^2), V = sum_b w_b^2 s_b^2 / R: s_b "
    "the standard deviation of background row b's R walks (independent strata), nu "
    "their Satterthwaite degrees of freedom, c(nu) = t_{nu,0.975} / z_{0.975}, eps F "
    "float32's resolution times the state's largest |Q| or |base|",
}
"""``shap.sampling.standard_error`` for each ``--shap-estimator``."""


def _section(
    run: Run,
    data: Ingested,
    bg: bgmod.Background,
    method: ShapMethod,
    groups: dict[str, list[str]],
    totals: SinkTotals,
    sampling: Sampling | None,
    executor: JsonObject,
    batches: list[tuple[int, int]],
    drawn: int,
) -> JsonObject:
    n, m = data.x.shape
    exact = method == "exact"
    players = totals.players
    shap = ShapModel(
        method=method,
        requested=run.cfg.shap,
        exact_budget=EXACT_BUDGET,
        max_efficiency_residual=totals.residual,
        recorded_q_max_abs_diff=data.q_drift,
        network_evaluations=int(totals.evaluations),
        groups=groups,
        description=EXACT_TEXT if exact else SAMPLED_TEXT,
        interactions=_interactions_text(players, len(groups), m),
        interaction_players=None if players is None else players[0],
        interactions_table=totals.interactions_table,
    )
    if exact:
        assert totals.dummy_share is not None
        shap.evaluations_without_dummies = int(n * (2**m - 1) * len(bg.states))
        shap.dummy_share = dict(zip(data.features, totals.dummy_share.tolist(), strict=True))
    else:
        shap.sampling = sampling
    if totals.group_residual is not None:
        shap.group_description = GROUPS_TEXT
        shap.max_group_efficiency_residual = totals.group_residual
    baseline = Baseline(
        kind=bg.kind,
        spec=bg.spec,
        rows=len(bg.states),
        file=art.BACKGROUND,
        base_values=dict(zip(data.actions, np.asarray(totals.base).tolist(), strict=True)),
    )
    if bg.requested:
        baseline.requested = bg.requested
    return ShapSection(
        baseline=baseline,
        shap=shap,
        figure_sample=FigureSample(
            steps=drawn,
            of=n,
            seed="the analysis seed",
            description="the figures draw every step up to "
            f"{FIGURE_STEPS}, beyond that a seeded sample of {FIGURE_STEPS}",
        ),
        executor=Executor.model_validate({**executor, "shap_batches": len(batches)}),
    ).dump()


EXACT_TEXT = "exact interventional Shapley values by coalition enumeration"
SAMPLED_TEXT = (
    "sampled interventional Shapley values: antithetic permutations, one per "
    "background row a round, efficiency exact; standard errors in shap_se_*"
)
GROUPS_TEXT = (
    "exact Shapley values with the groups as players, by enumerating the "
    "2^G coalitions of groups; in group_shap_*"
)


def _interactions_text(players: tuple[str, list[str]] | None, groups: int, m: int) -> str:
    """What the interactions table holds, in words."""
    if players is None:
        return "none (sampled values without groups)"
    if players[0] == "features":
        return "Shapley interaction index between features, TreeExplainer convention"
    return (
        f"Shapley interaction index between the {groups} groups (with "
        f"{m} features a pairwise table would be {m}^2 values a step)"
    )

"""The work behind each endpoint, as plain functions of a loaded analysis that return JSON
bytes. The event loop's process and the compute process run the same functions, so an
answer does not depend on where it was computed."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import orjson

from service.analysis import Analysis

StateJob = tuple[Sequence[float], tuple[float, ...] | None, str | None, bool, float | None]
"""(state in feature order, reference baseline or None, contrast action, counterfactual?,
target SE [score] or None for the analysis' own)"""

BatchArgs = tuple[
    Sequence[Sequence[float]], tuple[float, ...] | None, str | None, bool, float | None
]
"""The arguments of a ``batch`` (and an ``items``) job after the analysis: (states in
feature order, reference baseline or None, contrast action, counterfactual?, target SE)"""


def _dumps(obj: object) -> bytes:
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def explain_states(analysis: Analysis, jobs: Sequence[StateJob]) -> list[bytes]:
    """One JSON explanation per job; states that share a baseline and a target SE are
    computed together."""
    out: list[bytes | None] = [None] * len(jobs)
    groups: dict[tuple[tuple[float, ...] | None, float | None], list[int]] = {}
    for i, (_, baseline, _, _, target_se) in enumerate(jobs):
        groups.setdefault((baseline, target_se), []).append(i)
    e = analysis.explanations
    prov = e.provenance(None)
    for (baseline, target_se), idx in groups.items():
        name, explainer = e.explainer(baseline)
        x = np.asarray([jobs[i][0] for i in idx], dtype=np.float64)
        c = e.compute(x, explainer, target_se)
        for k, i in enumerate(idx):
            _, _, contrast, cf, _ = jobs[i]
            d = e.describe(c, k, contrast=contrast, counterfactual=cf, target_se=target_se)
            d["baseline"] = name
            d["provenance"] = prov
            out[i] = _dumps(d)
    return [b for b in out if b is not None]  # every job's, in order


def explain_recorded(
    analysis: Analysis,
    row: int,
    baseline: tuple[float, ...] | None,
    contrast: str | None,
    counterfactual: bool,
    target_se: float | None = None,
) -> bytes:
    """A recorded step: with the default baseline and SE, the analyzer's own stored values
    (else computed as a what-if of its state); with the step's branch outcomes where the
    analysis has them (they do not depend on the baseline)."""
    e, steps = analysis.explanations, analysis.catalogue
    name, explainer = e.explainer(baseline)
    stored = baseline is None and (target_se is None or explainer.sampler is None)
    c = e.recorded_computed([row]) if stored else e.compute(steps.x[[row]], explainer, target_se)
    d = e.describe(c, 0, contrast=contrast, counterfactual=counterfactual, target_se=target_se)
    d["baseline"] = name
    d["provenance"] = e.provenance(row)
    d["recorded"] = steps.recorded_context(row)
    d["outcomes"] = steps.step_outcomes(row)
    return _dumps(d)


def explain_items(
    analysis: Analysis,
    states: Sequence[Sequence[float]],
    baseline: tuple[float, ...] | None,
    contrast: str | None,
    counterfactual: bool,
    target_se: float | None = None,
) -> list[bytes]:
    """One JSON explanation per state, all with the same options."""
    jobs = [(x, baseline, contrast, counterfactual, target_se) for x in states]
    return explain_states(analysis, jobs)


def join_batch(items: Sequence[bytes]) -> bytes:
    """The ``/explain/batch`` response from its items."""
    return b'{"explanations":[' + b",".join(items) + b"]}"


def explain_batch(
    analysis: Analysis,
    states: Sequence[Sequence[float]],
    baseline: tuple[float, ...] | None,
    contrast: str | None,
    counterfactual: bool,
    target_se: float | None = None,
) -> bytes:
    """The whole ``/explain/batch`` response, ``{"explanations": [...]}``."""
    items = explain_items(analysis, states, baseline, contrast, counterfactual, target_se)
    return join_batch(items)


Answer = bytes | list[bytes]
"""A job's result: JSON bytes, or one per state for ``items`` (half a split batch)."""
JobFn = Callable[..., Answer]
"""A job: a function of the analysis and the job's arguments (their types by kind)."""

JOBS: dict[str, JobFn] = {
    "states": explain_states,
    "recorded": explain_recorded,
    "batch": explain_batch,
    "items": explain_items,
}

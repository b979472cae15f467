"""The work behind each endpoint, as plain functions of a loaded analysis that return JSON
bytes. The event loop's process and the compute process run the same functions, so an
answer does not depend on where it was computed."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import orjson

from service.analysis import Analysis

StateJob = tuple[Sequence[float], tuple[float, ...] | None, str | None, bool]
"""(state in feature order, reference baseline or None, contrast action, counterfactual?)"""

BatchArgs = tuple[Sequence[Sequence[float]], tuple[float, ...] | None, str | None, bool]
"""The arguments of a ``batch`` (and an ``items``) job after the analysis: (states in
feature order, reference baseline or None, contrast action, counterfactual?)"""


def _dumps(obj: object) -> bytes:
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def explain_states(analysis: Analysis, jobs: Sequence[StateJob]) -> list[bytes]:
    """One JSON explanation per job; states that share a baseline are computed together."""
    out: list[bytes | None] = [None] * len(jobs)
    groups: dict[tuple[float, ...] | None, list[int]] = {}
    for i, (_, baseline, _, _) in enumerate(jobs):
        groups.setdefault(baseline, []).append(i)
    e = analysis.explanations
    prov = e.provenance(None)
    for baseline, idx in groups.items():
        name, explainer = e.explainer(baseline)
        x = np.asarray([jobs[i][0] for i in idx], dtype=np.float64)
        c = e.compute(x, explainer)
        for k, i in enumerate(idx):
            _, _, contrast, cf = jobs[i]
            d = e.describe(c, k, contrast=contrast, counterfactual=cf)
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
) -> bytes:
    """A recorded step: with the default baseline, the analyzer's own stored values; with
    the step's branch outcomes where the analysis has them (they do not depend on the
    baseline)."""
    e, steps = analysis.explanations, analysis.catalogue
    name, explainer = e.explainer(baseline)
    c = e.recorded_computed([row]) if baseline is None else e.compute(steps.x[[row]], explainer)
    d = e.describe(c, 0, contrast=contrast, counterfactual=counterfactual)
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
) -> list[bytes]:
    """One JSON explanation per state, all with the same options."""
    return explain_states(analysis, [(x, baseline, contrast, counterfactual) for x in states])


def join_batch(items: Sequence[bytes]) -> bytes:
    """The ``/explain/batch`` response from its items."""
    return b'{"explanations":[' + b",".join(items) + b"]}"


def explain_batch(
    analysis: Analysis,
    states: Sequence[Sequence[float]],
    baseline: tuple[float, ...] | None,
    contrast: str | None,
    counterfactual: bool,
) -> bytes:
    """The whole ``/explain/batch`` response, ``{"explanations": [...]}``."""
    return join_batch(explain_items(analysis, states, baseline, contrast, counterfactual))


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

"""``shapdrive why DIR --drive ID``: a crashed drive's story in plain words, told from the
analysis folder alone (through :class:`analyzer.artefacts.AnalysisFolder`).

The story answers, in order: where did it crash; which decision caused it (the critical
step ``t*``, the last at which another action avoids the crash: :mod:`analyzer.replay`);
what each action there would have led to (its branch: return-to-go, crash or not); why
the DQN chose what it did (the largest |SHAP| of that action's Q at ``t*``, with the
features' values and units); and what seeing each feature did to what followed (the local
outcome Shapley values of ``t*``, :mod:`analyzer.outcome_shapley`: the share of the crash
and of the return-to-go that seeing it brought, against the action the policy would take
seeing nothing); and the surrogates' rules there, each feature's tests merged into one
interval (:mod:`analyzer.rules`; the raw path too with ``raw_rule``).

A drive that did not crash is said so (status 0: nothing to explain). A crash the folder
cannot explain, because the analysis has no outcomes or the drive did not replay exactly,
is said so with the reason (status 2). An unknown drive raises
:class:`analyzer.artefacts.UnknownDrive`, which names a few known ids.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np

from analyzer import artefacts as art
from analyzer import columns
from analyzer.forest import rule_text
from analyzer.forest.flat import RuleStep
from analyzer.rules import Interval, intervals_text, merge_path, threshold_units

if TYPE_CHECKING:
    import pyarrow as pa


@dataclass(frozen=True)
class Story:
    text: str
    status: int
    """0: told, or nothing to tell (no crash); 2: this folder cannot tell it."""


def crash_story(
    folder: art.AnalysisFolder, drive: str, top: int = 3, raw_rule: bool = False
) -> Story:
    """The story of ``drive`` (module docstring); at most ``top`` reasons of each kind.
    ``raw_rule`` adds each rule's raw path (its tests in the tree's order)."""
    if top < 1:
        raise ValueError(f"--top must be >= 1, got {top}")
    steps, _ = folder.read_drive(drive)
    s = steps.to_pylist()
    last = s[-1]
    if not last["collision"]:
        total = sum(r["reward"] for r in s)
        return Story(
            f"Drive {drive} did not crash: it drove {len(s)} steps to the end of its episode "
            f"(return {total:.2f}). There is no crash to explain.",
            0,
        )
    head = f"Drive {drive} crashed at step {last['step']} (t = {last['t']:.1f} s)."
    if not folder.has_outcomes():
        return Story(
            f"{head}\nThis analysis has no outcomes (it was made with --outcomes none, or "
            "before the outcomes stage existed), so it cannot tell which decision caused the "
            "crash. Run `shapdrive analyze` again with --outcomes crashes (the default).",
            2,
        )
    rows = _rows(folder.read_crashes(drive))
    if not rows:
        return Story(f"{head}\nThe analysis' crashes.parquet does not list it.", 2)
    crash = rows[0]
    if crash["replay_status"] != "exact":
        return Story(
            f"{head}\nIts replay was not exact ({crash['replay_status']}), so it has no "
            "outcomes: what another action would have led to is not known.",
            2,
        )
    t_star = crash["critical_step"]
    if t_star is None:
        return Story(
            f"{head}\nNo single other action at any of its {len(s)} steps would have avoided "
            "it: from every step, every action's branch crashed.",
            0,
        )
    lines = [head, *_decision(folder, drive, crash, last["step"])]
    state = next(r for r in s if r["step"] == t_star)
    lines += _reasons(folder, state, crash["chosen_action"], top)
    lines += _outcome_reasons(folder, drive, t_star, top)
    lines += _rules(folder, state, raw_rule)
    return Story("\n".join(lines), 0)


Row: TypeAlias = dict[str, Any]  # Any: a pyarrow to_pylist row; pyarrow has no types
"""One row of an outcome or steps table, its values typed only by the table's schema."""


def _rows(table: pa.Table | None) -> list[Row]:
    """An outcome table's rows (pyarrow's ``to_pylist``); none where the table is absent."""
    return [] if table is None else list(table.to_pylist())


def _branch(b: Row) -> str:
    """What one branch led to, in words."""
    if b["crashed"]:
        end = f"then a crash at step {b['crash_step']}"
    else:
        end = f"no crash, {b['length']} steps to the end of the episode"
    return f"return-to-go {b['return_to_go']:.2f}, {end}"


def _decision(folder: art.AnalysisFolder, drive: str, crash: Row, crash_step: int) -> list[str]:
    t_star, chosen = crash["critical_step"], crash["chosen_action"]
    out = _rows(folder.read_outcomes(drive))
    branches = {b["action"]: b for b in out if b["step"] == t_star}
    before = crash_step - t_star
    lines = [
        f"The critical decision was at step {t_star}, {before} step{'s' if before != 1 else ''} "
        "before the crash: the last step at which another action would have avoided it.",
        f"There the {folder.manifest.policy_label} chose {chosen}: {_branch(branches[chosen])}.",
        "These would have avoided the crash:",
    ]
    avoid = list(crash["avoiding_actions"])
    lines += [f"  {a}: {_branch(branches[a])}" for a in avoid]
    rest = [a for a in folder.manifest.actions if a not in avoid and a != chosen]
    if rest:
        lines.append("These would not:")
        lines += [f"  {a}: {_branch(branches[a])}" for a in rest]
    return lines


def _value(value: float, unit: str) -> str:
    return f"{value:.2f} {unit}".strip() if unit not in ("", "1") else f"{value:.2f}"


def _reasons(folder: art.AnalysisFolder, state: Row, action: str, top: int) -> list[str]:
    """The largest |SHAP| of Q(action) at the state, with the features' values and units."""
    m = folder.manifest
    phi = {f: float(state[columns.shap_column(action, f)]) for f in m.features}
    ranked = [f for f in top_by_abs(phi) if phi[f] != 0.0][:top]
    label, cols = m.score_label, dict(zip(m.actions, m.score_columns, strict=True))
    q = float(state[cols[action]])
    base = float(state[columns.base_column(action)])
    qs = ", ".join(f"{a} {float(state[cols[a]]):.3f}" for a in m.actions)
    kind = "Q-values" if label == "Q" else "logits"
    lines = [
        f"Why the {m.policy_label} chose {action} at step {state['step']} (its {kind}: {qs}): "
        f"the SHAP values of {label}({action}) = {q:.3f}, from {base:.3f} on the background, "
        "largest first:"
    ]
    for f in ranked:
        se_col = columns.shap_se_column(action, f)
        se = f" (SE {float(state[se_col]):.3f})" if state.get(se_col) is not None else ""
        lines.append(f"  {f} = {_value(float(state[f]), m.units.get(f, ''))}: {phi[f]:+.3f}{se}")
    return lines


def _outcome_reasons(folder: art.AnalysisFolder, drive: str, step: int, top: int) -> list[str]:
    """The largest local outcome Shapley values of ``step`` (crash first, then return)."""
    rows = [r for r in _rows(folder.read_outcome_shap(drive)) if r["step"] == step]
    if not rows:
        return []
    r = rows[0]
    prefix = columns.crash_shap_column("")
    names = [c[len(prefix) :] for c in r if c.startswith(prefix)]
    # a sampled game adds crash_shap_<p>_se beside crash_shap_<p>
    players = [p for p in names if not (p.endswith("_se") and p[:-3] in names)]
    crash = {p: float(r[columns.crash_shap_column(p)]) for p in players}
    ret = {p: float(r[columns.outcome_shap_column(p)]) for p in players}
    ranked = [p for p in top_outcome_players(crash, ret) if crash[p] or ret[p]][:top]
    none, seen = r.get("action_seeing_none"), r.get("action_seeing_all")
    against = (
        f": seeing nothing it would have chosen {none}, seeing everything {seen}" if none else ""
    )
    outcomes = folder.manifest.model.outcomes
    kind = (outcomes.players if outcomes is not None else "features").removesuffix("s")
    lines = [
        f"What seeing each {kind} did to what followed (outcome Shapley values at step "
        f"{step}{against}):"
    ]
    for p in ranked:
        toward = "towards" if crash[p] > 0 else "away from" if crash[p] < 0 else "neither way"
        lines.append(
            f"  {p}: {crash[p]:+.2f} of the crash ({toward} it), {ret[p]:+.2f} of the return-to-go"
        )
    if not ranked:
        lines.append("  none: every coalition of them takes the same action")
    return lines


@dataclass(frozen=True)
class SurrogateRule:
    """One surrogate's rule at a state: which tree, the action it takes, its path test by
    test, and the path's tests merged into one interval a feature (:mod:`analyzer.rules`)."""

    tree: str
    action: str
    path: list[RuleStep]
    intervals: list[Interval]

    def text(self) -> str:
        """``Faster because 19.93 < ego_vx <= 22.50 m/s and d <= 2.03 m``."""
        return intervals_text(self.action, self.intervals)


def surrogate_rules(folder: art.AnalysisFolder, state: Mapping[str, float]) -> list[SurrogateRule]:
    """The surrogates' rules at ``state`` (a value per selected feature at least): the
    VIPER tree's, which decides alone, where the analysis has one, then the forest's tree
    0, one vote of many. Thresholds are in the features' units, a normalised feature's in
    physical units where its spec gives the range (:func:`analyzer.rules.threshold_units`)."""
    m = folder.manifest
    xs = np.array([float(state[f]) for f in m.selected])
    units, normalised = threshold_units(m.feature_specs)
    forest = folder.read_forest()
    trees = [(f"the forest's tree 0 (one vote of {forest.n_trees})", forest)]
    viper = folder.read_viper()
    if viper is not None:
        trees.insert(0, ("the VIPER tree (it decides alone)", viper))
    out = []
    for name, flat in trees:
        action = m.actions[int(np.asarray(flat.classes)[flat.leaf_class(xs, tree=0)])]
        steps = flat.path(xs, tree=0)
        out.append(SurrogateRule(name, action, steps, merge_path(steps, units, normalised)))
    return out


def _rules(folder: art.AnalysisFolder, state: Row, raw: bool) -> list[str]:
    """The surrogates' rules at the state, merged into intervals (:func:`surrogate_rules`)."""
    lines = [f"As rules, on the selected features at step {state['step']}:"]
    for rule in surrogate_rules(folder, state):
        lines.append(f"  {rule.tree}: {rule.text()}")
        if raw:
            lines.append(f"    its path, test by test: {rule_text(rule.action, rule.path)}")
    return lines


def top_by_abs(values: dict[str, float]) -> list[str]:
    """Names by decreasing |value|; ties in the given order."""
    names = list(values)
    order = np.argsort([-abs(values[n]) for n in names], kind="stable")
    return [names[i] for i in order]


def top_outcome_players(crash: dict[str, float], ret: dict[str, float]) -> list[str]:
    """Players by decreasing |crash share|, then |return share|; ties in the given order."""
    return sorted(crash, key=lambda p: (-abs(crash[p]), -abs(ret[p])))

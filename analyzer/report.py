"""What the command line shows of an analysis, for ``analyze`` and ``demo`` alike: a
progress bar per stage while it runs, and the summary of its manifest when it is done."""

from __future__ import annotations

from pathlib import Path

from analyzer.artefacts import POLICY_LABELS, AnalysisFolder
from infra.jsontypes import (
    JsonMapping,
    JsonObject,
    as_float,
    as_list,
    as_object,
    as_str,
    as_str_list,
    at,
)
from infra.progress import StageBars
from recorder.schema import policy_outputs, score_label

STAGE_UNITS = {"shap": "state", "faithfulness": "step", "viper": "iteration"}
"""What each stage counts in its ``progress(stage, done, total)`` reports; the others
count closed-loop episodes."""


def stage_bars() -> StageBars:
    """The ``progress`` of :func:`analyzer.pipeline.analyze`, as tqdm bars on stderr."""
    return StageBars(STAGE_UNITS, default_unit="episode")


def summary(folder: Path | str, m: JsonMapping) -> list[str]:
    """The lines that say what the analysis in ``folder`` found, from its manifest ``m``:
    its size and baseline, SHAP's method and error (sampling's standard errors and
    calibration, if sampled), the features selected, and the forest's fidelity. The
    scores and the policy are named as the manifest names them (``Q`` of a DQN, the
    logits of a PPO)."""
    score, policy = _score_and_policy(m)
    shap, base = _section(m, "shap"), _section(m, "baseline")
    lines = [
        f"analysis {m['analysis_id']} -> {folder}",
        f"  {m['steps']} steps, {m['drives']} drives; baseline {base['spec']} "
        f"({base['rows']} rows); SHAP {shap['method']}; "
        f"max |base + sum(phi) - {score}| = {shap['max_efficiency_residual']:.1e}",
    ]
    if shap.get("sampling"):
        smp = _section(shap, "sampling")
        lines.append(
            f"  sampled: largest standard error {smp['largest_se']:.2e} (tolerance "
            f"{smp['tolerance_abs']:.2e} = {smp['tolerance']:g} x {score} range), "
            f"{smp['rounds_mean']:.1f} rounds a state, {smp['share_at_cap']:.0%} at the cap"
        )
        cal = as_object(smp.get("calibration") or {}, "calibration")
        if cal.get("checked"):
            w = _section(cal, "within_se")
            lines.append(
                f"  calibration ({cal['players']}, {cal['steps']} steps, {cal['cells']} values "
                f"against exact): {w['1']:.1%} / {w['2']:.1%} / {w['3']:.1%} within 1 / 2 / 3 "
                "SE (68.3% / 95.4% / 99.7% if calibrated)"
            )
    if shap.get("groups"):
        groups = shap["groups"]  # names by group (as written), or the names alone
        names = list(groups) if isinstance(groups, dict) else as_str_list(groups, "groups")
        lines.append(f"  groups: {', '.join(names)}")
    lines += _most_influential(m)
    sel = _section(m, "selection")
    lines.append(f"  selected {sel['selected']} (dropped {sel['dropped']})")
    fid = _section(m, "fidelity")
    ol = _section(fid, "open_loop")
    lines.append(
        f"  forest open-loop accuracy {ol['accuracy']:.3f} on held-out drives "
        f"(all features: {ol['accuracy_all_features']:.3f})"
    )
    if "closed_loop" in fid:
        cl = _section(fid, "closed_loop")
        forest, dqn = _section(cl, "surrogate"), _section(cl, "dqn")
        lines.append(
            f"  closed loop, {cl['episodes']} episodes: forest collisions "
            f"{forest['collision_rate']:.0%}, return {forest['mean_return']:.2f}"
            f"; {policy} collisions {dqn['collision_rate']:.0%}, return "
            f"{dqn['mean_return']:.2f}; agreement {cl['agreement']:.3f}"
        )
    v = as_object(fid.get("viper") or {}, "viper")
    if v.get("depth_sweep"):
        saved = as_str(at(v, "saved", "tree"), "viper.saved.tree").replace("_", "-")
        lines.append(
            f"  VIPER depth by outcome: {at(v, 'depth_sweep', 'choice')}; saved the {saved} tree "
            f"of depth {v['depth']}"
        )
    return lines + _outcome_importance(m)


def _most_influential(m: JsonMapping) -> list[str]:
    """How often each kind of other car (leader, adjacent, ...) mattered most, per action."""
    vehicles = as_object(m.get("vehicles") or {}, "vehicles")
    top = as_object(vehicles.get("most_influential") or {}, "most_influential")
    if not top:
        return []
    classes = as_str_list(
        vehicles.get("classes") or list(_section(_section(top, next(iter(top))), "counts")),
        "vehicles.classes",
    )
    return [
        "  most influential other car: "
        + "; ".join(
            f"{a}: " + ", ".join(f"{k} {at(top, a, k):.0%}" for k in classes if at(top, a, k))
            for a in as_str_list(m["actions"], "actions")
            if a in top and at(top, a, "steps")
        )
        + f" (of steps with one; {vehicles['table']})"
    ]


def _outcome_importance(m: JsonMapping) -> list[str]:
    """The three players with the largest share of the collision rate, if computed."""
    oi = as_object(m.get("outcome_importance") or {}, "outcome_importance")
    if not oi:
        return []
    collision = as_object(at(oi, "values", "collision"), "outcome_importance.values")
    shares = [(p, as_float(v, p)) for p, v in collision.items()]
    ranked = sorted(shares, key=lambda kv: -abs(kv[1]))[:3]
    return [
        f"  outcome importance ({oi['episodes']} episodes, {oi['coalitions_driven']} "
        "coalitions driven), share of the collision rate: "
        + ", ".join(f"{p} {v:+.2f}" for p, v in ranked)
    ]


def _section(m: JsonMapping, key: str) -> JsonObject:
    """``m[key]``, a JSON object (a :class:`ValueError` naming ``key`` where it is not)."""
    return as_object(m[key], key)


def _score_and_policy(m: JsonMapping) -> tuple[str, str]:
    """How texts name the explained score and the policy (``Q`` and ``DQN``, ``logit`` and
    ``PPO``), as :class:`analyzer.artefacts.Manifest` does; from the keys alone, so that a
    partial manifest reads (a DQN's where ``outputs`` or ``network`` is absent)."""
    found = m.get("outputs")
    outputs = (
        [as_object(o, "outputs") for o in as_list(found, "outputs")]
        if found
        else policy_outputs("dqn", as_str_list(m["actions"], "actions"))
    )
    algo = str(as_object(m.get("network") or {}, "network").get("algo", "dqn"))
    return score_label(outputs), POLICY_LABELS.get(algo, algo.upper())


def print_summary(folder: Path | str) -> None:
    """Print :func:`summary` of the analysis in ``folder`` (its manifest validated and
    migrated by :class:`analyzer.artefacts.AnalysisFolder`)."""
    print("\n".join(summary(folder, AnalysisFolder(folder).manifest.model.dump())))

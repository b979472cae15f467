"""What the command line shows of an analysis, for ``analyze`` and ``demo`` alike: a
progress bar per stage while it runs, and the summary of its manifest when it is done."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from analyzer.artefacts import POLICY_LABELS, AnalysisFolder
from infra.progress import StageBars
from recorder.schema import policy_outputs, score_label

STAGE_UNITS = {"shap": "state", "faithfulness": "step", "viper": "iteration"}
"""What each stage counts in its ``progress(stage, done, total)`` reports; the others
count closed-loop episodes."""


def stage_bars() -> StageBars:
    """The ``progress`` of :func:`analyzer.pipeline.analyze`, as tqdm bars on stderr."""
    return StageBars(STAGE_UNITS, default_unit="episode")


def summary(folder: Path | str, m: Mapping[str, Any]) -> list[str]:
    """The lines that say what the analysis in ``folder`` found, from its manifest ``m``:
    its size and baseline, SHAP's method and error (sampling's standard errors and
    calibration, if sampled), the features selected, and the forest's fidelity. The
    scores and the policy are named as the manifest names them (``Q`` of a DQN, the
    logits of a PPO)."""
    score, policy = _score_and_policy(m)
    shap = m["shap"]
    lines = [
        f"analysis {m['analysis_id']} -> {folder}",
        f"  {m['steps']} steps, {m['drives']} drives; baseline {m['baseline']['spec']} "
        f"({m['baseline']['rows']} rows); SHAP {shap['method']}; "
        f"max |base + sum(phi) - {score}| = {shap['max_efficiency_residual']:.1e}",
    ]
    if shap.get("sampling"):
        smp = shap["sampling"]
        lines.append(
            f"  sampled: largest standard error {smp['largest_se']:.2e} (tolerance "
            f"{smp['tolerance_abs']:.2e} = {smp['tolerance']:g} x {score} range), "
            f"{smp['rounds_mean']:.1f} rounds a state, {smp['share_at_cap']:.0%} at the cap"
        )
        cal = smp.get("calibration") or {}
        if cal.get("checked"):
            w = cal["within_se"]
            lines.append(
                f"  calibration ({cal['players']}, {cal['steps']} steps, {cal['cells']} values "
                f"against exact): {w['1']:.1%} / {w['2']:.1%} / {w['3']:.1%} within 1 / 2 / 3 "
                "SE (68.3% / 95.4% / 99.7% if calibrated)"
            )
    if shap.get("groups"):
        lines.append(f"  groups: {', '.join(shap['groups'])}")
    top = (m.get("vehicles") or {}).get("most_influential")
    if top:
        classes = m["vehicles"].get("classes") or list(next(iter(top.values()))["counts"])
        lines.append(
            "  most influential other car: "
            + "; ".join(
                f"{a}: " + ", ".join(f"{k} {top[a][k]:.0%}" for k in classes if top[a][k])
                for a in m["actions"]
                if a in top and top[a]["steps"]
            )
            + f" (of steps with one; {m['vehicles']['table']})"
        )
    lines.append(f"  selected {m['selection']['selected']} (dropped {m['selection']['dropped']})")
    fid = m["fidelity"]
    ol = fid["open_loop"]
    lines.append(
        f"  forest open-loop accuracy {ol['accuracy']:.3f} on held-out drives "
        f"(all features: {ol['accuracy_all_features']:.3f})"
    )
    if "closed_loop" in fid:
        cl = fid["closed_loop"]
        lines.append(
            f"  closed loop, {cl['episodes']} episodes: forest collisions "
            f"{cl['surrogate']['collision_rate']:.0%}, return {cl['surrogate']['mean_return']:.2f}"
            f"; {policy} collisions {cl['dqn']['collision_rate']:.0%}, return "
            f"{cl['dqn']['mean_return']:.2f}; agreement {cl['agreement']:.3f}"
        )
    v = fid.get("viper") or {}
    if v.get("depth_sweep"):
        saved = v["saved"]["tree"].replace("_", "-")
        lines.append(
            f"  VIPER depth by outcome: {v['depth_sweep']['choice']}; saved the {saved} tree "
            f"of depth {v['depth']}"
        )
    oi = m.get("outcome_importance")
    if oi:
        ranked = sorted(oi["values"]["collision"].items(), key=lambda kv: -abs(kv[1]))[:3]
        lines.append(
            f"  outcome importance ({oi['episodes']} episodes, {oi['coalitions_driven']} "
            "coalitions driven), share of the collision rate: "
            + ", ".join(f"{p} {v:+.2f}" for p, v in ranked)
        )
    return lines


def _score_and_policy(m: Mapping[str, Any]) -> tuple[str, str]:
    """How texts name the explained score and the policy (``Q`` and ``DQN``, ``logit`` and
    ``PPO``), as :class:`analyzer.artefacts.Manifest` does; from the keys alone, so that a
    partial manifest reads (a DQN's where ``outputs`` or ``network`` is absent)."""
    outputs = m.get("outputs") or policy_outputs("dqn", m["actions"])
    algo = str((m.get("network") or {}).get("algo", "dqn"))
    return score_label(outputs), POLICY_LABELS.get(algo, algo.upper())


def print_summary(folder: Path | str) -> None:
    """Print :func:`summary` of the analysis in ``folder`` (its manifest validated and
    migrated by :class:`analyzer.artefacts.AnalysisFolder`)."""
    print("\n".join(summary(folder, AnalysisFolder(folder).manifest.model.dump())))

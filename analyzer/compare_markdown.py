"""``compare.md``: the Markdown of a comparison (:func:`analyzer.compare.compare`'s result),
section by section: driving, importance, selection, fidelity, rules and decision regions.

A pure function of the result dict, so that the report and ``compare.json`` cannot say
different things."""

from __future__ import annotations

from typing import Any


def _baseline_line(r: dict[str, Any]) -> str:
    a, b = r["baseline"]["a"], r["baseline"]["b"]
    if r["warnings"]:
        how = ""
    elif a["sha256"] == b["sha256"]:
        how = ", the same states"
    else:
        how = ", each sampled from its own analysis's drives"
    return (
        f"SHAP baselines: A `{a['spec']}` ({a['rows']} rows), "
        f"B `{b['spec']}` ({b['rows']} rows){how}."
    )


def _f(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def markdown(r: dict[str, Any]) -> str:
    """The report, with the figures written beside it."""
    lines = [
        f"# {r['a']['label']} vs {r['b']['label']}",
        "",
        f"A: `{r['a']['folder']}` (analysis {r['a']['analysis_id']}); "
        f"B: `{r['b']['folder']}` (analysis {r['b']['analysis_id']}).",
        "",
        *[f"> **Warning**: {w}.\n" for w in r["warnings"]],
        _baseline_line(r),
        "",
        *_driving_lines(r),
        *_importance_lines(r),
        *_fidelity_lines(r),
        *_rule_lines(r),
        *_region_lines(r),
    ]
    return "\n".join(lines) + "\n"


def _sides(r: dict[str, Any]) -> tuple[tuple[str, str], tuple[str, str]]:
    return ("a", r["a"]["label"]), ("b", r["b"]["label"])


def _driving_lines(r: dict[str, Any]) -> list[str]:
    lines = [
        f"## Driving (the {_policies(r)}, closed loop, same seeds)",
        "",
        "| | collision rate | mean return (own reward) | mean speed m/s | gap p5 / median m "
        "| THW p5 / median s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for key, lab in _sides(r):
        d = r["driving"][key]
        lines.append(
            f"| {lab} | {_f(d['collision_rate'], 2)} | {_f(d['mean_return'], 2)} "
            f"| {_f(d['mean_speed'], 2)} | {_f(d['gap_p5'], 1)} / "
            f"{_f(d['gap_median'], 1)} | {_f(d['thw_p5'], 2)} / {_f(d['thw_median'], 2)} |"
        )
    return lines


def _importance_lines(r: dict[str, Any]) -> list[str]:
    lines = [
        "",
        f"## Feature importance (mean |SHAP| of each action's {score_label(r)})",
        "",
        "![importance](importance.png)",
        "",
        "| action | feature | A | B | change |",
        "| --- | --- | --- | --- | --- |",
    ]
    for act, feats in r["importance"].items():
        for feat, v in feats.items():
            lines.append(f"| {act} | {feat} | {v['a']:.4f} | {v['b']:.4f} | {v['change']:+.4f} |")
    s = r["selection"]
    return [
        *lines,
        "",
        "## Selected features",
        "",
        f"A keeps {s['a']}; B keeps {s['b']}."
        + (f" Added in B: {s['added']}." if s["added"] else "")
        + (f" Dropped in B: {s['removed']}." if s["removed"] else "")
        + (" The same features." if s["a"] == s["b"] else ""),
    ]


def _fidelity_lines(r: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "## Surrogate fidelity",
        "",
        "| | held-out accuracy (D*) | (all features) | closed-loop agreement |",
        "| --- | --- | --- | --- |",
    ]
    for key, lab in _sides(r):
        fd = r["fidelity"][key]
        lines.append(
            f"| {lab} | {_f(fd['open_loop_accuracy'])} | "
            f"{_f(fd['open_loop_accuracy_all_features'])} | "
            f"{_f(fd['closed_loop_agreement'])} |"
        )
    if not any(r["fidelity"][k].get("viper") for k in ("a", "b")):
        return lines
    lines += [
        "",
        "The VIPER tree (one tree, by Q-DAgger; its rule is its decision):",
        "",
        "| | depth | leaves | held-out accuracy | collision rate | mean return | agreement |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, lab in _sides(r):
        v = r["fidelity"][key].get("viper")
        if v is None:
            lines.append(f"| {lab} | (none: no closed loop) | | | | | |")
            continue
        lines.append(
            f"| {lab} | {v['depth']} | {v['leaves']} | {_f(v['open_loop_accuracy'])} | "
            f"{_f(v['closed_loop_collision_rate'], 2)} | "
            f"{_f(v['closed_loop_mean_return'])} | {_f(v['closed_loop_agreement'])} |"
        )
    return lines


def _rule_lines(r: dict[str, Any]) -> list[str]:
    """Each side's surrogates' rules at one state, each feature's tests merged into one
    interval, as ``why`` and the page print them."""
    rules = r["rules"]
    lines = [
        "",
        "## Rules at the example state",
        "",
        f"At {rules['state_text']} (A's example state), each surrogate's path with each "
        "feature's tests merged into one interval:",
        "",
    ]
    for key in ("a", "b"):
        lines += [f"- {key.upper()}, {x['tree']}: {x['rule']}" for x in rules[key]]
    return [*lines, "", "Where the forests cut each feature:", "", "![thresholds](thresholds.png)"]


def _region_lines(r: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "## Where the forests choose differently",
        "",
        "Each row: two selected features on a grid over the recorded range "
        "(1st-99th percentile), the others at the median recorded state.",
        "",
        "![decision regions](decision_regions.png)",
        "",
        "| x | y | others fixed at | grid where A and B differ |",
        "| --- | --- | --- | --- |",
    ]
    for g in r["decision_regions"]:
        fixed = ", ".join(f"{k} = {v:.1f}" for k, v in g["fixed"].items())
        lines.append(f"| {g['x']} | {g['y']} | {fixed} | {g['disagreement']:.0%} |")
    return lines


def score_label(r: dict[str, Any]) -> str:
    """How the report names the explained scores: ``Q`` or ``logit`` when both analyses
    explain the same kind, ``score`` when they differ (a DQN against a PPO)."""
    a, b = (r[k].get("score_label", "Q") for k in ("a", "b"))
    return a if a == b else "score"


def _policies(r: dict[str, Any]) -> str:
    a, b = (r[k].get("policy", "DQN") for k in ("a", "b"))
    return f"{a}s" if a == b else f"{a} and the {b}"

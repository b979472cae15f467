"""``compare.md``: the Markdown of a comparison (:func:`analyzer.compare.compare`'s result),
section by section: driving, importance, selection, fidelity, rules and decision regions.

A pure function of the result dict, so that the report and ``compare.json`` cannot say
different things."""

from __future__ import annotations

from infra.jsontypes import JsonMapping, JsonValue, as_list, as_object, at


def _baseline_line(r: JsonMapping) -> str:
    a, b = at(r, "baseline", "a"), at(r, "baseline", "b")
    if r["warnings"]:
        how = ""
    elif at(a, "sha256") == at(b, "sha256"):
        how = ", the same states"
    else:
        how = ", each sampled from its own analysis's drives"
    return (
        f"SHAP baselines: A `{at(a, 'spec')}` ({at(a, 'rows')} rows), "
        f"B `{at(b, 'spec')}` ({at(b, 'rows')} rows){how}."
    )


def _f(x: JsonValue, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def markdown(r: JsonMapping) -> str:
    """The report, with the figures written beside it."""
    lines = [
        f"# {at(r, 'a', 'label')} vs {at(r, 'b', 'label')}",
        "",
        f"A: `{at(r, 'a', 'folder')}` (analysis {at(r, 'a', 'analysis_id')}); "
        f"B: `{at(r, 'b', 'folder')}` (analysis {at(r, 'b', 'analysis_id')}).",
        "",
        *[f"> **Warning**: {w}.\n" for w in as_list(r["warnings"], "warnings")],
        _baseline_line(r),
        "",
        *_driving_lines(r),
        *_importance_lines(r),
        *_fidelity_lines(r),
        *_rule_lines(r),
        *_region_lines(r),
    ]
    return "\n".join(lines) + "\n"


def _sides(r: JsonMapping) -> tuple[tuple[str, str], tuple[str, str]]:
    return ("a", str(at(r, "a", "label"))), ("b", str(at(r, "b", "label")))


def _driving_lines(r: JsonMapping) -> list[str]:
    lines = [
        f"## Driving (the {_policies(r)}, closed loop, same seeds)",
        "",
        "| | collision rate | mean return (own reward) | mean speed m/s | gap p5 / median m "
        "| THW p5 / median s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for key, lab in _sides(r):
        d = as_object(at(r, "driving", key), f"driving.{key}")
        lines.append(
            f"| {lab} | {_f(d['collision_rate'], 2)} | {_f(d['mean_return'], 2)} "
            f"| {_f(d['mean_speed'], 2)} | {_f(d['gap_p5'], 1)} / "
            f"{_f(d['gap_median'], 1)} | {_f(d['thw_p5'], 2)} / {_f(d['thw_median'], 2)} |"
        )
    return lines


def _importance_lines(r: JsonMapping) -> list[str]:
    lines = [
        "",
        f"## Feature importance (mean |SHAP| of each action's {score_label(r)})",
        "",
        "![importance](importance.png)",
        "",
        "| action | feature | A | B | change |",
        "| --- | --- | --- | --- | --- |",
    ]
    for act, feats in as_object(r["importance"], "importance").items():
        for feat, v in as_object(feats, f"importance.{act}").items():
            a, b, change = (at(v, k) for k in ("a", "b", "change"))
            lines.append(f"| {act} | {feat} | {a:.4f} | {b:.4f} | {change:+.4f} |")
    s = as_object(r["selection"], "selection")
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


def _fidelity_lines(r: JsonMapping) -> list[str]:
    lines = [
        "",
        "## Surrogate fidelity",
        "",
        "| | held-out accuracy (D*) | (all features) | closed-loop agreement |",
        "| --- | --- | --- | --- |",
    ]
    for key, lab in _sides(r):
        fd = as_object(at(r, "fidelity", key), f"fidelity.{key}")
        lines.append(
            f"| {lab} | {_f(fd['open_loop_accuracy'])} | "
            f"{_f(fd['open_loop_accuracy_all_features'])} | "
            f"{_f(fd['closed_loop_agreement'])} |"
        )
    if not any(as_object(at(r, "fidelity", k), k).get("viper") for k in ("a", "b")):
        return lines
    lines += [
        "",
        "The VIPER tree (one tree, by Q-DAgger; its rule is its decision):",
        "",
        "| | depth | leaves | held-out accuracy | collision rate | mean return | agreement |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, lab in _sides(r):
        found = as_object(at(r, "fidelity", key), f"fidelity.{key}").get("viper")
        if found is None:
            lines.append(f"| {lab} | (none: no closed loop) | | | | | |")
            continue
        v = as_object(found, f"fidelity.{key}.viper")
        lines.append(
            f"| {lab} | {v['depth']} | {v['leaves']} | {_f(v['open_loop_accuracy'])} | "
            f"{_f(v['closed_loop_collision_rate'], 2)} | "
            f"{_f(v['closed_loop_mean_return'])} | {_f(v['closed_loop_agreement'])} |"
        )
    return lines


def _rule_lines(r: JsonMapping) -> list[str]:
    """Each side's surrogates' rules at one state, each feature's tests merged into one
    interval, as ``why`` and the page print them."""
    rules = as_object(r["rules"], "rules")
    lines = [
        "",
        "## Rules at the example state",
        "",
        f"At {rules['state_text']} (A's example state), each surrogate's path with each "
        "feature's tests merged into one interval:",
        "",
    ]
    for key in ("a", "b"):
        sides = as_list(rules[key], f"rules.{key}")
        lines += [f"- {key.upper()}, {at(x, 'tree')}: {at(x, 'rule')}" for x in sides]
    return [*lines, "", "Where the forests cut each feature:", "", "![thresholds](thresholds.png)"]


def _region_lines(r: JsonMapping) -> list[str]:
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
    for g in as_list(r["decision_regions"], "decision_regions"):
        held = as_object(at(g, "fixed"), "decision_regions.fixed")
        fixed = ", ".join(f"{k} = {v:.1f}" for k, v in held.items())
        lines.append(f"| {at(g, 'x')} | {at(g, 'y')} | {fixed} | {at(g, 'disagreement'):.0%} |")
    return lines


def score_label(r: JsonMapping) -> str:
    """How the report names the explained scores: ``Q`` or ``logit`` when both analyses
    explain the same kind, ``score`` when they differ (a DQN against a PPO)."""
    a, b = (str(as_object(r[k], k).get("score_label", "Q")) for k in ("a", "b"))
    return a if a == b else "score"


def _policies(r: JsonMapping) -> str:
    a, b = (str(as_object(r[k], k).get("policy", "DQN")) for k in ("a", "b"))
    return f"{a}s" if a == b else f"{a} and the {b}"

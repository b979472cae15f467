"""``shapdrive compare``: what changes in a policy's reasoning when its reward changes.

Given two analyses (say the paper-reward DQN and the safe-gap DQN, recorded on the same
seeds), it reports, as Markdown with figures and as JSON:

- the change in mean |SHAP| of each feature, for each action;
- the change in the selected features;
- the fidelity of each surrogate forest;
- how the rules differ: the split thresholds each forest uses on every feature, and where
  in state space the two forests choose differently, on a grid over the selected
  features (a decision-region plot);
- the driving outcomes: collision rate, return, speed, gap and time-headway.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from analyzer.artefacts import BACKGROUND, MANIFEST, SURROGATE_TREES, AnalysisFolder
from analyzer.colors import action_colors, hex_color
from analyzer.compare_markdown import markdown, score_label
from analyzer.distill import DRIVING_KEYS
from analyzer.manifest_schema import Fidelity
from analyzer.rules import unit_suffix
from analyzer.why import surrogate_rules
from infra.files import atomic_dir, atomic_path
from infra.jsontypes import JsonMapping, JsonObject, JsonValue, as_float, as_object, at

if TYPE_CHECKING:
    from matplotlib.figure import Figure

log = logging.getLogger(__name__)

GRID = 120
"""Points per axis of the decision-region grid."""


class ComparedAnalysis:
    """The parts of an analysis folder a comparison reads."""

    def __init__(self, folder: str | Path) -> None:
        self.store = AnalysisFolder(folder, require=(MANIFEST, SURROGATE_TREES))
        self.folder = self.store.folder
        m = self.store.manifest
        self.manifest = m.model
        self.forest = self.store.read_forest()
        self.features = list(m.features)
        self.actions = list(m.actions)
        self.selected = list(m.selected)
        self._label = m.label

    def label(self) -> str:
        policy = self.store.manifest.policy_label
        return f"{self._label}, {policy} ({self.manifest.model_sha256[:8]})"

    def predict(self, states: np.ndarray) -> np.ndarray:
        """Action indexes the forest chooses for full states ``(n, M)``."""
        cols = [self.features.index(f) for f in self.forest.feature_names]
        classes = np.asarray(self.forest.classes)
        return np.asarray(classes[self.forest.predict(states[:, cols])])

    def thresholds(self) -> dict[str, np.ndarray]:
        """Every split threshold of the forest, by feature."""
        internal = self.forest.children_left >= 0
        out = {}
        for j, f in enumerate(self.forest.feature_names):
            out[f] = np.sort(self.forest.threshold[internal & (self.forest.feature == j)])
        return out


def _median_state(a: ComparedAnalysis) -> np.ndarray:
    steps = a.store.read_steps(columns=a.features)
    return np.array([float(np.median(steps.column(f).to_numpy())) for f in a.features])


def _ranges(
    a: ComparedAnalysis, b: ComparedAnalysis, features: Sequence[str]
) -> dict[str, tuple[float, float]]:
    """The 1st-99th percentile of each feature over both analyses' recorded states."""
    out = {}
    for f in features:
        v = np.concatenate([x.store.read_steps(columns=[f]).column(f).to_numpy() for x in (a, b)])
        lo, hi = np.percentile(v, [1, 99])
        if hi - lo < 1e-6:
            lo, hi = lo - 1, hi + 1
        out[f] = (float(lo), float(hi))
    return out


def compare(a_dir: str | Path, b_dir: str | Path) -> JsonObject:
    """The comparison as a JSON-ready dict (no figures)."""
    a, b = ComparedAnalysis(a_dir), ComparedAnalysis(b_dir)
    if a.features != b.features or a.actions != b.actions:
        raise ValueError(
            f"the two analyses explain different features or actions: {a.features} "
            f"{a.actions} vs {b.features} {b.actions}; compare two policies of one scenario"
        )
    ia, ib = a.manifest.importance, b.manifest.importance
    imp: JsonObject = {
        act: {
            f: {"a": ia[act][f], "b": ib[act][f], "change": ib[act][f] - ia[act][f]}
            for f in a.features
        }
        for act in a.actions
    }
    sel: JsonObject = {
        "a": [*a.selected],
        "b": [*b.selected],
        "added": [f for f in b.selected if f not in a.selected],
        "removed": [f for f in a.selected if f not in b.selected],
        "share": {
            f: {"a": a.manifest.selection.share[f], "b": b.manifest.selection.share[f]}
            for f in a.features
        },
    }
    fidelity: JsonObject = {key: _fidelity(x.manifest.fidelity) for key, x in (("a", a), ("b", b))}
    driving: JsonObject = {}
    for key, x in (("a", a), ("b", b)):
        dqn = as_object((x.manifest.fidelity.closed_loop or {}).get("dqn", {}), "closed_loop.dqn")
        driving[key] = {k: dqn.get(k) for k in (*DRIVING_KEYS, "mean_return_by_reward")}
    thr: JsonObject = {}
    ta, tb = a.thresholds(), b.thresholds()
    for f in sorted(set(ta) | set(tb)):
        thr[f] = {k: _summary(t.get(f)) for k, t in (("a", ta), ("b", tb))}
    regions = _disagreement(a, b, region_features(a, b))
    base_a, base_b = _baseline(a), _baseline(b)
    baseline: JsonObject = {"a": base_a, "b": base_b}
    warnings = baseline_warnings(base_a, base_b) + score_warnings(
        a.store.manifest.score_label, b.store.manifest.score_label
    )
    for w in warnings:
        log.warning(w)
    return {
        "warnings": [*warnings],
        "baseline": baseline,
        "a": {
            "label": a.label(),
            "folder": str(a.folder),
            "analysis_id": a.manifest.analysis_id,
            "model_sha256": a.manifest.model_sha256,
            "policy": a.store.manifest.policy_label,
            "score_label": a.store.manifest.score_label,
        },
        "b": {
            "label": b.label(),
            "folder": str(b.folder),
            "analysis_id": b.manifest.analysis_id,
            "model_sha256": b.manifest.model_sha256,
            "policy": b.store.manifest.policy_label,
            "score_label": b.store.manifest.score_label,
        },
        "importance": imp,
        "selection": sel,
        "fidelity": fidelity,
        "driving": driving,
        "thresholds": thr,
        "rules": rules_at(a, b),
        "decision_regions": regions,
    }


def _baseline(x: ComparedAnalysis) -> JsonObject:
    """What one side's SHAP values are relative to: the baseline's kind, what it holds,
    what was asked for, and the hash of its states."""
    b = x.manifest.baseline
    return {
        "kind": b.kind,
        "spec": b.spec,
        "requested": b.spec if b.requested is None else b.requested,
        "rows": b.rows,
        "sha256": x.manifest.artefacts.get(b.file or BACKGROUND),
        "base_values": {**b.base_values},
    }


def _fidelity(fid: Fidelity) -> JsonObject:
    """One side's fidelity figures: open loop, closed loop and the VIPER tree's."""
    cl = fid.closed_loop or {}
    return {
        "open_loop_accuracy": fid.open_loop["accuracy"],
        "open_loop_accuracy_all_features": fid.open_loop["accuracy_all_features"],
        "closed_loop_agreement": cl.get("agreement"),
        "closed_loop_surrogate_collision_rate": as_object(
            cl.get("surrogate", {}), "closed_loop.surrogate"
        ).get("collision_rate"),
        "viper": _viper_summary(fid.viper),
    }


def baseline_warnings(a: JsonMapping, b: JsonMapping) -> list[str]:
    """Why the two sides' SHAP values may not be comparable, if they may not: a Shapley
    value measures a feature against the baseline, so a different baseline moves every
    value (and the importance) even for one and the same policy."""
    if (a["kind"], a["spec"]) != (b["kind"], b["spec"]):
        return [
            f"the analyses use different SHAP baselines (A: {a['spec']}, {a['rows']} rows; "
            f"B: {b['spec']}, {b['rows']} rows): importance and SHAP changes mix the "
            "policies' difference with the baselines'. Re-run one with the other's "
            "--background for a like-for-like comparison"
        ]
    return []


SCORE_UNITS = {
    "Q": "Q values, expected discounted returns in reward units",
    "logit": "logits, log-probabilities up to a constant a state",
}


def score_warnings(a: str, b: str) -> list[str]:
    """Why the importance numbers of the two sides may not be comparable: a DQN's SHAP
    values are in reward units, a PPO's in log-odds, so only their rankings compare."""
    if a == b:
        return []
    return [
        f"A explains {SCORE_UNITS.get(a, a)}; B explains {SCORE_UNITS.get(b, b)}: their "
        "importance and SHAP numbers are in different units. Compare each side's ranking "
        "of the features, the forests and the driving, not the numbers"
    ]


REGION_FEATURES = 4
"""Decision regions are drawn for pairs of at most this many features (6 pairs)."""


def _viper_summary(v: JsonMapping | None) -> JsonObject | None:
    """The VIPER tree's figures, for compare: None where the analysis has no tree."""
    if not v:
        return None
    own = as_object(at(v, "closed_loop", "viper"), "closed_loop.viper")
    return {
        "depth": v["depth"],
        "leaves": v["leaves"],
        "open_loop_accuracy": at(v, "open_loop", "accuracy"),
        "closed_loop_collision_rate": own["collision_rate"],
        "closed_loop_mean_return": own["mean_return"],
        "closed_loop_agreement": own["agreement"],
        "goal_met": at(v, "goal", "met"),
    }


def region_features(a: ComparedAnalysis, b: ComparedAnalysis) -> list[str]:
    """The features selected by either analysis, the most important first (by their summed
    share of mean |SHAP|), at most :data:`REGION_FEATURES`, in feature order."""
    union = [f for f in a.features if f in set(a.selected) | set(b.selected)]
    share = {f: a.manifest.selection.share[f] + b.manifest.selection.share[f] for f in union}
    keep = set(sorted(union, key=lambda f: -share[f])[:REGION_FEATURES])
    return [f for f in union if f in keep]


def _summary(t: np.ndarray | None) -> JsonObject | None:
    if t is None or len(t) == 0:
        return None
    q = np.percentile(t, [10, 50, 90])
    return {"splits": len(t), "p10": float(q[0]), "median": float(q[1]), "p90": float(q[2])}


def _pairs(features: Sequence[str]) -> list[tuple[str, str]]:
    return [
        (features[i], features[j])
        for i in range(len(features))
        for j in range(i + 1, len(features))
    ]


def _grid(
    a: ComparedAnalysis,
    b: ComparedAnalysis,
    fx: str,
    fy: str,
    ranges: dict[str, tuple[float, float]],
    base: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    gx = np.linspace(*ranges[fx], GRID)
    gy = np.linspace(*ranges[fy], GRID)
    xx, yy = np.meshgrid(gx, gy)
    states = np.tile(base, (xx.size, 1))
    states[:, a.features.index(fx)] = xx.ravel()
    states[:, a.features.index(fy)] = yy.ravel()
    return gx, gy, a.predict(states).reshape(xx.shape), b.predict(states).reshape(xx.shape)


def _disagreement(
    a: ComparedAnalysis, b: ComparedAnalysis, features: Sequence[str]
) -> list[JsonValue]:
    """Per pair of features (others at the median recorded state): the share of the grid
    where the two forests choose differently."""
    ranges = _ranges(a, b, features)
    base = (_median_state(a) + _median_state(b)) / 2
    out: list[JsonValue] = []
    for fx, fy in _pairs(features):
        _, _, pa_, pb = _grid(a, b, fx, fy, ranges, base)
        fixed = {f: float(base[a.features.index(f)]) for f in features if f not in (fx, fy)}
        out.append(
            {
                "x": fx,
                "y": fy,
                "fixed": {**fixed},
                "range_x": [*ranges[fx]],
                "range_y": [*ranges[fy]],
                "disagreement": float(np.mean(pa_ != pb)),
            }
        )
    return out


def figure(a_dir: str | Path, b_dir: str | Path, path: Path) -> Path:
    """Decision regions of both forests and where they differ, one row per feature pair."""
    import matplotlib  # slow to import: only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Rectangle

    a, b = ComparedAnalysis(a_dir), ComparedAnalysis(b_dir)
    features = region_features(a, b)
    ranges = _ranges(a, b, features)
    base = (_median_state(a) + _median_state(b)) / 2
    pairs = _pairs(features)
    colors = {k: hex_color(v) for k, v in action_colors(a.actions).items()}
    cmap = ListedColormap([colors[x] for x in a.actions])
    fig, axes = plt.subplots(len(pairs), 3, figsize=(12, 3.4 * len(pairs)), dpi=110, squeeze=False)
    for r, (fx, fy) in enumerate(pairs):
        gx, gy, pa_, pb = _grid(a, b, fx, fy, ranges, base)
        fixed = ", ".join(
            f"{f} = {base[a.features.index(f)]:.1f}" for f in features if f not in (fx, fy)
        )
        for c, (title, z) in enumerate(((a.label(), pa_), (b.label(), pb))):
            ax = axes[r, c]
            ax.pcolormesh(
                gx, gy, z, cmap=cmap, vmin=-0.5, vmax=len(a.actions) - 0.5, shading="auto"
            )
            ax.set_title(title, fontsize=9)
        ax = axes[r, 2]
        ax.pcolormesh(
            gx, gy, (pa_ != pb).astype(float), cmap="Reds", vmin=0, vmax=1.5, shading="auto"
        )
        ax.set_title(f"where they differ ({np.mean(pa_ != pb):.0%} of the grid)", fontsize=9)
        for ax in axes[r]:
            ax.set_xlabel(fx)
            ax.set_ylabel(fy)
        axes[r, 0].annotate(fixed, (0.01, 0.01), xycoords="axes fraction", fontsize=7)
    handles = [Rectangle((0, 0), 1, 1, color=colors[x]) for x in a.actions]
    fig.legend(handles, a.actions, loc="upper center", ncol=len(a.actions), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _save(fig, path)


def thresholds_figure(a_dir: str | Path, b_dir: str | Path, path: Path) -> Path:
    """Histograms of the split thresholds each forest uses, per feature."""
    import matplotlib  # slow to import, likewise

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = ComparedAnalysis(a_dir), ComparedAnalysis(b_dir)
    ta, tb = a.thresholds(), b.thresholds()
    feats = [f for f in a.features if f in ta or f in tb]
    fig, axes = plt.subplots(1, len(feats), figsize=(4 * len(feats), 3.2), dpi=110, squeeze=False)
    for ax, f in zip(axes[0], feats, strict=True):
        vals = [t for t in (ta.get(f), tb.get(f)) if t is not None and len(t)]
        if not vals:
            continue
        bins = np.linspace(min(v.min() for v in vals), max(v.max() for v in vals), 40)
        for t, lab, col in ((ta.get(f), a.label(), "C0"), (tb.get(f), b.label(), "C1")):
            if t is not None and len(t):
                ax.hist(t, bins=bins, alpha=0.55, color=col, label=f"{lab}: {len(t)} splits")
        ax.set_xlabel(f"{f} split threshold")
        ax.set_ylabel("splits")
        ax.legend(fontsize=7)
    fig.suptitle("Where the forests cut each feature", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def importance_figure(result: JsonMapping, path: Path) -> Path:
    """Mean |SHAP| per feature and action, side by side for the two analyses."""
    import matplotlib  # slow to import, likewise

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    importance = as_object(result["importance"], "importance")
    actions = list(importance)
    feats = list(as_object(next(iter(importance.values())), "importance"))
    fig, axes = plt.subplots(
        1, len(actions), figsize=(4.2 * len(actions), 3.4), dpi=110, squeeze=False
    )
    y = np.arange(len(feats))
    for ax, act in zip(axes[0], actions, strict=True):
        va = [as_float(at(importance, act, f, "a"), "importance") for f in feats]
        vb = [as_float(at(importance, act, f, "b"), "importance") for f in feats]
        ax.barh(y + 0.2, va, 0.4, label=str(at(result, "a", "label")), color="C0")
        ax.barh(y - 0.2, vb, 0.4, label=str(at(result, "b", "label")), color="C1")
        ax.set_yticks(y, feats)
        ax.invert_yaxis()
        ax.set_title(f"{score_label(result)}({act}): mean |SHAP|", fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: Figure, path: Path) -> Path:
    import matplotlib.pyplot as plt  # slow to import, likewise

    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return path


def rules_at(a: ComparedAnalysis, b: ComparedAnalysis) -> JsonObject:
    """Both sides' surrogates' rules at A's example state (:func:`analyzer.why.surrogate_rules`:
    the VIPER tree's, then the forest's tree 0), merged into one interval a feature."""
    m = a.store.manifest
    state = m.example
    units = m.units
    shown = ", ".join(f"{f} = {v:.2f}{unit_suffix(units.get(f, ''))}" for f, v in state.items())
    return {
        "state": {**state},
        "state_text": shown,
        **{
            key: [
                {"tree": x.tree, "action": x.action, "rule": x.text()}
                for x in surrogate_rules(side.store, state)
            ]
            for key, side in (("a", a), ("b", b))
        },
    }


def write_report(a_dir: str | Path, b_dir: str | Path, out: str | Path) -> Path:
    """``out/compare.md``, ``compare.json`` and the figures, written atomically as a folder."""
    out = Path(out)
    if out.exists() and not (out / "compare.json").is_file() and any(out.iterdir()):
        raise FileExistsError(
            f"{out} exists and is not a comparison report (it has no compare.json): "
            "choose another --out, so that nothing of yours is replaced"
        )
    with atomic_dir(out, overwrite=True) as tmp:
        result = compare(a_dir, b_dir)
        (tmp / "compare.json").write_text(json.dumps(result, indent=2) + "\n")
        importance_figure(result, tmp / "importance.png")
        thresholds_figure(a_dir, b_dir, tmp / "thresholds.png")
        figure(a_dir, b_dir, tmp / "decision_regions.png")
        (tmp / "compare.md").write_text(markdown(result))
    return out / "compare.md"

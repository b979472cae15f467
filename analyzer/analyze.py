"""``shapdrive analyze``: from recorded drives to explanations, a surrogate forest and
its fidelity, written as one analysis folder.

The folder is built under a temporary name beside ``--out`` and renamed at the end, so
an interrupted run leaves nothing that looks complete. The same inputs and seed give the
same ``steps.parquet``, byte for byte.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from analyzer.distill import ForestConfig
from analyzer.selection import SelectionRule
from recorder.schema import q_field

log = logging.getLogger(__name__)

ANALYSIS_VERSION = "1"
PAPER_INSTANCE = {"d": 11.56, "ego_vx": 20.00, "front_vx": 21.17}
"""The instance whose path the paper's Fig. 6 follows."""


def shap_column(action: str, feature: str) -> str:
    return f"shap_{action}_{feature}"


def base_column(action: str) -> str:
    return f"base_{action}"


def interaction_column(fi: str, fj: str) -> str:
    return f"{fi}__{fj}"


@dataclass(frozen=True)
class AnalyzeConfig:
    """One analysis. Defaults follow the paper where it says, and say so where it doesn't."""

    inputs: tuple[Path, ...]
    """MCAP files or folders of one model's drives."""
    out: Path
    """The analysis folder to create."""
    background: str = "100"
    """``N`` (random sample), ``kmeans:K`` or ``reference:d=..,...``; see
    :mod:`analyzer.background`. Not in the paper; 100 as in shap's examples."""
    seed: int = 0
    """Seeds the background sample, k-means, the drive split, the forest and the
    closed-loop episodes."""
    selection: SelectionRule = field(default_factory=SelectionRule)
    """Which features D* keeps (the paper keeps d, ego_vx, front_vx)."""
    forest: ForestConfig = field(default_factory=ForestConfig)
    closed_loop_episodes: int = 100
    """Seeded episodes the forest and the DQN each drive."""
    workers: int = 2
    """Threads for SHAP and ingest, processes for the closed loop (2 cores here)."""
    instance: Mapping[str, float] = field(default_factory=lambda: dict(PAPER_INSTANCE))
    """The state whose tree path Fig. 6 highlights."""
    timelines: bool = True
    """Write a Rerun timeline per drive, ``timelines/<drive>.rrd``."""
    overwrite: bool = False


def analyze(cfg: AnalyzeConfig, progress: Callable[[str, int, int], None] | None = None) -> Path:
    """Run the whole analysis; returns the analysis folder.

    ``progress(stage, done, total)`` reports long stages: ``shap`` (states) and
    ``closed loop`` (episodes).
    """
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise FileExistsError(f"{out} exists; choose another --out or pass --overwrite")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        _run(cfg, tmp, progress)
        if out.exists():
            trash = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(trash)
            tmp.rename(out)
            shutil.rmtree(trash)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _run(cfg: AnalyzeConfig, tmp: Path, progress: Callable[[str, int, int], None] | None) -> None:
    from analyzer import background as bgmod
    from analyzer.distill import closed_loop, fit_forest, open_loop, split_by_drive
    from analyzer.forest import FlatForest, save_skops
    from analyzer.ingest import load
    from analyzer.selection import importance, select
    from analyzer.shapley import MLPShapley
    from recorder.qnet import load_qnet

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ds = load(cfg.inputs, workers=cfg.workers)
    timings["ingest_s"] = time.perf_counter() - t0
    features, actions = ds.features, ds.actions
    model_path = tmp / "model.zip"
    model_path.write_bytes(ds.model)
    model = load_qnet(model_path)
    if model.sha256 != ds.model_sha256:
        raise ValueError("the attached model's sha256 does not match the recording")
    x = ds.states()
    q_recorded = ds.q_values()
    q_model = model.qnet.q_values(x.astype(np.float32)).astype(np.float64)
    q_drift = float(np.max(np.abs(q_model - q_recorded)))
    if q_drift > 1e-4:
        raise ValueError(
            f"the attached model does not reproduce the recorded Q-values (max "
            f"difference {q_drift:.2e}); the recording or the model is damaged"
        )

    # SHAP (Eq. 8-11)
    t0 = time.perf_counter()
    bg = bgmod.choose(cfg.background, x, features, cfg.seed)
    explainer = MLPShapley(model.qnet.linears(), bg.states, bg.weights)
    done = [0]

    def on_states(n: int) -> None:
        done[0] += n
        if progress:
            progress("shap", done[0], len(x))

    exp = explainer.explain(x, interactions=True, progress=on_states, workers=cfg.workers)
    timings["shap_s"] = time.perf_counter() - t0
    residual = float(np.max(np.abs(exp.base[None] + exp.values.sum(2) - q_model)))
    dummy_rows = explainer.dummies(x)

    # selection
    imp = importance(exp.values)
    selection = select(imp, features, cfg.selection)
    sel_idx = [features.index(f) for f in selection["selected"]]

    # distillation
    t0 = time.perf_counter()
    drives = np.asarray(ds.steps.column("drive").to_pylist())
    y = ds.steps.column("action").to_numpy().astype(np.int64)
    test = split_by_drive(drives, cfg.forest.test_size, cfg.seed)
    rf = fit_forest(x[~test][:, sel_idx], y[~test], cfg.forest, cfg.seed)
    rf_all = fit_forest(x[~test], y[~test], cfg.forest, cfg.seed)
    names = [actions[c] for c in rf.classes_]
    flat = FlatForest.from_sklearn(rf, [features[i] for i in sel_idx], names)
    pred = np.asarray(rf.classes_)[flat.predict(x[:, sel_idx])]
    pred_all = rf_all.predict(x)
    ol_sel = open_loop(y[test], pred[test], actions)
    ol_all = open_loop(y[test], pred_all[test], actions)
    fidelity: dict[str, Any] = {
        "open_loop": {
            "accuracy": ol_sel["accuracy"],
            "accuracy_all_features": ol_all["accuracy"],
            "selected": ol_sel,
            "all_features": ol_all,
            "train_accuracy": float(np.mean(pred[~test] == y[~test])),
            "test_drives": len(np.unique(drives[test])),
            "train_drives": len(np.unique(drives[~test])),
        },
    }
    save_skops(rf, tmp / "surrogate.skops")
    flat.save_npz(tmp / "surrogate_trees.npz")
    timings["distill_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if cfg.closed_loop_episodes > 0:
        eps = [0]

        def on_episode(n: int) -> None:
            eps[0] += n
            if progress:
                progress("closed loop", eps[0], 2 * cfg.closed_loop_episodes)

        cl = closed_loop(
            tmp / "surrogate_trees.npz",
            model_path,
            sel_idx,
            ds.env_config,
            cfg.closed_loop_episodes,
            cfg.seed,
            cfg.workers,
            progress=on_episode,
        )
        reward = str(ds.env_config.get("reward", "paper"))
        for who in ("surrogate", "dqn"):
            by = cl[who]["mean_return"]
            cl[who]["mean_return_by_reward"] = by
            cl[who]["mean_return"] = by[reward]
        fidelity["closed_loop"] = cl
    timings["closed_loop_s"] = time.perf_counter() - t0

    # artefacts
    t0 = time.perf_counter()
    steps = _steps_table(ds, exp, pred, test, features, actions)
    _write_parquet(steps, tmp / "steps.parquet")
    bg_table = pa.table(
        {**{f: bg.states[:, i] for i, f in enumerate(features)}, "weight": bg.weights}
    )
    _write_parquet(bg_table, tmp / "background.parquet")
    _write_parquet(_importance_table(imp, features, actions, selection), tmp / "importance.parquet")
    _write_parquet(_interactions_table(ds, exp, features, actions), tmp / "interactions.parquet")
    (tmp / "fidelity.json").write_text(json.dumps(fidelity, indent=2, sort_keys=True) + "\n")
    scene = ds.scene.drop_columns(["log_time"]) if ds.scene is not None else None
    if scene is not None:
        _write_parquet(scene, tmp / "scene.parquet")
    timings["write_s"] = time.perf_counter() - t0

    aid = analysis_id(ds.model_sha256, [s.sha256 for s in ds.sources], cfg)
    if cfg.timelines:
        from analyzer.timeline import write_all

        t0 = time.perf_counter()
        write_all(steps, scene, features, actions, tmp / "timelines", aid)
        timings["timelines_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _figures(cfg, tmp, ds, exp, x, rf, flat, sel_idx, imp)
    timings["figures_s"] = time.perf_counter() - t0

    manifest = {
        "analysis_version": ANALYSIS_VERSION,
        "analysis_id": aid,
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
        "env_config": ds.env_config,
        "features": list(features),
        "actions": list(actions),
        "steps": len(x),
        "drives": len(np.unique(drives)),
        "seed": cfg.seed,
        "baseline": {
            "kind": bg.kind,
            "spec": bg.spec,
            "rows": len(bg.states),
            "file": "background.parquet",
            "base_values": dict(zip(actions, exp.base.tolist(), strict=True)),
        },
        "shap": {
            "method": "exact interventional Shapley values by coalition enumeration",
            "max_efficiency_residual": residual,
            "recorded_q_max_abs_diff": q_drift,
            "network_evaluations": int(exp.evaluations),
            "evaluations_without_dummies": int(len(x) * (2 ** len(features) - 1) * len(bg.states)),
            "dummy_share": {f: float(dummy_rows[:, i].mean()) for i, f in enumerate(features)},
            "interactions": "Shapley interaction index, TreeExplainer convention",
        },
        "importance": {
            a: dict(zip(features, imp[k].tolist(), strict=True)) for k, a in enumerate(actions)
        },
        "selection": selection,
        "forest": {
            "type": "sklearn.ensemble.RandomForestClassifier",
            "params": cfg.forest.sklearn_params(cfg.seed),
            "config": asdict(cfg.forest),
            "features": selection["selected"],
            "classes": names,
        },
        "fidelity": fidelity,
        "timings": {k: round(v, 3) for k, v in timings.items()},
        "package_versions": _versions(),
        "artefacts": _artefact_hashes(tmp),
    }
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def analysis_id(model_sha: str, input_shas: list[str], cfg: AnalyzeConfig) -> str:
    """A content id: the same model, inputs and settings give the same id."""
    import hashlib

    key = json.dumps(
        {
            "model": model_sha,
            "inputs": sorted(input_shas),
            "background": cfg.background,
            "seed": cfg.seed,
            "selection": asdict(cfg.selection),
            "forest": asdict(cfg.forest),
            "episodes": cfg.closed_loop_episodes,
            "version": ANALYSIS_VERSION,
        },
        sort_keys=True,
    )
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def _steps_table(
    ds: Any,
    exp: Any,
    pred: np.ndarray,
    test: np.ndarray,
    features: tuple[str, ...],
    actions: tuple[str, ...],
) -> pa.Table:
    s = ds.steps
    cols: dict[str, Any] = {
        "drive": s.column("drive"),
        "step": s.column("step"),
        "t": s.column("t"),
    }
    for f in features:
        cols[f] = s.column(f)
    for a in actions:
        cols[q_field(a)] = s.column(q_field(a))
    act = s.column("action").to_numpy()
    names = np.asarray(actions)
    cols["action"] = pa.array(names[act])
    cols["greedy"] = s.column("greedy")
    cols["reward"] = s.column("reward")
    cols["collision"] = s.column("collision")
    for k, a in enumerate(actions):
        for j, f in enumerate(features):
            cols[shap_column(a, f)] = pa.array(exp.values[:, k, j])
    for k, a in enumerate(actions):
        cols[base_column(a)] = pa.array(np.full(len(act), exp.base[k]))
    cols["surrogate_action"] = pa.array(names[pred])
    cols["surrogate_agrees"] = pa.array(pred == act)
    cols["split"] = pa.array(np.where(test, "test", "train"))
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


def _interactions_table(
    ds: Any, exp: Any, features: tuple[str, ...], actions: tuple[str, ...]
) -> pa.Table:
    """One row per (step, action): the 5x5 interaction matrix as columns ``fi__fj``."""
    n, a = exp.values.shape[:2]
    cols: dict[str, Any] = {
        "drive": pa.array(np.repeat(np.asarray(ds.steps.column("drive").to_pylist()), a)),
        "step": pa.array(np.repeat(ds.steps.column("step").to_numpy(), a)),
        "action": pa.array(np.tile(np.asarray(actions), n)),
    }
    inter = exp.interactions.reshape(n * a, len(features), len(features))
    for i, fi in enumerate(features):
        for j, fj in enumerate(features):
            cols[interaction_column(fi, fj)] = pa.array(inter[:, i, j])
    return pa.table(cols)


def _write_parquet(table: pa.Table, path: Path) -> None:
    import pyarrow.parquet as pq

    pq.write_table(table, path, compression="zstd", write_statistics=True)


def _figures(
    cfg: AnalyzeConfig,
    tmp: Path,
    ds: Any,
    exp: Any,
    x: np.ndarray,
    rf: Any,
    flat: Any,
    sel_idx: list[int],
    imp: np.ndarray,
) -> None:
    from analyzer import figures

    figdir = tmp / "figures"
    figdir.mkdir()
    features, actions = ds.features, ds.actions
    phi = {a: exp.values[:, k, :] for k, a in enumerate(actions)}
    figures.fig4_importance(phi, x, features, figdir / "fig4_importance.png")
    if "Faster" in actions:
        k = actions.index("Faster")
        figures.fig5_dependence(
            exp.values[:, k, :],
            x,
            exp.interactions[:, k],
            features,
            figdir / "fig5_dependence.png",
            action="Faster",
            features=[features[i] for i in sel_idx],
        )
    sel = [features[i] for i in sel_idx]
    instance = {f: float(cfg.instance.get(f, np.median(x[:, features.index(f)]))) for f in sel}
    figures.fig6_tree(
        rf.estimators_[0],
        sel,
        [actions[c] for c in rf.classes_],
        instance,
        figdir / "fig6_tree.png",
    )
    src = _training_figure(ds)
    figures.fig3_training(src, figdir / "fig3_training.png")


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


def _artefact_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file written so far, by path relative to the folder; the service
    refuses to start if one does not match."""
    from recorder.qnet import sha256_file

    return {
        p.relative_to(folder).as_posix(): sha256_file(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _versions() -> dict[str, str]:
    from recorder.record import package_versions

    out = package_versions()
    from importlib.metadata import PackageNotFoundError, version

    for pkg in ("shap", "scikit-learn", "pyarrow", "rerun-sdk", "skops"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


__all__ = ["AnalyzeConfig", "analyze", "base_column", "interaction_column", "shap_column"]

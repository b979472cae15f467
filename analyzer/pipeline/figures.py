"""The figures stage: every figure of the analysis, in one place, from what the earlier
stages kept (the SHAP sample, the selection, the forest, the faithfulness curves, the
global outcome Shapley values); the paper's Fig. 3-6, Fig. 7, the VIPER tree and Fig. 8."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from analyzer import artefacts as art
from analyzer import figures, tree_figure
from analyzer.forest import load_tree_skops
from analyzer.ingest import Dataset
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.faithfulness import Faithfulness
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.outcome_importance import OutcomeImportance
from analyzer.pipeline.selection import Selected
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from analyzer.rules import threshold_units
from infra.jsontypes import JsonObject
from recorder.qnet import sha256_file


@dataclass(frozen=True)
class Figures:
    section: JsonObject = field(default_factory=dict)


def explained_action(actions: tuple[str, ...], chosen: np.ndarray) -> str:
    """The action whose Q Fig. 5 explains: ``Faster`` as in the paper where there is one
    (any case), else the action the DQN chose most often."""
    for a in actions:
        if a.lower() == "faster":
            return a
    counts = np.bincount(chosen, minlength=len(actions))
    return actions[int(np.argmax(counts))]


@stage("figures")
def run(
    run: Run,
    data: Ingested,
    shap: Shap,
    sel: Selected,
    forest: Distilled,
    faith: Faithfulness,
    importance: OutcomeImportance | None = None,
) -> Figures:
    """Every figure of the analysis, drawn here and nowhere else."""
    tmp = run.folder
    figdir = tmp / art.FIGURES
    figdir.mkdir(exist_ok=True)
    if faith.steps:
        figures.fig7_faithfulness(
            faith.curves,
            figdir / "fig7_faithfulness.png",
            f"mean over {faith.steps} steps of {faith.of}",
        )
    features, actions = data.features, data.actions
    x = data.x[shap.sample]  # the steps the figures draw (all, up to FIGURE_STEPS)
    phi = {a: shap.values[:, k, :] for k, a in enumerate(actions)}
    figures.fig4_importance(phi, x, features, figdir / "fig4_importance.png")
    if shap.group_values is not None:
        groups = {a: shap.group_values[:, k, :] for k, a in enumerate(actions)}
        figures.fig4_groups(groups, list(shap.groups), figdir / "fig4_groups.png")
    chosen = data.ds.steps.column("action").to_numpy().astype(np.int64)
    action = explained_action(actions, chosen)
    k = actions.index(action)
    ranked = sorted(sel.features, key=lambda f: -sel.importance[k, features.index(f)])
    figures.fig5_dependence(
        shap.values[:, k, :],
        x,
        shap.interactions[:, k] if shap.interactions is not None else None,
        features,
        figdir / "fig5_dependence.png",
        action=action,
        features=[f for f in sel.features if f in set(ranked[: figures.FIG5_PANELS])],
    )
    example = data.example_state
    units, normalised = threshold_units(data.spec.features)
    tree_figure.fig6_tree(
        forest.rf.estimators_[0],
        sel.features,
        [actions[c] for c in forest.rf.classes_],
        {f: example[f] for f in sel.features},
        figdir / "fig6_tree.png",
        units=units,
        normalised=normalised,
    )
    if tmp.joinpath(art.SURROGATE_VIPER).is_file():
        vtree = load_tree_skops(tmp / art.SURROGATE_VIPER)
        tree_figure.fig6_tree(
            vtree,
            sel.features,
            [actions[c] for c in vtree.classes_],
            {f: example[f] for f in sel.features},
            figdir / "fig6_viper.png",
            title="Fig. 6b: the VIPER tree, which decides alone",
            units=units,
            normalised=normalised,
        )
    figures.fig3_training(_training_figure(data.ds), figdir / "fig3_training.png")
    if importance is not None:
        figures.fig8_outcome_importance(
            importance.players,
            {k: (g.values, total_se(g.se, g.episode_se)) for k, g in importance.games.items()},
            figdir / "fig8_outcome_importance.png",
            f"{importance.episodes} held-out episodes a coalition, "
            f"{importance.games['return'].method}; error bars: 1 SE (episodes and sampling)",
        )
    return Figures()


def total_se(se: np.ndarray, episode_se: np.ndarray) -> np.ndarray:
    """Fig. 8's error bars: the sampling and the episodes' standard errors in quadrature
    (an episode SE that is not a number, with one episode, counts as 0)."""
    return np.asarray(np.hypot(se, np.nan_to_num(episode_se, nan=0.0)), dtype=np.float64)


def _training_figure(ds: Dataset) -> Path | None:
    """Fig. 3 beside the model, if the model file that was recorded is still where it was."""
    name = ds.sources[0].metadata.get("model_name", "")
    for folder in (Path("data/models"), Path(__file__).resolve().parents[2] / "data" / "models"):
        png = folder / Path(name).with_suffix(".png").name
        zip_ = folder / name
        if png.is_file() and zip_.is_file() and sha256_file(zip_) == ds.model_sha256:
            return png
    return None

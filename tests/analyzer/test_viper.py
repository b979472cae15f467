"""VIPER: Q-DAgger's labels and weights, the saved tree, and its report in an analysis."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from analyzer import viper as vp
from analyzer.artefacts import AnalysisFolder
from analyzer.forest import load_tree_skops
from recorder.qnet import load_qnet

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"
FEATURES = ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
ACTIONS = ("Slower", "Idle", "Faster")


def test_q_weight_is_the_spread_of_q() -> None:
    q = np.array([[1.0, 3.0, 2.0], [0.5, 0.5, 0.5]])
    assert vp.q_weight(q).tolist() == [2.0, 0.0]


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="--viper-iterations must be >= 1"):
        vp.ViperConfig(iterations=0)
    with pytest.raises(ValueError, match="--viper-depth must be >= 1"):
        vp.ViperConfig(max_depth=0)


def test_dagger_labels_with_the_dqn_and_keeps_the_best_tree() -> None:
    model = load_qnet(MODEL)
    cfg = vp.ViperConfig(iterations=3, rollouts=2, eval_episodes=2, max_depth=4)
    cols = [0, 1, 3]
    sel = [FEATURES[c] for c in cols]
    tree, info = vp.extract(
        model.qnet, "car-following-v0", model.meta["env_config"], cols, sel, ACTIONS, cfg, 0
    )
    assert tree.get_depth() <= 4 and list(tree.feature_names_in_) == sel
    its = info["iterations"]
    assert [h["rolled_out"] for h in its] == ["DQN", "tree 1", "tree 2"]
    assert all(b["dataset"] == a["dataset"] + b["states_added"] for a, b in itertools.pairwise(its))
    best = max(range(3), key=lambda i: its[i]["held_out_mean_return"])
    assert info["chosen_iteration"] == best + 1
    # the same seed gives the same tree
    again, _ = vp.extract(
        model.qnet, "car-following-v0", model.meta["env_config"], cols, sel, ACTIONS, cfg, 0
    )
    assert (again.tree_.threshold == tree.tree_.threshold).all()


def test_the_tree_a_flat_forest_and_sklearn_agree() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 30, (400, 3))
    y = (x[:, 0] > 10).astype(int) + (x[:, 1] > 20)
    tree = vp.fit_tree(x, y, rng.uniform(0.1, 1, 400), ["a", "b", "c"], 4, 0)
    flat = vp.flatten(tree, ["a", "b", "c"], ACTIONS)
    ours = np.asarray(flat.classes)[flat.predict(x)]
    import pandas as pd

    theirs = tree.predict(pd.DataFrame(x.astype(np.float32), columns=["a", "b", "c"]))
    assert (ours == theirs).all()


def test_every_closed_loop_analysis_has_a_viper_tree(analysis_dir: Path) -> None:
    folder = AnalysisFolder(analysis_dir)
    fid = folder.read_fidelity()
    v = fid["viper"]
    assert v["depth"] <= 6 and v["leaves"] >= 2 and len(v["iterations"]) == 2
    for who in ("viper", "plain_tree", "dqn", "forest"):
        run = v["closed_loop"][who]
        assert {"collision_rate", "mean_return", "agreement"} <= set(run)
    assert v["closed_loop"]["dqn"] == fid["closed_loop"]["dqn"]
    assert 0.0 <= v["open_loop"]["accuracy"] <= 1.0
    assert set(v["goal"]) >= {"met", "depth_at_most_6", "collision_rate_within_1_point"}
    tree = load_tree_skops(analysis_dir / "surrogate_viper.skops")
    assert list(tree.feature_names_in_) == list(folder.manifest.selected)
    flat = folder.read_viper()
    steps = folder.read_steps()
    xs = folder.states(steps)[
        :, [folder.manifest.features.index(f) for f in tree.feature_names_in_]
    ]
    import pandas as pd

    frame = pd.DataFrame(xs.astype(np.float32), columns=list(tree.feature_names_in_))
    assert (np.asarray(flat.classes)[flat.predict(xs)] == tree.predict(frame)).all()
    assert (analysis_dir / "figures" / "fig6_viper.png").is_file()
    m = json.loads((analysis_dir / "manifest.json").read_text())
    assert (
        "surrogate_viper.skops" in m["artefacts"] and m["fidelity"]["viper"]["depth"] == v["depth"]
    )


def test_explain_gives_the_viper_rule_that_decides(analysis_dir: Path) -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(analysis=analysis_dir, compute="inline"))
    folder = AnalysisFolder(analysis_dir)
    with TestClient(app) as client:
        r = client.post("/explain", json={"state": folder.manifest.example})
        assert r.status_code == 200, r.text
        viper = r.json()["surrogate"]["viper"]
    flat = folder.read_viper()
    sel = [folder.manifest.features.index(f) for f in folder.manifest.selected]
    x = np.array([folder.manifest.example[f] for f in folder.manifest.features])[sel]
    expect = folder.manifest.actions[int(np.asarray(flat.classes)[flat.leaf_class(x)])]
    assert viper["action"] == expect and viper["rule"] and viper["text"].startswith(expect)
    for s in viper["rule"]:
        v = x[list(folder.manifest.selected).index(s["feature"])]
        assert (np.float32(v) <= s["threshold"]) == (s["op"] == "<=")

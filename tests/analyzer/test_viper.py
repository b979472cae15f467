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
    tree, info, final = vp.extract(
        model.qnet, "car-following-v0", model.meta["env_config"], cols, sel, ACTIONS, cfg, 0
    )
    assert tree.get_depth() <= 4 and list(tree.feature_names_in_) == sel
    its = info["iterations"]
    assert [h["rolled_out"] for h in its] == ["DQN", "tree 1", "tree 2"]
    assert all(b["dataset"] == a["dataset"] + b["states_added"] for a, b in itertools.pairwise(its))
    # the final aggregated dataset D, for the depth sweep: every state gathered, labelled
    # with the DQN's action, weighted by the spread of its Q
    assert final.x.shape == (its[-1]["dataset"], 3) and len(final.y) == len(final.w)
    assert set(np.unique(final.y)) <= {0, 1, 2} and (final.w >= 0).all()
    best = max(range(3), key=lambda i: its[i]["held_out_mean_return"])
    assert info["chosen_iteration"] == best + 1
    # the same seed gives the same tree
    again, _, _ = vp.extract(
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
    assert v["depth"] <= v["saved"]["depth"] and v["leaves"] >= 2 and len(v["iterations"]) == 2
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
    with TestClient(app, base_url="http://127.0.0.1") as client:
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


# -- depth by outcome -----------------------------------------------------------------------

DQN = {"collision_rate": 0.09, "mean_return": 2.38}


def row(depth: int, collisions: float, mean_return: float) -> dict:
    drive = {"collision_rate": collisions, "mean_return": mean_return}
    return {"depth": depth, **drive, "within_goal": vp.within_goal(drive, DQN)}


def test_within_the_goal_is_one_point_of_collisions_and_two_percent_of_return() -> None:
    assert vp.within_goal({"collision_rate": 0.10, "mean_return": 2.38}, DQN)  # 1 point
    assert vp.within_goal({"collision_rate": 0.08, "mean_return": 2.38 * 0.981}, DQN)  # 2%
    assert not vp.within_goal({"collision_rate": 0.11, "mean_return": 2.38}, DQN)
    assert not vp.within_goal({"collision_rate": 0.09, "mean_return": 2.38 * 0.97}, DQN)
    # crashing much less than the DQN is not driving like it either
    assert not vp.within_goal({"collision_rate": 0.03, "mean_return": 2.38}, DQN)
    assert not vp.within_goal({"collision_rate": None, "mean_return": 2.38}, DQN)


def test_the_smallest_depth_within_the_goal_is_chosen_or_none() -> None:
    """The paper model's figures: depth 6 crashes in 31% and depth 8 in 15% of episodes
    against the DQN's 9%; in this made-up table depth 9 is the first within the goal."""
    table = [
        row(2, 0.46, 1.50),
        row(6, 0.31, 1.93),
        row(8, 0.15, 2.20),
        row(12, 0.09, 2.38),
        row(10, 0.10, 2.35),
        row(9, 0.085, 2.37),
        row(11, 0.30, 2.38),  # within on return only
    ]
    assert [r["within_goal"] for r in table] == [False, False, False, True, True, True, False]
    assert vp.choose_depth(table) == 9
    assert vp.choose_depth([r for r in table if r["depth"] != 9]) == 10
    assert vp.choose_depth([r for r in table if not r["within_goal"]]) is None
    assert vp.choose_depth([]) is None


def test_a_cap_past_the_depth_a_tree_grows_to_gives_the_same_tree() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 30, (300, 2))
    y = (x[:, 0] > 10).astype(int) + (x[:, 1] > 20)
    w = rng.uniform(0.1, 1, 300)
    deep = vp.fit_tree(x, y, w, ["a", "b"], 30, 0)
    assert deep.get_depth() < 30
    assert vp.same_tree(deep, vp.fit_tree(x, y, w, ["a", "b"], deep.get_depth(), 0))
    assert vp.same_tree(deep, vp.fit_tree(x, y, w, ["a", "b"], 40, 0))
    assert not vp.same_tree(deep, vp.fit_tree(x, y, w, ["a", "b"], 2, 0))
    assert not vp.same_tree(deep, vp.fit_tree(x, y, None, ["a", "b"], 30, 0))


def test_the_depth_sweep_of_an_analysis(analysis_dir: Path) -> None:
    """One tree per depth 2..12 on Q-DAgger's final dataset, each driven on the analysis'
    episodes; the choice follows the rule, and the saved tree is the chosen one (or
    Q-DAgger's when none is within the goal), with its figures the table's."""
    folder = AnalysisFolder(analysis_dir)
    v = folder.read_fidelity()["viper"]
    sweep = v["depth_sweep"]
    table = sweep["table"]
    assert [r["depth"] for r in table] == list(range(2, 13)) == list(vp.SWEEP_DEPTHS)
    dqn = v["closed_loop"]["dqn"]
    assert sweep["dqn"] == {k: dqn[k] for k in ("collision_rate", "mean_return")}
    for r in table:
        assert r["tree_depth"] <= r["depth"] and r["leaves"] >= 1
        assert r["within_goal"] == vp.within_goal(r, dqn)
        if r["same_tree_as_depth"] is not None:  # driven once: the same figures
            same = table[r["same_tree_as_depth"] - 2]
            assert same["same_tree_as_depth"] is None and same["depth"] < r["depth"]
            assert {k: same[k] for k in ("collision_rate", "leaves", "tree_depth")} == {
                k: r[k] for k in ("collision_rate", "leaves", "tree_depth")
            }
    assert sweep["trees_driven"] == sum(r["same_tree_as_depth"] is None for r in table)
    chosen = vp.choose_depth(table)
    assert sweep["chosen_depth"] == chosen
    tree = load_tree_skops(analysis_dir / "surrogate_viper.skops")
    assert tree.get_depth() == v["depth"]
    if chosen is not None:
        mine = table[chosen - 2]
        assert v["saved"]["tree"] == "depth_sweep" and v["saved"]["depth"] == chosen
        assert (tree.get_depth(), tree.get_n_leaves()) == (mine["tree_depth"], mine["leaves"])
        got = v["closed_loop"]["viper"]
        assert (got["collision_rate"], got["mean_return"]) == (
            mine["collision_rate"],
            mine["mean_return"],
        )
    else:
        assert v["saved"]["tree"] == "q_dagger" and tree.get_depth() <= 6
    assert v["plain_tree"]["depth"] <= v["saved"]["depth"]
    m = json.loads((analysis_dir / "manifest.json").read_text())
    assert m["timings"]["viper_depth_sweep_s"] > 0


@pytest.mark.slow  # an analysis with closed-loop episodes and a VIPER
def test_the_depth_sweep_can_be_skipped(tmp_path: Path, tiny_recording: Path) -> None:
    """``--no-viper-depth-sweep``: Q-DAgger's tree is kept, no sweep tree is driven, and
    the setting is in the analysis id (the sweep can change the saved tree)."""
    import dataclasses

    from analyzer.pipeline import AnalyzeConfig, analyze
    from tests.conftest import SMALL_VIPER

    cfg = AnalyzeConfig(
        inputs=(tiny_recording,),
        out=tmp_path / "a",
        background="20",
        closed_loop_episodes=2,
        timelines="none",
        outcomes="none",
        viper=dataclasses.replace(SMALL_VIPER, depth_sweep=False),
    )
    v = AnalysisFolder(analyze(cfg)).read_fidelity()["viper"]
    assert v["depth_sweep"]["table"] == [] and v["depth_sweep"]["trees_driven"] == 0
    assert v["saved"]["tree"] == "q_dagger" and "not swept" in v["depth_sweep"]["choice"]
    on = dataclasses.replace(cfg, viper=SMALL_VIPER)
    assert cfg.id_settings() != on.id_settings()
    assert "--no-viper-depth-sweep" in cfg.flags()


# -- speed (issue 37): the same bits, fewer env steps ----------------------------------------


def _small_dataset() -> tuple:
    """The paper model, and Q-DAgger's final dataset of a short run on three features."""
    model = load_qnet(MODEL)
    cfg = vp.ViperConfig(iterations=2, rollouts=2, eval_episodes=1, max_depth=3)
    cols = [0, 1, 3]
    sel = [FEATURES[c] for c in cols]
    _, _, final = vp.extract(
        model.qnet, "car-following-v0", model.meta["env_config"], cols, sel, ACTIONS, cfg, 0
    )
    return model, cols, sel, final


def test_trees_driving_together_get_what_each_gets_alone() -> None:
    """Each tree's episodes from :func:`drive_together` equal, field for field and to the
    bit, those of :func:`recorder.evaluate.run_episodes` with the tree alone; and the trees
    did part on the way (else nothing would be tested)."""
    from functools import partial

    from analyzer.distill import ForestPolicy
    from recorder.evaluate import run_episodes
    from recorder.policies import env_action_names
    from recorder.scenario import make_env

    model, cols, sel, final = _small_dataset()
    flats = [
        vp.flatten(vp.fit_tree(final.x, final.y, final.w, sel, d, 0), sel, ACTIONS)
        for d in (1, 2, 4, 8)
    ]
    seeds = [11, 12, 13]
    config = model.meta["env_config"]
    env = make_env("car-following-v0", config)
    together = vp.drive_together(env, flats, model.qnet, cols, seeds, env_action_names(env))
    env.close()
    for i, flat in enumerate(flats):
        npz = ROOT / ".pytest_cache" / f"viper_together_{i}.npz"
        npz.parent.mkdir(exist_ok=True)
        flat.save_npz(npz)
        alone = run_episodes(
            partial(ForestPolicy, str(npz), str(MODEL), tuple(cols)), seeds, config
        )
        npz.unlink()
        assert together[i] == alone, i
    firsts = {tuple(e.actions[:1]) for per in together for e in per}
    paths = {tuple(e.actions) for per in together for e in per}
    assert len(paths) > len(seeds) and any(
        a.actions[0] == b.actions[0] and a.actions != b.actions
        for j in range(len(seeds))
        for a, b in itertools.combinations([per[j] for per in together], 2)
    ), (firsts, paths)


def test_dagger_gives_the_same_tree_however_its_episodes_are_spread() -> None:
    """A visit that drives every episode in a fresh env of its own (as a pool's jobs do)
    gives Q-DAgger's tree, account and dataset of the visit in one env."""
    from recorder.scenario import make_env

    model = load_qnet(MODEL)
    config = model.meta["env_config"]
    cfg = vp.ViperConfig(iterations=3, rollouts=2, eval_episodes=2, max_depth=4)
    cols = [0, 1, 3]
    sel = [FEATURES[c] for c in cols]
    asked: list[list[int]] = []

    def spread(flat, groups):  # type: ignore[no-untyped-def]
        asked.append([len(g) for g in groups])
        return [
            vp.joined(
                [
                    vp.visit_episodes(
                        make_env("car-following-v0", config),
                        vp.driver(flat, model.qnet, cols),
                        [s],
                    )
                    for s in g
                ]
            )
            for g in groups
        ]

    args = (model.qnet, "car-following-v0", config, cols, sel, ACTIONS, cfg, 0)
    here, info, final = vp.extract(*args)
    there, info2, final2 = vp.extract(*args, visit=spread)
    assert vp.same_tree(here, there) and info == info2
    assert all((a == b).all() for a, b in zip(final, final2, strict=True))
    # the DQN's rollouts; then each tree's held-out episodes with the next rollouts
    assert asked == [[2], [2, 2], [2, 2], [2]]


@pytest.mark.slow  # an analysis up to the closed loop, then VIPER twice
def test_the_stage_gives_the_same_bits_together_and_apart(
    tmp_path: Path, tiny_recording: Path
) -> None:
    """The VIPER stage as it drives now (the sweep's trees together, Q-DAgger's episodes
    spread) and as it drove before (:data:`APART`) writes the same ``viper`` section and
    the same tree files."""
    from analyzer import artefacts as art
    from analyzer.pipeline import AnalyzeConfig, closed_loop, distill, ingest, selection, shap
    from analyzer.pipeline import viper as stage
    from analyzer.pipeline.stage import Run
    from tests.conftest import SMALL_VIPER

    cfg = AnalyzeConfig(
        inputs=(tiny_recording,),
        out=tmp_path / "a",
        background="10",
        closed_loop_episodes=6,
        viper=SMALL_VIPER,
    )
    first = Run(cfg, tmp_path / "first")
    first.folder.mkdir()
    data = ingest.run(first)
    chosen = selection.run(first, data, shap.run(first, data))
    forest = distill.run(first, data, chosen)
    driven = closed_loop.run(first, data, chosen, forest)
    got = []
    for name, engine in (("apart", stage.APART), ("together", stage.Engine())):
        run = Run(cfg, tmp_path / name)
        run.folder.mkdir()
        result = stage.run(run, data, chosen, forest, driven, engine)
        assert result is not None and run.timings["viper_depth_sweep_s"] > 0
        files = [(run.folder / f).read_bytes() for f in (art.SURROGATE_VIPER_TREE,)]
        got.append((json.dumps(result.summary, sort_keys=True), files))
    assert got[0] == got[1]
    assert json.loads(got[0][0])["depth_sweep"]["trees_driven"] >= 2

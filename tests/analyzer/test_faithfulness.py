"""Faithfulness metrics against hand-worked cases (a linear Q, where every curve has a
closed form), and in a whole analysis."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from analyzer import faithfulness as fm

M, A, B = 5, 3, 7


@pytest.fixture(scope="module")
def linear():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(A, M))
    c = rng.normal(size=A)
    bg = rng.normal(size=(B, M))
    weights = rng.uniform(0.5, 2.0, B)
    x = rng.normal(size=M) * 3

    def q(s: np.ndarray) -> np.ndarray:
        return s @ w.T + c

    zbar = (weights / weights.sum()) @ bg
    phi = w * (x - zbar)[None, :]  # exact interventional SHAP of a linear Q
    return q, w, c, bg, weights, x, zbar, phi


def test_order_breaks_ties_by_feature_order() -> None:
    assert fm.order_by(np.array([0.0, 2.0, 0.0, 2.0, 1.0])).tolist() == [1, 3, 4, 0, 2]


def test_coalition_values_are_the_weighted_background_average(linear) -> None:
    q, w, c, bg, weights, x, zbar, _ = linear
    masks = np.array([[1, 0, 1, 0, 0], [0] * M, [1] * M], dtype=bool)
    v = fm.coalition_values(q, x, masks, bg, weights)
    for k, s in enumerate(masks):
        expect = c + w @ np.where(s, x, zbar)  # linear: the average moves inside
        np.testing.assert_allclose(v[k], expect, atol=1e-12)
    np.testing.assert_allclose(v[2], q(x[None])[0], atol=1e-12)  # v(all) = Q(x)


def test_deletion_and_insertion_aopc_closed_form(linear) -> None:
    """For a linear Q, D_0 - D_k = I_k - I_0 = the sum of the first k phi in the order,
    so both AOPCs are the mean over k = 0..M of those partial sums."""
    q, w, c, bg, weights, x, zbar, phi = linear
    cfg = fm.FaithfulnessConfig(draws=4)
    for a in range(A):
        order = fm.order_by(np.abs(phi[a]))
        rev = order[::-1].copy()
        r = fm.step_faithfulness(
            q,
            x,
            phi[a],
            a,
            {"shap": order, "rev": rev},
            bg,
            weights,
            np.ones(M),
            cfg,
            np.random.default_rng(0),
        )
        for name, o in (("shap", order), ("rev", rev)):
            partial = np.concatenate([[0.0], np.cumsum(phi[a][o])])
            assert r.aopc("deletion", name) == pytest.approx(partial.mean(), abs=1e-12)
            assert r.aopc("insertion", name) == pytest.approx(partial.mean(), abs=1e-12)
            np.testing.assert_allclose(r.deletion[name][-1], c[a] + w[a] @ zbar, atol=1e-12)


def test_random_orders_are_averaged(linear) -> None:
    q, _w, _c, bg, weights, x, _zbar, phi = linear
    orders = [np.array([0, 1, 2, 3, 4]), np.array([4, 3, 2, 1, 0])]
    r = fm.step_faithfulness(
        q,
        x,
        phi[0],
        0,
        {"random": orders},
        bg,
        weights,
        np.ones(M),
        fm.FaithfulnessConfig(draws=2),
        np.random.default_rng(0),
    )
    alone = [
        fm.step_faithfulness(
            q,
            x,
            phi[0],
            0,
            {"o": o},
            bg,
            weights,
            np.ones(M),
            fm.FaithfulnessConfig(draws=2),
            np.random.default_rng(0),
        ).deletion["o"]
        for o in orders
    ]
    np.testing.assert_allclose(r.deletion["random"], np.mean(alone, axis=0), atol=1e-12)


def test_aim_aum_pgi_pgu_by_hand(linear) -> None:
    q, w, c, bg, weights, x, zbar, phi = linear
    a = int(np.argmax(q(x[None])[0]))
    cfg = fm.FaithfulnessConfig(draws=6, noise=0.1, top_k=3)
    std = np.array([1.0, 2.0, 0.5, 3.0, 1.5])
    r = fm.step_faithfulness(
        q,
        x,
        phi[a],
        a,
        {"shap": fm.order_by(np.abs(phi[a]))},
        bg,
        weights,
        std,
        cfg,
        np.random.default_rng(9),
    )
    k = min(3, M // 2)  # 2
    top = fm.order_by(np.abs(phi[a]))[:k]
    bottom = fm.order_by(np.abs(phi[a]))[M - k :]
    without_top = c + w @ np.where(np.isin(np.arange(M), top), zbar, x)
    without_bottom = c + w @ np.where(np.isin(np.arange(M), bottom), zbar, x)
    assert r.aim == (int(np.argmax(without_top)) == a)
    assert r.aum == (int(np.argmax(without_bottom)) == a)
    rng = np.random.default_rng(9)  # the same draws, in the same order: top k, then the rest
    in_top = np.isin(np.arange(M), top)
    for got, mask in ((r.pgi, in_top), (r.pgu, ~in_top)):
        eps = rng.standard_normal((6, M)) * (0.1 * std)[None, :] * mask[None, :]
        assert got == pytest.approx(np.mean(np.abs(eps @ w[a])), abs=1e-12)


def test_mean_se() -> None:
    s = fm.mean_se(np.array([1.0, 2.0, 3.0, 4.0]))
    assert s["mean"] == 2.5 and s["n"] == 4
    assert s["se"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)


def test_every_analysis_measures_its_faithfulness(analysis_dir: Path) -> None:
    table = pq.read_table(analysis_dir / "faithfulness.parquet").to_pandas()
    summary = json.loads((analysis_dir / "faithfulness.json").read_text())
    assert list(table.columns[:3]) == ["drive", "step", "action"]
    for o in fm.ORDERS:
        assert {f"deletion_aopc_{o}", f"insertion_aopc_{o}"} <= set(table.columns)
    assert len(table) == summary["steps_evaluated"] == 500 and summary["sampled"]
    assert summary["steps_total"] > 500 and "seeded sample" in summary["selection"]
    means = summary["means"]
    # SHAP's order removes the value faster than random orders (a real property, not a given)
    assert means["deletion_aopc_shap"]["mean"] > means["deletion_aopc_random"]["mean"]
    assert means["insertion_aopc_shap"]["mean"] > means["insertion_aopc_random"]["mean"]
    assert means["aum"]["mean"] >= means["aim"]["mean"]
    assert (analysis_dir / "figures" / "fig7_faithfulness.png").stat().st_size > 10_000
    m = json.loads((analysis_dir / "manifest.json").read_text())
    assert m["faithfulness"]["steps_evaluated"] == 500
    assert "faithfulness.parquet" in m["artefacts"]

"""Issue #37's estimator rows of bench/shap_speed.py: the default sampled estimator
(``row-permutation``, analyzer.row_sampling) against the baseline it replaced
(``permutation``, analyzer.sampling) and against shap's PermutationExplainer and
KernelExplainer, all in one run on the same states and backgrounds.

Three games: the 25-feature quickstart network on its own recorded states (truth: the
baseline at 256 rounds on another seed, its own variance subtracted from every MSE); a
14-feature network on the same states' first two Kinematics rows, whose exact values are
the truth (float64 enumeration); and a 70-feature network on normal inputs (truth: 128
rounds, variance subtracted).

Two comparisons per game:

- **equal rounds** (16 each, no stopping): MSE x evaluations and MSE x seconds, baseline
  over new: what the new estimator gains per network evaluation (each row's own dummies
  skipped; the walks are the same, so the MSE a round is too);
- **the default stopping rule** (a state stops once its largest SE is 1% of the range of
  Q, each estimator from its own least rounds): evaluations and seconds, baseline over new,
  with each one's MSE and the share of values within 2 and 3 SE of the truth. The new
  estimator's SE is trusted after 2 rounds with 100 background rows; the baseline's needs
  16, so at a target this loose it spends 8x the rows for an error nobody asked for.

Against shap (quickstart network): the smallest ``max_evals`` (PermutationExplainer) and
``nsamples`` (KernelExplainer) whose MSE is at most the new estimator's at the default
stopping rule, and their time over ours.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from common.figures import Figures, Row, num

GAMES = ("quickstart25", "mlp14", "mlp70")
KERNEL_STATES = 5
"""States shap.KernelExplainer explains (its seconds scaled to all of them): at 25
features and 100 background rows one state takes seconds."""
GOALS: dict[str, dict[str, str | float]] = {
    "estimator_evals_ratio_equal_error_quickstart25": {
        "op": ">=",
        "value": 5,
        "on": "ratio",
        "what": "25 features: MSE x evaluations, permutation over row-permutation at equal "
        "rounds (issue 37)",
    },
    "estimator_seconds_ratio_equal_error_quickstart25": {
        "op": ">=",
        "value": 4,
        "on": "ratio",
        "what": "25 features: MSE x seconds, permutation over row-permutation (issue 37)",
    },
    "estimator_vs_shap_permutation": {
        "op": ">=",
        "value": 30,
        "on": "ratio",
        "what": "25 features: shap.PermutationExplainer's time over ours at the same MSE "
        "(issue 37)",
    },
}


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _timed(fn: Callable[[], Any], repeat: int = 2) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _games(x25: np.ndarray, bg25: np.ndarray, qnet: Any) -> dict[str, dict[str, Any]]:
    """Each game's layers, states, background and truth (with the truth's own variance)."""
    import torch

    from analyzer.sampling import PermutationSampler
    from analyzer.shapley import MLPShapley

    def net(sizes: tuple[int, ...], seed: int) -> list[torch.nn.Linear]:
        torch.manual_seed(seed)
        layers = [torch.nn.Linear(a, b) for a, b in itertools.pairwise(sizes)]
        for layer in layers:
            layer.weight.data *= 3.0  # clearly non-additive
        return layers

    def sampled_truth(layers: list[Any], x: np.ndarray, bg: np.ndarray, rounds: int) -> tuple:
        ref = PermutationSampler(layers, bg, tolerance=0.0, max_rounds=rounds, seed=99)
        s = ref.explain(x, workers=2)
        return s.values, float(np.mean(s.se**2))

    games: dict[str, dict[str, Any]] = {}
    truth, var = sampled_truth(qnet.linears(), x25, bg25, 256)
    games["quickstart25"] = {
        "layers": qnet.linears(),
        "x": x25,
        "bg": bg25,
        "truth": truth,
        "truth_var": var,
    }
    l14 = net((14, 64, 64, 5), 4)
    x14, bg14 = x25[:, :14], bg25[:, :14]
    exact = MLPShapley(l14, bg14.astype(np.float32).astype(np.float64), dtype=np.float64)
    games["mlp14"] = {
        "layers": l14,
        "x": x14,
        "bg": bg14,
        "truth": exact.explain(x14.astype(np.float32).astype(np.float64), workers=2).values,
        "truth_var": 0.0,
    }
    rng = np.random.default_rng(7)
    l70 = net((70, 64, 64, 5), 5)
    x70, bg70 = rng.normal(size=(len(x25), 70)), rng.normal(size=(len(bg25), 70))
    truth, var = sampled_truth(l70, x70, bg70, 128)
    games["mlp70"] = {"layers": l70, "x": x70, "bg": bg70, "truth": truth, "truth_var": var}
    return games


def _run(cls: Any, game: dict[str, Any], **kw: Any) -> dict[str, float]:
    sampler = cls(game["layers"], game["bg"], **kw)
    seconds, s = _timed(lambda: sampler.explain(game["x"], workers=2))
    err = s.values - game["truth"]
    ok = s.se > 0
    z = np.abs(err[ok]) / s.se[ok]
    return {
        "mse": max(float(np.mean(err**2)) - game["truth_var"], 1e-30),
        "evaluations": int(s.evaluations),
        "seconds": seconds,
        "rounds": float(s.rounds.mean()),
        "within_2se": float(np.mean(z <= 2)),
        "within_3se": float(np.mean(z <= 3)),
    }


def _shap_at(target_mse: float, game: dict[str, Any], qnet: Any) -> dict[str, Any]:
    """The cheapest shap permutation and kernel runs whose MSE is at most ``target_mse``."""
    import shap

    from common.torch_net import torch_forward

    f = torch_forward(qnet)
    x, bg, truth = game["x"], game["bg"], game["truth"]
    m = x.shape[1]

    def mse(values: np.ndarray) -> float:
        return max(float(np.mean((values - truth) ** 2)) - game["truth_var"], 1e-30)

    out: dict[str, Any] = {}
    masker = shap.maskers.Independent(bg, max_samples=len(bg))
    evals = 2 * m + 2
    while True:
        explainer = shap.explainers.Permutation(f, masker, seed=0)
        t, res = _timed(lambda e=evals, ex=explainer: ex(x, max_evals=e, silent=True), 1)
        err = mse(np.transpose(res.values, (0, 2, 1)))
        out["shap_permutation"] = {"max_evals": evals, "seconds": t, "mse": err}
        _say(f"  shap permutation max_evals {evals}: mse {err:.2e} (target {target_mse:.2e})")
        if err <= target_mse or evals > 2 * m * 2048:
            break
        evals = int(evals * 1.3) + 1
    # KernelExplainer at its best: no l1 feature selection (which biases it, and made its
    # error stop falling), on the first KERNEL_STATES states, its time scaled to all
    kernel = shap.KernelExplainer(f, bg)
    xk = x[:KERNEL_STATES]
    nsamples = 2 * m + 2048
    while True:
        t, res = _timed(
            lambda k=nsamples: kernel.shap_values(xk, nsamples=k, silent=True, l1_reg=False), 1
        )
        values = np.asarray(res)
        values = np.transpose(values, (0, 2, 1)) if values.shape[1] == m else values
        err = max(float(np.mean((values - truth[: len(xk)]) ** 2)) - game["truth_var"], 1e-30)
        seconds = t * len(x) / len(xk)
        out["shap_kernel"] = {"nsamples": nsamples, "seconds": seconds, "mse": err}
        _say(f"  shap kernel nsamples {nsamples}: mse {err:.2e} in {t:.1f} s")
        if err <= target_mse or nsamples >= 2**15:
            break
        nsamples *= 2
    return out


def estimator_figures(x25: np.ndarray, bg25: np.ndarray, qnet: Any) -> dict[str, Any]:
    """The figures of every game and comparison, flat, for the JSON line."""
    from analyzer.row_sampling import RowPermutationSampler
    from analyzer.sampling import PermutationSampler

    figures: dict[str, Any] = {}
    games = _games(x25, bg25, qnet)
    _say("estimators: truths made")
    for name, game in games.items():
        probe = PermutationSampler(game["layers"], game["bg"], max_rounds=2, min_rounds=2)
        q_range = float(np.ptp(probe.explain(game["x"], workers=2).output))
        for label, kw in (
            ("equal", {"tolerance": 0.0, "max_rounds": 16, "min_rounds": 16}),
            ("default", {"tolerance": 0.01 * q_range}),
        ):
            base = _run(PermutationSampler, game, **kw)
            new = _run(RowPermutationSampler, game, **kw)
            _say(f"  {name} {label}: baseline {base}, new {new}")
            for est, r in (("permutation", base), ("row_permutation", new)):
                for k, v in r.items():
                    figures[f"estimator_{label}_{name}_{est}_{k}"] = v
            if label == "equal":
                figures[f"estimator_evals_ratio_equal_error_{name}"] = round(
                    base["mse"] * base["evaluations"] / (new["mse"] * new["evaluations"]), 3
                )
                figures[f"estimator_seconds_ratio_equal_error_{name}"] = round(
                    base["mse"] * base["seconds"] / (new["mse"] * new["seconds"]), 3
                )
            else:
                figures[f"estimator_evals_ratio_default_{name}"] = round(
                    base["evaluations"] / new["evaluations"], 3
                )
                figures[f"estimator_seconds_ratio_default_{name}"] = round(
                    base["seconds"] / new["seconds"], 3
                )
    ours = {
        k: figures[f"estimator_default_quickstart25_row_permutation_{k}"]
        for k in ("mse", "seconds")
    }
    theirs = _shap_at(ours["mse"], games["quickstart25"], qnet)
    for key, r in theirs.items():
        for k, v in r.items():
            figures[f"estimator_{key}_{k}"] = v
    figures["estimator_vs_shap_permutation"] = round(
        theirs["shap_permutation"]["seconds"] / ours["seconds"], 2
    )
    figures["estimator_vs_shap_kernel"] = round(
        theirs["shap_kernel"]["seconds"] / ours["seconds"], 2
    )
    figures["estimator_states"], figures["estimator_background"] = len(x25), len(bg25)
    return figures


def estimator_rows(f: Figures) -> list[Row]:
    """The rows in bench/report.py (absent from runs before issue 37)."""
    if "estimator_vs_shap_permutation" not in f.data:
        return []
    rows: list[Row] = []
    for name in GAMES:
        pre = f"estimator_equal_{name}"
        rows.append(
            Row(
                f"{name}: row-permutation vs permutation, 16 rounds each, MSE x evaluations "
                "(ratio = baseline's / new)",
                f.get(f"{pre}_row_permutation_evaluations"),
                f.get(f"{pre}_permutation_evaluations"),
                f.get(f"estimator_evals_ratio_equal_error_{name}"),
                f.goal(key)
                if (key := f"estimator_evals_ratio_equal_error_{name}") in GOALS
                else None,
                unit="evaluations",
            )
        )
        rows.append(
            Row(
                f"{name}: the same, MSE x seconds",
                f.get(f"{pre}_row_permutation_seconds"),
                f.get(f"{pre}_permutation_seconds"),
                f.get(f"estimator_seconds_ratio_equal_error_{name}"),
                f.goal(key)
                if (key := f"estimator_seconds_ratio_equal_error_{name}") in GOALS
                else None,
                unit="s",
            )
        )
        pre = f"estimator_default_{name}"
        cover = (
            f"within 2/3 SE: new {num(f.get(f'{pre}_row_permutation_within_2se'))}/"
            f"{num(f.get(f'{pre}_row_permutation_within_3se'))}, baseline "
            f"{num(f.get(f'{pre}_permutation_within_2se'))}/"
            f"{num(f.get(f'{pre}_permutation_within_3se'))}; rounds "
            f"{num(f.get(f'{pre}_row_permutation_rounds'))} vs "
            f"{num(f.get(f'{pre}_permutation_rounds'))}"
        )
        rows.append(
            Row(
                f"{name}: the default stop (SE <= 1% of Q's range), seconds ({cover}; "
                "ratio = baseline's / new)",
                f.get(f"{pre}_row_permutation_seconds"),
                f.get(f"{pre}_permutation_seconds"),
                f.get(f"estimator_seconds_ratio_default_{name}"),
                unit="s",
            )
        )
    for key, label in (("permutation", "PermutationExplainer"), ("kernel", "KernelExplainer")):
        rows.append(
            Row(
                f"quickstart25: shap.{label} to the new estimator's MSE at the default stop "
                "(ratio = their time / ours)",
                f.get("estimator_default_quickstart25_row_permutation_seconds"),
                f.get(f"estimator_shap_{key}_seconds"),
                f.get(f"estimator_vs_shap_{key}"),
                f.goal(goal) if (goal := f"estimator_vs_shap_{key}") in GOALS else None,
                unit="s",
            )
        )
    return rows


def estimator_text(d: dict[str, Any]) -> str:
    """Lines for the console."""
    lines = []
    for name in GAMES:
        lines.append(
            f"{name}: equal rounds MSE x evals {d[f'estimator_evals_ratio_equal_error_{name}']}x, "
            f"MSE x s {d[f'estimator_seconds_ratio_equal_error_{name}']}x; default stop "
            f"evals {d[f'estimator_evals_ratio_default_{name}']}x, "
            f"s {d[f'estimator_seconds_ratio_default_{name}']}x"
        )
    lines.append(
        f"vs shap.PermutationExplainer {d['estimator_vs_shap_permutation']}x, "
        f"shap.KernelExplainer {d['estimator_vs_shap_kernel']}x at the same MSE"
    )
    return "\n".join(lines)

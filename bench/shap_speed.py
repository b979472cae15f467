"""Exact SHAP speed: ours against shap.KernelExplainer and shap.explainers.Exact, on the
same 1000 states and the same background of 100, in one run; and MCAP ingest speed.

Every timing is the best of 2-3 runs (this VM's clock is noisy). The states are
recorded states of the shipped paper model with small random lateral
velocities added, so that all 5 features vary and none is a dummy (the general case).
Errors are against our own float64 enumeration (checked against a brute force in the
tests). The savings from dummy features are measured separately, on the recorded
states as they are. Ends with one JSON line.

Goals (issue 4): >= 17x Kernel and >= 5x Exact at an error <= 1e-5; ingest >= 200k
steps/s.

Beyond exact (issue 12), on the 25-feature network of highway-env's quickstart
(``data/models/dqn_highway_fast.zip``, MlpPolicy [256, 256], made by
``bench/quickstart_model.py``; trained briefly here if it is missing), over states of its
own drives and a background of 100 of them:

- ``sampled_ratio_vs_permutation``: the time our sampler takes to reach a largest error of
  ``--target`` (times the range of Q) against a high-sample reference (our sampler on
  another seed, 256 rounds), against shap.PermutationExplainer reaching the same error
  (its ``max_evals`` raised by 25% a try), both over the same states on both cores (ours
  on 2 worker threads, shap's network call on torch's 2 threads). A budget reaches the
  error when the median largest error over 3 seeds does (one seed's largest error is
  noisy); goal >= 10;
- ``groups_ms_per_state``: exact values of the 5 Kinematics rows as groups; goal <= 10 ms.

Why the sampler's bits are promised per machine (issue 21): ``blas_2_threads_differ_on``
lists the GEMM shapes whose 2-thread OpenBLAS result differs from the 1-thread one on this
CPU, and ``fixed_order_gemm_ratio`` / ``fixed_order_sampled_ratio`` what a GEMM with a
fixed reduction order (portable bits) costs, alone and in the sampled row.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from common.estimators import GOALS as ESTIMATOR_GOALS
from common.estimators import estimator_figures, estimator_rows, estimator_text
from common.figures import Figures, Row, div, num
from common.torch_net import torch_forward

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
GOALS: dict[str, dict[str, str | float]] = {
    "ratio_vs_kernel": {
        "op": ">=",
        "value": 17,
        "on": "ratio",
        "what": "our exact SHAP's speed against shap.KernelExplainer, all features varying "
        "(issue 4)",
    },
    "ratio_vs_exact": {
        "op": ">=",
        "value": 5,
        "on": "ratio",
        "what": "our exact SHAP's speed against shap.explainers.Exact (issue 4)",
    },
    "max_err": {
        "op": "<=",
        "value": 1e-5,
        "on": "measured",
        "what": "our largest absolute error against the float64 enumeration (issue 4)",
    },
    "ingest_steps_per_s": {
        "op": ">=",
        "value": 200_000,
        "on": "measured",
        "what": "MCAP ingest steps/s, parallel (issue 4)",
    },
    "sampled_ratio_vs_permutation": {
        "op": ">=",
        "value": 10,
        "on": "ratio",
        "what": "25 features: our sampler's speed against shap.PermutationExplainer at the "
        "same largest error (issue 12)",
    },
    "groups_ms_per_state": {
        "op": "<=",
        "value": 10,
        "on": "measured",
        "what": "25 features: exact values of the 5 Kinematics rows as groups, ms a state "
        "(issue 12)",
    },
    "tanh_vs_relu": {
        "op": "<=",
        "value": 1.5,
        "on": "ratio",
        "what": "exact SHAP a state of a 5-feature 64x64 Tanh actor (PPO's default) against "
        "the ReLU DQN of the same shape (issue 24)",
    },
    **ESTIMATOR_GOALS,
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    ours, one = f.get("ours_us_per_state"), f.get("ours_1_thread_us_per_state")
    multi_n, multi = f.data.get("threads"), ours  # older scripts: ours ran on `threads`
    for key, value in f.data.items():  # newer: ours_<n>_threads_us_per_state, and ours the best
        m = re.fullmatch(r"ours_(\d+)_threads_us_per_state", key)
        if m and int(m.group(1)) > 1:
            multi_n, multi = int(m.group(1)), value
    kern, exact = f.get("kernel_us_per_state"), f.get("exact_us_per_state")
    rec = f.get("recorded_us_per_state")
    states, bg, threads = f.get("states"), f.get("background"), f.get("threads")
    saved = f.get("recorded_evaluations_saved")
    ingest, ingest1 = f.get("ingest_steps_per_s"), f.get("ingest_steps_per_s_1_thread")
    truth = "float64 enumeration (same run)"
    setup = f"{num(states)} states, background {num(bg)}, ours on {num(threads)} threads"
    return (
        [
            Row(
                f"ours vs shap.KernelExplainer, all features varying ({setup}; "
                "ratio = their time / ours)",
                ours,
                kern,
                f.get("ratio_vs_kernel"),
                f.goal("ratio_vs_kernel"),
                unit="µs/state",
            ),
            Row(
                "ours vs shap.explainers.Exact (ratio = their time / ours)",
                ours,
                exact,
                f.get("ratio_vs_exact"),
                f.goal("ratio_vs_exact"),
                unit="µs/state",
            ),
            Row(
                f"ours, {num(multi_n)} threads vs 1 thread "
                f"(ratio = 1-thread time / {num(multi_n)}-thread time)",
                multi,
                one,
                div(one, multi),
                unit="µs/state",
            ),
            Row(
                "max abs error, ours",
                f.get("max_err_ours"),
                baseline_label=truth,
                goal=f.goal("max_err"),
            ),
            Row(
                "max abs error, shap.KernelExplainer", f.get("max_err_kernel"), baseline_label=truth
            ),
            Row(
                "max abs error, shap.explainers.Exact", f.get("max_err_exact"), baseline_label=truth
            ),
            Row(
                "ours on recorded states (dummy features) vs all varying (ratio = speed-up)",
                rec,
                ours,
                f.get("recorded_dummy_speedup"),
                unit="µs/state",
            ),
            Row(
                "network evaluations saved on recorded states",
                saved,
                baseline_label="every coalition evaluated",
                measured_text=None if saved is None else f"{saved:.1%}",
            ),
            Row(
                f"MCAP ingest of {num(f.get('ingest_steps'))} steps, parallel vs 1 thread",
                ingest,
                ingest1,
                div(ingest, ingest1),
                f.goal("ingest_steps_per_s"),
                unit="steps/s",
            ),
        ]
        + (
            [
                Row(
                    "MCAP ingest with the scene (ratio = vs without it)",
                    scene,
                    ingest,
                    div(scene, ingest),
                    unit="steps/s",
                )
            ]
            if (scene := f.data.get("ingest_with_scene_steps_per_s")) is not None
            else []
        )
        + [
            Row(
                "25 features (quickstart network): ours vs shap.PermutationExplainer to the same "
                f"largest error ({num(f.get('target_max_err'))}; ratio = their time / ours)",
                f.get("sampled_ms_per_state"),
                f.get("permutation_ms_per_state"),
                f.get("sampled_ratio_vs_permutation"),
                f.goal("sampled_ratio_vs_permutation"),
                unit="ms/state",
            ),
            Row(
                "25 features: exact values of the 5 Kinematics rows as groups",
                f.get("groups_ms_per_state"),
                baseline_label="2^5 coalitions x background",
                goal=f.goal("groups_ms_per_state"),
                unit="ms/state",
            ),
        ]
        + (  # absent from runs before issue 24
            [
                Row(
                    "5 features, 64x64: exact SHAP of a Tanh network (PPO's default) vs the "
                    "ReLU DQN of the same shape and weights (ratio = Tanh time / ReLU time)",
                    f.get("tanh_us_per_state"),
                    f.get("relu_us_per_state"),
                    f.get("tanh_vs_relu"),
                    f.goal("tanh_vs_relu"),
                    unit="µs/state",
                )
            ]
            if "tanh_vs_relu" in f.data
            else []
        )
        + (  # informational, and absent from runs before issue 21
            [
                Row(
                    "25 features: the sampled row with a fixed-order GEMM (the same bits on "
                    "any CPU) vs OpenBLAS (ratio = its time / OpenBLAS's)",
                    None,
                    ratio=fixed,
                    baseline_label="OpenBLAS, 1 thread a worker",
                    measured_text="fixed-order GEMM",
                )
            ]
            if (fixed := f.data.get("fixed_order_sampled_ratio")) is not None
            else []
        )
        + estimator_rows(f)
    )


def notes(d: dict[str, Any]) -> list[str]:
    """A line under the table: the size of the file the ingest figures read."""
    return [f"Ingested file: {d['file_mb']} MB."] if "file_mb" in d else []


def timed(fn, repeat: int = 1):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def shap_figures(n_states: int, n_bg: int, threads: int) -> dict:
    import shap

    from analyzer.ingest import load
    from analyzer.shapley import MLPShapley
    from recorder.qnet import load_qnet

    qnet = load_qnet(MODEL).qnet
    recorded = load([SAMPLE]).states()
    rng = np.random.default_rng(0)
    general = recorded[
        rng.choice(len(recorded), n_states + n_bg, replace=len(recorded) < n_states + n_bg)
    ].copy()
    general[:, [2, 4]] = rng.normal(0.0, 0.3, (len(general), 2))
    x, bg = general[:n_states], general[n_states:]

    f = torch_forward(qnet)  # shap's explainers get the plain GEMM forward

    truth = MLPShapley(qnet.linears(), bg, dtype=np.float64).explain(x).values
    multi_t, ours = timed(
        lambda: MLPShapley(qnet.linears(), bg).explain(x, workers=threads).values, repeat=3
    )
    one_t, _ = timed(lambda: MLPShapley(qnet.linears(), bg).explain(x).values, repeat=3)
    # Ours is the faster of 1 and `threads` worker threads, both measured here (on a busy
    # 2-core VM one thread can win). The values are the same bits either way (tested).
    ours_t, best_threads = (multi_t, threads) if multi_t <= one_t else (one_t, 1)
    kernel = shap.KernelExplainer(f, bg)
    kern_t, kern = timed(lambda: np.asarray(kernel.shap_values(x, silent=True)), repeat=2)
    kern = kern.transpose(0, 2, 1)
    exact = shap.explainers.Exact(f, shap.maskers.Independent(bg, max_samples=len(bg)))
    ex_t, ex = timed(lambda: exact(x, silent=True).values, repeat=2)
    ex = ex.transpose(0, 2, 1)

    # dummies: the recorded states as they are (ego_vy = front_vy = 0 everywhere)
    rec_x = recorded[:n_states]
    rec_bg = recorded[rng.choice(len(recorded), n_bg, replace=False)]
    explainer = MLPShapley(qnet.linears(), rec_bg)
    rec_t, rec = timed(lambda: explainer.explain(rec_x), repeat=3)
    full_evals = len(rec_x) * (1 + (2**5 - 2) * n_bg)
    us = 1e6 / n_states
    return {
        "states": n_states,
        "background": n_bg,
        "threads": best_threads,
        "ours_us_per_state": round(ours_t * us, 1),
        "ours_1_thread_us_per_state": round(one_t * us, 1),
        f"ours_{threads}_threads_us_per_state": round(multi_t * us, 1),
        "kernel_us_per_state": round(kern_t * us, 1),
        "exact_us_per_state": round(ex_t * us, 1),
        "ratio_vs_kernel": round(kern_t / ours_t, 2),
        "ratio_vs_exact": round(ex_t / ours_t, 2),
        "max_err_ours": float(np.max(np.abs(ours - truth))),
        "max_err_kernel": float(np.max(np.abs(kern - truth))),
        "max_err_exact": float(np.max(np.abs(ex - truth))),
        "recorded_us_per_state": round(rec_t * us, 1),
        "recorded_dummy_speedup": round(ours_t / rec_t, 2),
        "recorded_evaluations_saved": round(1 - rec.evaluations / full_evals, 3),
    }


def activation_figures(n_states: int, n_bg: int) -> dict:
    """Exact SHAP of the paper network's weights under Tanh against the same under ReLU,
    one thread each, all features varying: what a non-ReLU activation costs."""
    from analyzer.shapley import MLPShapley
    from recorder.qnet import MLP, load_qnet

    relu = load_qnet(MODEL).qnet
    tanh = MLP(relu.sizes, "tanh", relu.linears())
    rng = np.random.default_rng(7)
    lo, hi = np.array([0.0, 15, -1, 15, -1]), np.array([60.0, 30, 1, 30, 1])
    x, bg = rng.uniform(lo, hi, (n_states, 5)), rng.uniform(lo, hi, (n_bg, 5))
    out = {}
    for net in (relu, tanh):
        ex = MLPShapley(net.linears(), bg, activation=net.activation)
        ex.explain(x[:2])  # compile, plan
        t, _ = timed(lambda ex=ex: ex.explain(x), repeat=3)
        out[f"{net.activation}_us_per_state"] = round(t * 1e6 / n_states, 1)
    out["tanh_vs_relu"] = round(out["tanh_us_per_state"] / out["relu_us_per_state"], 3)
    return out


def ingest_figures(steps: int, workers: int) -> dict:
    from analyzer.ingest import load
    from recorder.envs.car_following import ACTIONS, FEATURES
    from recorder.qnet import load_qnet
    from recorder.record import RecordConfig, describe_env, policy_record, session_metadata
    from recorder.reward import REWARD_TERMS
    from recorder.scene import VehicleState, scene_update
    from recorder.schema import message_classes, q_field
    from recorder.vehicle_rows import row_field
    from recorder.writer import DriveFileWriter

    model = load_qnet(MODEL)
    spec = describe_env(model.meta["env_id"], model.meta["env_config"])
    rows = tuple(spec.vehicle_rows)  # each step names the vehicle of each row, as recorded
    step_cls, _event_cls = message_classes(FEATURES, ACTIONS, REWARD_TERMS, None, rows)
    cfg = RecordConfig(model=MODEL, out=Path("."))
    meta = session_metadata(cfg, spec, model.sha256, "bench", policy_record(model))
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.mcap"
        with DriveFileWriter(path, meta, MODEL.read_bytes()) as w:
            for i in range(steps):
                t_ns = i * 1_000_000_000
                msg = step_cls(
                    drive=f"bench-{i // 40:05d}",
                    step=i % 40,
                    t=float(i % 40),
                    action=int(rng.integers(3)),
                    reward=0.1,
                    greedy=True,
                )
                for name, v in zip(FEATURES, rng.uniform(1, 30, 5), strict=True):
                    setattr(msg, name, float(v))
                for a in ACTIONS:
                    setattr(msg, q_field(a), float(rng.normal()))
                for k, row in enumerate(rows):
                    setattr(msg, row_field(row), f"car_{k}")
                cars = tuple(
                    VehicleState(n, r, 10.0 * k, 0.0, 0.0, 20.0, 5.0, 2.0)
                    for k, (n, r) in enumerate(
                        (("ego", "ego"), ("leader", "leader"), ("other_0", "other"))
                    )
                )
                w.step(msg, scene_update(cars, t_ns), t_ns)
            w.finish({"status": "complete", "drives": steps // 40, "steps": steps})
        load([path], workers=workers, with_scene=False)  # warm: imports, page cache
        t, ds = timed(lambda: load([path], workers=workers, with_scene=False), repeat=3)
        t1, _ = timed(lambda: load([path], workers=1, with_scene=False), repeat=2)
        ts, full = timed(lambda: load([path], workers=workers), repeat=2)
        assert ds.steps.num_rows == steps and full.scene.num_rows == 3 * steps
        size = path.stat().st_size
    return {
        "ingest_steps": steps,
        "ingest_steps_per_s": round(steps / t),
        "ingest_steps_per_s_1_thread": round(steps / t1),
        "ingest_with_scene_steps_per_s": round(steps / ts),
        "file_mb": round(size / 1e6, 1),
    }


def beyond_figures(n_states: int, n_bg: int, target: float) -> dict:
    """Sampled values against shap's PermutationExplainer, and exact group values."""
    import shap
    from quickstart_model import quickstart_states  # bench/, this script's folder

    from analyzer.sampling import PermutationSampler
    from analyzer.shapley import MLPShapley
    from recorder.qnet import load_qnet

    model, states, note = quickstart_states(n_states + n_bg)
    qnet = load_qnet(model).qnet
    rng = np.random.default_rng(0)
    order = rng.permutation(len(states))
    x, bg = states[order[:n_states]], states[order[n_states:]]
    q_range = float(np.ptp(qnet.outputs(states.astype(np.float32))))
    goal = target * q_range
    reference = PermutationSampler(qnet.linears(), bg, tolerance=0.0, max_rounds=256, seed=99)
    # seeds 0-2 below, 99 here: the reference shares no permutations with what it judges
    truth = reference.explain(x, workers=2).values

    f = torch_forward(qnet)

    seeds = (0, 1, 2)  # a budget "reaches" the error when the median over 3 seeds does

    def our_error(rounds: int) -> float:
        errs = []
        for seed in seeds:
            sampler = PermutationSampler(
                qnet.linears(), bg, tolerance=0.0, max_rounds=rounds, seed=seed
            )
            errs.append(np.max(np.abs(sampler.explain(x, workers=2).values - truth)))
        return float(np.median(errs))

    # the fewest rounds that reach the goal (the first R rounds are the same for any cap)
    rounds = 2
    while (err := our_error(rounds)) > goal and rounds < 128:
        rounds += 2 if rounds < 16 else 4  # rounds come in pairs
    sampler = PermutationSampler(qnet.linears(), bg, tolerance=0.0, max_rounds=rounds)
    t, _ = timed(lambda: sampler.explain(x, workers=2), repeat=2)
    ours = {"rounds": rounds, "seconds": t, "max_err": err}
    masker = shap.maskers.Independent(bg, max_samples=len(bg))
    theirs = None
    evals = 2 * x.shape[1] + 2
    while evals <= 2 * x.shape[1] * 4096:
        runs = []
        for seed in seeds:
            explainer = shap.explainers.Permutation(f, masker, seed=seed)
            t, out = timed(lambda e=evals, ex=explainer: ex(x, max_evals=e, silent=True))
            err = float(np.max(np.abs(np.transpose(out.values, (0, 2, 1)) - truth)))
            runs.append((err, t))
        err = float(np.median([e for e, _ in runs]))
        theirs = {
            "max_evals": evals,
            "seconds": float(np.median([t for _, t in runs])),
            "max_err": err,
        }
        if err <= goal:
            break
        evals = int(evals * 1.25) + 1
    assert ours is not None and theirs is not None
    reached = ours["max_err"] <= goal and theirs["max_err"] <= goal
    groups = [list(range(i, i + 5)) for i in range(0, 25, 5)]
    exact = MLPShapley(qnet.linears(), bg)
    exact.explain_groups(x[:2], groups)  # compile and plan
    g_t, g = timed(lambda: exact.explain_groups(x, groups), repeat=3)
    return {
        "quickstart_model": note,
        "beyond_states": n_states,
        "beyond_background": n_bg,
        "q_range": q_range,
        "target_max_err": goal,
        "sampled_rounds": ours["rounds"],
        "sampled_ms_per_state": round(1e3 * ours["seconds"] / n_states, 2),
        "sampled_max_err": ours["max_err"],
        "permutation_max_evals": theirs["max_evals"],
        "permutation_ms_per_state": round(1e3 * theirs["seconds"] / n_states, 2),
        "permutation_max_err": theirs["max_err"],
        "sampled_ratio_vs_permutation": round(theirs["seconds"] / ours["seconds"], 2)
        if reached
        else None,
        "groups_ms_per_state": round(1e3 * g_t / n_states, 2),
        "groups_max_residual": g.residual(),
        "_inputs": (x, bg, qnet),
    }


def _fixed_order_gemm():  # type: ignore[no-untyped-def]
    """A GEMM whose every output is summed over k in order, so the same bits on any CPU
    and vector width (numba; ReLU's zeros skipped, a saving BLAS does not make)."""
    import numba

    @numba.njit(nogil=True, cache=False)
    def gemm(a, b, out):  # type: ignore[no-untyped-def]
        acc = np.empty(b.shape[1], np.float32)
        for i in range(a.shape[0]):
            acc[:] = 0.0
            for p in range(a.shape[1]):
                x = a[i, p]
                if x != 0.0:
                    for j in range(b.shape[1]):
                        acc[j] += x * b[p, j]
            out[i] = acc
        return out

    return gemm


def blas_order_figures(x: np.ndarray, bg: np.ndarray, qnet, rows: int = 4800) -> dict:  # type: ignore[no-untyped-def]
    """Why the sampler's bits are promised per machine (analyzer/sampling.py): whether
    OpenBLAS's 2-thread GEMM gives the 1-thread bits on this CPU's shapes, and what the
    fixed-order GEMM costs against OpenBLAS on one thread, alone (the quickstart network's
    (4800 x 256) x (256 x 256) of a round) and in the sampled row (16 rounds, 2 workers)."""
    from threadpoolctl import threadpool_limits

    from analyzer.sampling import PermutationSampler

    gemm = _fixed_order_gemm()
    rng = np.random.default_rng(0)
    width = qnet.sizes[1]
    a = np.maximum(rng.normal(size=(rows, width)), 0).astype(np.float32)
    b = rng.normal(size=(width, width)).astype(np.float32)
    out = np.empty((rows, width), np.float32)
    gemm(a, b, out)  # compile
    t_fixed, _ = timed(lambda: gemm(a, b, out), repeat=5)
    with threadpool_limits(1, user_api="blas"):
        t_blas, _ = timed(lambda: a @ b, repeat=5)
    differ = []  # the sampler's GEMM shapes on the networks of the tests and the benches
    for shape in ((560, 32, 32), (1000, 64, 64), (3000, 96, 96), (rows, width, width)):
        u = np.maximum(rng.normal(size=shape[:2]), 0).astype(np.float32)
        v = rng.normal(size=shape[1:]).astype(np.float32)
        with threadpool_limits(1, user_api="blas"):
            one = u @ v
        with threadpool_limits(2, user_api="blas"):
            two = u @ v
        if not np.array_equal(one, two):
            differ.append(list(shape))

    class FixedOrder(PermutationSampler):
        def _hidden(self, h: np.ndarray, prefix: str) -> np.ndarray:
            for j, (w, bias) in enumerate(self._mid):
                if j:
                    self._act_np(h)
                h = gemm(h, w, self._buffer(f"{prefix}{j}", (len(h), w.shape[1])))
                h += bias
            return h

    samplers = [
        cls(qnet.linears(), bg, tolerance=0.0, max_rounds=16)
        for cls in (PermutationSampler, FixedOrder)
    ]
    times = []
    for sampler in samplers:
        sampler.explain(x[:2])
        times.append(timed(lambda s=sampler: s.explain(x, workers=2), repeat=3)[0])
    return {
        "gemm_shape": [rows, width, width],
        "blas_1_thread_ms": round(1e3 * t_blas, 2),
        "fixed_order_gemm_ms": round(1e3 * t_fixed, 2),
        "fixed_order_gemm_ratio": round(t_fixed / t_blas, 2),
        "fixed_order_sampled_ratio": round(times[1] / times[0], 2),
        "blas_2_threads_differ_on": differ,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--background", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ingest-steps", type=int, default=200_000)
    ap.add_argument("--beyond-states", type=int, default=20)
    ap.add_argument("--target", type=float, default=0.01, help="largest error / range of Q")
    args = ap.parse_args()
    s = shap_figures(args.states, args.background, args.threads)
    print(
        f"ours ({s['threads']} threads): {s['ours_us_per_state']:8.1f} us/state  "
        f"(1 thread {s['ours_1_thread_us_per_state']:.1f})  max err {s['max_err_ours']:.1e}"
    )
    print(
        f"shap.KernelExplainer : {s['kernel_us_per_state']:8.1f} us/state  ratio "
        f"{s['ratio_vs_kernel']:.1f}x  max err {s['max_err_kernel']:.1e}"
    )
    print(
        f"shap.explainers.Exact: {s['exact_us_per_state']:8.1f} us/state  ratio "
        f"{s['ratio_vs_exact']:.1f}x  max err {s['max_err_exact']:.1e}"
    )
    print(
        f"recorded states, with dummy features: {s['recorded_us_per_state']:.1f} us/state, "
        f"{s['recorded_dummy_speedup']:.1f}x faster, "
        f"{s['recorded_evaluations_saved']:.0%} fewer network evaluations"
    )
    a = activation_figures(args.states // 2, args.background)
    print(
        f"5x64x64 exact, 1 thread: Tanh {a['tanh_us_per_state']} us/state, ReLU "
        f"{a['relu_us_per_state']} us/state ({a['tanh_vs_relu']}x)"
    )
    b = beyond_figures(args.beyond_states, args.background, args.target)
    print(
        f"25 features (quickstart network, {b['quickstart_model']}), largest error <= "
        f"{b['target_max_err']:.2e}: ours {b['sampled_ms_per_state']} ms/state "
        f"({b['sampled_rounds']} rounds, err {b['sampled_max_err']:.1e}), "
        f"shap.PermutationExplainer {b['permutation_ms_per_state']} ms/state "
        f"(max_evals {b['permutation_max_evals']}, err {b['permutation_max_err']:.1e}): "
        f"{b['sampled_ratio_vs_permutation']}x\n"
        f"exact values of 5 groups: {b['groups_ms_per_state']} ms/state"
    )
    inputs = b.pop("_inputs")
    e = estimator_figures(inputs[0], inputs[1], inputs[2])
    print(estimator_text(e))
    o = blas_order_figures(*inputs)
    print(
        f"GEMM {o['gemm_shape']}: OpenBLAS 1 thread {o['blas_1_thread_ms']} ms, a fixed-order "
        f"GEMM {o['fixed_order_gemm_ms']} ms ({o['fixed_order_gemm_ratio']}x; the sampled row "
        f"{o['fixed_order_sampled_ratio']}x slower with it); OpenBLAS's "
        f"2-thread result differs from its 1-thread one on {o['blas_2_threads_differ_on']}"
    )
    g = ingest_figures(args.ingest_steps, args.threads)
    print(
        f"ingest with the scene (3 vehicles a step): {g['ingest_with_scene_steps_per_s']:,} "
        "steps/s\n"
        f"ingest: {g['ingest_steps_per_s']:,} steps/s ({args.threads} threads), "
        f"{g['ingest_steps_per_s_1_thread']:,} on 1 ({g['ingest_steps']:,} steps, "
        f"{g['file_mb']} MB)"
    )
    print(
        json.dumps(
            {
                "bench": "shap_speed",
                "cpus": os.cpu_count(),
                **s,
                **a,
                **b,
                **o,
                **e,
                **g,
                "goals": GOALS,
            }
        )
    )


if __name__ == "__main__":
    main()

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
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"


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

    def f(z: np.ndarray) -> np.ndarray:
        # shap's explainers get the plain GEMM forward, their fastest way to call the net
        with torch.inference_mode():
            return qnet.q_net(torch.as_tensor(np.asarray(z, dtype=np.float32))).double().numpy()

    truth = MLPShapley(qnet.linears(), bg, dtype=torch.float64).explain(x).values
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


def ingest_figures(steps: int, workers: int) -> dict:
    from analyzer.ingest import load
    from recorder.envs.car_following import ACTIONS, FEATURES
    from recorder.qnet import load_qnet
    from recorder.record import RecordConfig, describe_env, session_metadata
    from recorder.reward import REWARD_TERMS
    from recorder.scene import VehicleState, scene_update
    from recorder.schema import message_classes, q_field
    from recorder.writer import DriveFileWriter

    step_cls, _event_cls = message_classes(FEATURES, ACTIONS, REWARD_TERMS)
    model = load_qnet(MODEL)
    spec = describe_env(model.meta["env_id"], model.meta["env_config"])
    meta = session_metadata(RecordConfig(model=MODEL, out=Path(".")), spec, model.sha256, "bench")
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--background", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ingest-steps", type=int, default=200_000)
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
                **g,
                "goals": {
                    "ratio_vs_kernel": 17,
                    "ratio_vs_exact": 5,
                    "max_err": 1e-5,
                    "ingest_steps_per_s": 200_000,
                },
            }
        )
    )


if __name__ == "__main__":
    main()

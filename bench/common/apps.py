"""The load test's two competitor apps, built by uvicorn (``--factory``) in their own process.

- **naive**: what one would write first: ``shap.KernelExplainer`` and scikit-learn per
  request. The service must beat it by a wide margin, or its own engineering buys nothing;
- **echo**: FastAPI parsing the same body and returning it: what the framework itself
  costs on this machine, the ceiling of any endpoint written the ordinary FastAPI way.

Both serve ``GET /healthz`` (for :func:`common.servers.wait_ready`) and ``POST /explain``
with the service's request body. The naive app reads the analysis named by
``SHAPDRIVE_BENCH_ANALYSIS``.
"""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import create_model

from recorder.envs.car_following import ACTIONS, FEATURES

if TYPE_CHECKING:
    from fastapi import FastAPI

ANALYSIS_ENV = "SHAPDRIVE_BENCH_ANALYSIS"

State = create_model("State", **{name: (float, ...) for name in FEATURES})
"""The 5 features as float fields, named as car-following-v0 names them."""
ExplainRequest = create_model("ExplainRequest", state=(State, ...))
"""The body of ``POST /explain``: ``{"state": {<the 5 features>: float}}``."""


def _analysis_dir() -> Path:
    """The analysis the load test serves; it sets :data:`ANALYSIS_ENV` for its children."""
    if ANALYSIS_ENV not in os.environ:
        raise RuntimeError(f"{ANALYSIS_ENV} is not set: bench/service_load.py sets it")
    return Path(os.environ[ANALYSIS_ENV])


def make_echo_app() -> FastAPI:
    """The framework's own limit: parse the body into the 5-float model and return it."""
    from fastapi import FastAPI

    app = FastAPI()

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    async def explain(body: ExplainRequest) -> ExplainRequest:  # type: ignore[valid-type]
        return body

    app.post("/explain")(explain)
    return app


def make_naive_app() -> FastAPI:
    """The first thing one would write: shap's KernelExplainer and scikit-learn, per request.

    Everything is loaded and the explainer is built once, at startup; each request then
    calls ``shap_values`` for its one state, the Q-network, and the forest's
    ``predict_proba`` and ``decision_path``, all on the event loop.
    """
    import pandas as pd
    import shap
    from fastapi import FastAPI
    from shap.utils._legacy import DenseData

    from analyzer.forest import load_skops
    from recorder.qnet import load_qnet

    from .torch_net import torch_forward

    folder = _analysis_dir()
    manifest = json.loads((folder / "manifest.json").read_text())
    selected = [FEATURES.index(f) for f in manifest["selection"]["selected"]]
    bg = pd.read_parquet(folder / "background.parquet")
    background = bg[list(FEATURES)].to_numpy(np.float64)
    weights = bg["weight"].to_numpy(np.float64).copy()
    qnet = load_qnet(folder / "model.zip").qnet
    forest = load_skops(folder / "surrogate.skops")
    classes = [ACTIONS[int(c)] for c in forest.classes_]

    # The Q-network as torch's nn.Linear (one GEMM a layer), as one would first write it:
    # not ``MLP.outputs``, whose fixed-order kernel is slower on shap's batches of 3000
    # rows and would make this baseline a straw man.
    f = torch_forward(qnet)

    explainer = shap.KernelExplainer(f, DenseData(background, list(FEATURES), None, weights))
    app = FastAPI()

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    async def explain(body: ExplainRequest) -> dict[str, Any]:  # type: ignore[valid-type]
        state = body.state  # type: ignore[attr-defined]
        x = np.array([[getattr(state, name) for name in FEATURES]], dtype=np.float64)
        phi = np.asarray(explainer.shap_values(x, silent=True)).reshape(len(FEATURES), -1)
        q = f(x)[0]
        xs = x[:, selected]
        proba = forest.predict_proba(xs)[0]
        indicator, ptr = forest.decision_path(xs)
        nodes = indicator.indices
        paths = [
            (nodes[(nodes >= lo) & (nodes < hi)] - lo).tolist()
            for lo, hi in itertools.pairwise(ptr)
        ]
        base = np.asarray(explainer.expected_value, dtype=np.float64).ravel()
        return {
            "state": {name: float(x[0, i]) for i, name in enumerate(FEATURES)},
            "q_values": dict(zip(ACTIONS, q.tolist(), strict=True)),
            "action": ACTIONS[int(np.argmax(q))],
            "base_values": dict(zip(ACTIONS, base.tolist(), strict=True)),
            "shap": {
                a: dict(zip(FEATURES, phi[:, k].tolist(), strict=True))
                for k, a in enumerate(ACTIONS)
            },
            "surrogate": {
                "proba": dict(zip(classes, proba.tolist(), strict=True)),
                "action": classes[int(np.argmax(proba))],
                "decision_path": paths,
            },
        }

    app.post("/explain")(explain)
    return app

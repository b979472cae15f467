"""One BLAS thread while the explainers compute, set and restored around them, and
nothing set where every BLAS already runs on one thread (in a fresh interpreter: the
BLAS libraries' thread counts are process-wide)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROBE = """
import json
import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits
import infra.threads as t

def blas():
    return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
calls = []
real = t._blas_controller().limit
t._blas_controller().limit = lambda **kw: calls.append(kw) or real(**kw)
seen = {}
for setting in (2, 1, 2):  # the caller's; the last as after a service set 1 for good
    threadpool_limits(setting, user_api="blas")
    before = len(calls)
    with t.one_blas_thread():
        with t.one_blas_thread():
            inside = blas()
    seen[len(seen)] = {"inside": inside, "after": blas(), "limits": len(calls) - before}
print(json.dumps(seen))
"""


def test_one_blas_thread_inside_the_callers_setting_after_and_no_limit_when_already_one() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    ).stdout
    seen = json.loads(out.strip().splitlines()[-1])
    assert seen["0"] == {"inside": [1], "after": [2], "limits": 1}  # nested: one limit
    assert seen["1"] == {"inside": [1], "after": [1], "limits": 0}  # nothing to set
    assert seen["2"] == {"inside": [1], "after": [2], "limits": 1}  # set again when needed

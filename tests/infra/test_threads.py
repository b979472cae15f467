"""One BLAS thread while the explainers compute: set and restored per call, or held for
good by a process that only explains (each in a fresh interpreter, since a hold cannot
be undone and the BLAS libraries are process-wide)."""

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

threadpool_limits(2, user_api="blas")  # the process' own setting
def blas():
    return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
calls = []
real = t._blas_controller().limit
t._blas_controller().limit = lambda **kw: calls.append(kw) or real(**kw)
seen = {}
with t.one_blas_thread():
    seen["inside"] = blas()
seen["after"] = blas()
seen["limits_per_call"] = len(calls)
t.hold_one_blas_thread()
t.hold_one_blas_thread()  # twice: one limit
held = len(calls)
with t.one_blas_thread():
    with t.one_blas_thread():
        seen["inside_held"] = blas()
seen["after_held"] = blas()
seen["limits_to_hold"] = held - seen["limits_per_call"]
seen["limits_after_hold"] = len(calls) - held
print(json.dumps(seen))
"""


def test_held_blas_stays_on_one_thread_and_is_not_set_again() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    ).stdout
    seen = json.loads(out.strip().splitlines()[-1])
    assert seen["inside"] == [1] and seen["after"] == [2]  # set, then restored
    assert seen["limits_per_call"] == 1
    assert seen["limits_to_hold"] == 1
    assert seen["inside_held"] == [1] and seen["after_held"] == [1]  # held for good
    assert seen["limits_after_hold"] == 0  # nothing set per call any more

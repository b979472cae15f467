"""Seeds for episodes and drives, derived from one user seed.

Episode ``i`` of seed ``S`` always gets the same env seed, whatever the number of
workers or the order in which they finish: seeds come from ``numpy``'s
``SeedSequence(S).spawn``, which is stable across platforms and releases.
"""

from __future__ import annotations

import numpy as np


def episode_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent 32-bit env seeds derived from ``seed``."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    children = np.random.SeedSequence(seed).spawn(n)
    return [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]

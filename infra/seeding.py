"""Seeds for episodes and drives, derived from one user seed.

Episode ``i`` of seed ``S`` always gets the same env seed, whatever the number of
workers or the order in which they finish: seeds come from ``numpy``'s
``SeedSequence(S).spawn``, which is stable across platforms and releases.
"""

from __future__ import annotations

import numpy as np


def episode_seeds(seed: int, n: int, stream: int = 0) -> list[int]:
    """``n`` independent 32-bit env seeds derived from ``seed``. ``stream > 0`` gives another
    family of seeds for the same ``seed`` (``SeedSequence([seed, stream])``), independent
    of stream 0's (the closed loop's) and of every other stream's, for episodes that must
    be held out from them."""
    if seed < 0 or stream < 0:
        raise ValueError(f"seed and stream must be >= 0, got {seed} and {stream}")
    root = np.random.SeedSequence(seed if stream == 0 else [seed, stream])
    children = root.spawn(n)
    return [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]


FIGURE_STREAM = 23
"""The stream of the analysis' figure sample of steps (``analyzer.pipeline.shap_sink``),
which the service reads back (``service.summary``)."""


def sample_rows(n: int, k: int, seed: int, stream: int) -> np.ndarray:
    """The sorted indexes of a seeded sample of ``k`` of ``range(n)`` (all of them when
    ``n <= k``), from ``default_rng([seed, stream])``."""
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng([seed, stream]).choice(n, k, replace=False))

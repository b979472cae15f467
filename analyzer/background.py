"""The SHAP baseline: which states "feature absent" means (Eq. 9).

Three kinds, each a weighted set of states saved as ``background.parquet``:

- ``sample``: a seeded random sample of recorded states, equal weights (the default,
  100 states, as shap's examples use);
- ``kmeans:K``: k-means centres of the recorded states, weighted by cluster size, a
  cheaper summary of the same distribution;
- ``reference:d=..,ego_vx=..``: one chosen state with weight 1, the paper's future work:
  explain against a driving situation rather than the average one. Then ``phi`` answers
  "what made this state's Q differ from the reference's".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Background:
    """Weighted baseline states ``(B, M)``; weights sum to 1."""

    kind: str
    spec: str
    """What it is: ``sample:N`` or ``kmeans:K`` with the N or K it holds."""
    states: np.ndarray
    weights: np.ndarray
    requested: str = ""
    """What was asked for, where the data held less (``sample:100`` of 14 steps)."""


def parse_spec(spec: str | int | None) -> tuple[str, str]:
    """``"100"`` -> sample; ``"kmeans:20"``; ``"reference:d=..,..."``. Returns (kind, arg)."""
    if spec is None:
        return "sample", "100"
    text = str(spec).strip()
    if text.isdigit():
        return "sample", text
    kind, sep, arg = text.partition(":")
    if kind in {"sample", "kmeans", "reference"} and sep and arg:
        return kind, arg
    raise ValueError(
        f"unknown background {text!r}: use N (a random sample of N states), kmeans:K, or "
        "reference:NAME=VALUE,... (every feature)"
    )


def choose(
    spec: str | int | None, states: np.ndarray, features: Sequence[str], seed: int
) -> Background:
    """Build the background from recorded ``states (n, M)`` (float64)."""
    kind, arg = parse_spec(spec)
    text = f"{kind}:{arg}"
    if kind == "reference":
        ref = parse_reference(arg, features)
        return Background(kind, text, ref[None, :], np.ones(1))
    n = int(arg)
    if n < 1:
        raise ValueError(f"the background needs at least 1 state, got {n}")
    rng = np.random.default_rng([seed, 7])
    if kind == "sample":
        take = min(n, len(states))
        idx = np.sort(rng.choice(len(states), size=take, replace=False))
        asked = text if take < n else ""
        return Background(
            kind, f"sample:{take}", states[idx].copy(), np.full(take, 1.0 / take), asked
        )
    from sklearn.cluster import KMeans  # slow to import: only for a k-means background

    k = min(n, len(np.unique(states, axis=0)))
    km = KMeans(n_clusters=k, n_init=10, random_state=int(rng.integers(2**31))).fit(states)
    counts = np.bincount(km.labels_, minlength=k).astype(float)
    centres = km.cluster_centers_.astype(np.float64)
    # a feature constant in the data stays exactly constant (k-means may add rounding)
    const = states.min(axis=0) == states.max(axis=0)
    centres[:, const] = states[0, const]
    order = np.lexsort(centres.T[::-1])
    asked = text if k < n else ""
    return Background(kind, f"kmeans:{k}", centres[order], counts[order] / counts.sum(), asked)


def parse_reference(arg: str, features: Sequence[str]) -> np.ndarray:
    """``d=11.56,ego_vx=20,...`` -> a state in ``features`` order; every feature required."""
    values: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in arg.split(","))):
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"reference item {item!r} is not NAME=VALUE")
        if name not in features:
            raise ValueError(
                f"unknown feature {name!r} in the reference; the features are {list(features)}"
            )
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"reference value {name}={value!r} is not a number") from None
        if not np.isfinite(values[name]):
            raise ValueError(f"reference value {name}={value} is not finite")
    missing = [f for f in features if f not in values]
    if missing:
        raise ValueError(
            f"the reference state lacks {missing}; give every feature, e.g. "
            + ",".join(f"{f}=0" for f in features)
        )
    return np.array([values[f] for f in features], dtype=np.float64)

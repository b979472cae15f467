"""Feature selection over the SHAP importance table (the paper's Sec. IV-B).

The paper keeps the features that matter to the Q-values and drops ``ego_vy`` and
``front_vy``. The rule here is stated and configurable: keep a feature if its share of
the total mean ``|phi|`` summed over all actions is at least ``min_share`` (default 5%).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from infra.flags import flag
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class SelectionRule:
    """Keep features holding at least ``min_share`` of the summed mean |phi|."""

    min_share: float = field(default=0.05, metadata=flag("--select-share", metavar="X"))
    """Keep the features holding at least this share of the total mean |SHAP|
    (``sum_a mean_t |phi_a(t)|`` over all features)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_share < 1.0:
            raise ValueError(f"--select-share must be in [0, 1), got {self.min_share}")

    def describe(self) -> str:
        return (
            f"keep the features that hold at least {self.min_share:.0%} of the total "
            "mean |SHAP| summed over all actions"
        )


def importance(phi: np.ndarray) -> np.ndarray:
    """Mean ``|phi|`` per action and feature: ``(A, M)`` from ``phi (n, A, M)``."""
    return np.abs(phi).mean(axis=0) if len(phi) else np.zeros(phi.shape[1:])


def select(imp: np.ndarray, features: Sequence[str], rule: SelectionRule) -> JsonObject:
    """Apply ``rule`` to the importance table ``(A, M)``; JSON-ready result."""
    total = imp.sum(axis=0)
    share = total / total.sum() if total.sum() > 0 else np.zeros_like(total)
    keep = [f for f, s in zip(features, share, strict=True) if s >= rule.min_share]
    if not keep:  # every feature below the bar: keep the strongest rather than none
        keep = [features[int(np.argmax(total))]]
    return {
        "rule": {**asdict(rule), "text": rule.describe()},
        "share": {f: float(s) for f, s in zip(features, share, strict=True)},
        "selected": [*keep],
        "dropped": [f for f in features if f not in keep],
    }

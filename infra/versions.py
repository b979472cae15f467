"""The installed versions of the packages whose behaviour a file depends on, recorded in
MCAP metadata and in the analysis manifest."""

from __future__ import annotations

from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version

RECORDING = (
    "shapdrive",
    "highway-env",
    "gymnasium",
    "stable-baselines3",
    "torch",
    "numpy",
    "mcap",
    "protobuf",
)
"""What a recording depends on."""

ANALYSIS = (*RECORDING, "shap", "scikit-learn", "pyarrow", "rerun-sdk", "skops")
"""What an analysis depends on."""


def package_versions(packages: Sequence[str] = RECORDING) -> dict[str, str]:
    """``{package: version}``, ``"not installed"`` for a missing one."""
    out = {}
    for pkg in packages:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out

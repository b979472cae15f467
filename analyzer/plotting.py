"""How a figure is written, for :mod:`analyzer.figures` (which says what each one shows):
pyplot on the headless Agg backend, selected only when a figure is drawn; PNGs at one
resolution, written to a temporary name and renamed into place; numpy's global generator
seeded for shap's jitter and restored; inputs checked with their names."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from infra.files import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DPI: Final[int] = 120
"""One resolution for every figure, so the PNGs' pixel sizes are predictable."""

PLOT_SEED: Final[int] = 0
"""shap jitters and shuffles points with numpy's global generator; seeding it (and restoring
it afterwards) makes the same data give the same picture."""


def pyplot() -> Any:  # Any: a module (matplotlib.pyplot), which no annotation can name
    """pyplot on the Agg backend: the machine is headless, and selecting the backend here
    rather than at import keeps other modules' (and the user's) choice untouched until a
    figure is actually drawn."""
    import matplotlib  # slow to import, and its backend is chosen here

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def check_png(path: Path) -> Path:
    """Every figure is a PNG; a different suffix would name the file's content wrongly."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"figures are written as PNG; give a path ending in .png, got {path}")
    return path


def save_atomic(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG to a temporary file beside ``path``, then rename it into place
    (``os.replace`` is atomic within a folder), and always close the figure so long runs do
    not accumulate open figures."""
    plt = pyplot()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI)
    finally:
        plt.close(fig)
    return path


@contextmanager
def seeded_global_rng(seed: int = PLOT_SEED) -> Iterator[None]:
    """Seed numpy's global generator for shap's jitter, then put the caller's state back."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def as_matrix(values: np.ndarray, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A float (n, M) matrix, checked against ``shape`` so mismatched inputs fail here with
    their names, not deep inside shap."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D (states x features), got shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr


def check_names(feature_names: Sequence[str], m: int) -> list[str]:
    """Feature names as a list, one per column."""
    names = [str(f) for f in feature_names]
    if len(names) != m:
        raise ValueError(f"{len(names)} feature names for {m} columns: {names}")
    return names


def panel_title(ax: Axes, letter: str, text: str) -> None:
    """Panel letter in bold, then the title, left-aligned as in the paper's panels."""
    ax.set_title(f"$\\bf{{({letter})}}$  {text}", loc="left", fontsize=13)

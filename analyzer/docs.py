"""Copy the shipped analyses' figures and the comparison into ``docs/`` (``make docs``)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

FIGURES = (
    "fig3_training.png",
    "fig4_importance.png",
    "fig4_groups.png",
    "fig5_dependence.png",
    "fig6_tree.png",
    "fig6_viper.png",
    "fig7_faithfulness.png",
)


def main(src: Path, dst: Path) -> None:
    for name in ("paper", "safe_gap", "cut_in", "quickstart", "ppo"):
        out = dst / "figures" / name
        out.mkdir(parents=True, exist_ok=True)
        for fig in FIGURES:
            f = src / name / "figures" / fig
            if f.is_file():
                shutil.copyfile(f, out / fig)
    for name in ("compare", "compare_ppo"):
        if not (src / name).is_dir():
            continue
        out = dst / name
        out.mkdir(parents=True, exist_ok=True)
        for f in (src / name).iterdir():
            shutil.copyfile(f, out / f.name)
    print(f"docs updated in {dst}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))

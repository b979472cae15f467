"""What one analysis is asked to do: :class:`AnalyzeConfig`, data only. The stages read it;
nothing here computes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from analyzer.distill import ForestConfig
from analyzer.faithfulness import FaithfulnessConfig
from analyzer.selection import SelectionRule
from analyzer.viper import ViperConfig

PAPER_INSTANCE = {"d": 11.56, "ego_vx": 20.00, "front_vx": 21.17}
"""The instance whose path the paper's Fig. 6 follows (used where the features exist)."""


@dataclass(frozen=True)
class AnalyzeConfig:
    """One analysis. Defaults follow the paper where it says, and say so where it doesn't."""

    inputs: tuple[Path, ...]
    """MCAP files or folders of one model's drives."""
    out: Path | str
    """The analysis folder to create: a path, or a URI (``s3://...``; built locally and
    uploaded, :mod:`infra.storage`)."""
    background: str = "100"
    """``N`` (random sample), ``kmeans:K`` or ``reference:NAME=VALUE,...``; see
    :mod:`analyzer.background`. Not in the paper; 100 as in shap's examples."""
    seed: int = 0
    """Seeds the background sample, k-means, the drive split, the forest and the
    closed-loop episodes."""
    selection: SelectionRule = field(default_factory=SelectionRule)
    """Which features D* keeps (the paper keeps d, ego_vx, front_vx)."""
    forest: ForestConfig = field(default_factory=ForestConfig)
    closed_loop_episodes: int = 100
    """Seeded episodes the forest and the DQN each drive."""
    workers: int = 2
    """Threads for SHAP and ingest, processes for the closed loop (2 cores here)."""
    instance: Mapping[str, float] = field(default_factory=lambda: dict(PAPER_INSTANCE))
    """The state whose tree path Fig. 6 highlights (features it does not name take the
    median recorded value)."""
    timelines: str | int = 10
    """Which drives get a Rerun timeline, ``timelines/<drive>.rrd``, now: the first N (an
    int, in the steps table's order), ``"all"`` or ``"none"``. The others are made from
    the Parquet when first asked for (:func:`analyzer.timeline.ensure_timeline`)."""
    overwrite: bool = False
    shap: str = "auto"
    """``auto`` (exact within :data:`analyzer.pipeline.shap.EXACT_BUDGET`, else groups and
    sampled), ``exact``,
    ``sampled`` or ``groups``. The paper enumerates its 5 features exactly."""
    groups: str | None = None
    """``NAME=F1+F2,...``: groups of features as players; default the recording's
    (highway-env's Kinematics rows: ego, v1, ...)."""
    shap_tolerance: float = 0.01
    """Sampling stops once the largest standard error is this share of the range of Q."""
    shap_max_rounds: int = 64
    """The cap on sampling rounds a state (each ``2 B (M - 1)`` network evaluations)."""
    viper: ViperConfig = field(default_factory=ViperConfig)
    """One decision tree by Q-DAgger (:mod:`analyzer.viper`); wherever the closed loop runs."""
    faithfulness: FaithfulnessConfig = field(default_factory=FaithfulnessConfig)
    """Deletion/insertion AOPC, AIM, AUM, PGI, PGU (:mod:`analyzer.faithfulness`)."""
    outcomes: str | int = "crashes"
    """Which steps are branched by replay to see what every action would have led to
    (:mod:`analyzer.pipeline.outcomes`): ``crashes`` (every step of every crashed drive),
    ``all``, ``none``, or ``N`` (the crashes' steps plus N seeded random steps of the
    other drives). Not in the paper."""
    executor: str = "local"
    """``local`` (threads and processes here) or ``ray`` (:mod:`analyzer.cluster`); the
    same bytes either way."""
    ray_address: str | None = None
    """The Ray cluster to join; None starts a local Ray (with ``executor="ray"``)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "timelines", timelines_policy(self.timelines))
        object.__setattr__(self, "outcomes", outcomes_policy(self.outcomes))
        if self.executor not in ("local", "ray"):
            raise ValueError(f"--executor must be 'local' or 'ray', got {self.executor!r}")
        if self.ray_address is not None and self.executor != "ray":
            raise ValueError("--ray-address needs --executor ray")

    def flags(self) -> list[str]:
        """The ``shapdrive analyze`` flags of the settings that differ from the defaults,
        so that a message can say how to remake the folder. Settings no flag reaches (the
        instance, faithfulness, the forest's other parameters) are not listed."""
        d = AnalyzeConfig(inputs=(), out="")
        pairs = (
            ("--background", self.background, d.background),
            ("--seed", self.seed, d.seed),
            ("--shap", self.shap, d.shap),
            ("--groups", self.groups, d.groups),
            ("--shap-tolerance", self.shap_tolerance, d.shap_tolerance),
            ("--shap-rounds", self.shap_max_rounds, d.shap_max_rounds),
            ("--select-share", self.selection.min_share, d.selection.min_share),
            ("--trees", self.forest.n_estimators, d.forest.n_estimators),
            ("--max-depth", self.forest.max_depth, d.forest.max_depth),
            ("--episodes", self.closed_loop_episodes, d.closed_loop_episodes),
            ("--viper-iterations", self.viper.iterations, d.viper.iterations),
            ("--viper-rollouts", self.viper.rollouts, d.viper.rollouts),
            ("--viper-depth", self.viper.max_depth, d.viper.max_depth),
        )
        out = [x for flag, v, default in pairs if v != default for x in (flag, str(v))]
        return out + ([] if self.viper.enabled else ["--no-viper"])

    def id_settings(self) -> dict[str, Any]:
        """The settings the analysis id depends on."""
        return {
            "shap": [self.shap, self.groups, self.shap_tolerance, self.shap_max_rounds],
            "background": self.background,
            "seed": self.seed,
            "selection": asdict(self.selection),
            "forest": asdict(self.forest),
            "episodes": self.closed_loop_episodes,
            "faithfulness": asdict(self.faithfulness),
            "viper": asdict(self.viper) if self.closed_loop_episodes > 0 else None,
            "outcomes": self.outcomes,
        }


def timelines_policy(value: str | int) -> str | int:
    """``--timelines``: ``"all"``, ``"none"`` or a count N >= 0 (an int or its digits)."""
    if isinstance(value, str) and value.strip().lower() in ("all", "none"):
        return value.strip().lower()
    if isinstance(value, str) and value.strip().isdigit():
        return int(value.strip())
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    raise ValueError(f"timelines must be 'all', 'none' or a number of drives N >= 0, got {value!r}")


OUTCOMES_CHOICES = ("crashes", "all", "none")


def outcomes_policy(value: str | int) -> str | int:
    """``--outcomes``: ``crashes``, ``all``, ``none`` or a count N >= 0 (an int or digits)."""
    if isinstance(value, str) and value.strip().lower() in OUTCOMES_CHOICES:
        return value.strip().lower()
    if isinstance(value, str) and value.strip().isdigit():
        return int(value.strip())
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    raise ValueError(
        f"--outcomes must be one of {list(OUTCOMES_CHOICES)} or a number of steps N >= 0, "
        f"got {value!r}"
    )

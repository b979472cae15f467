"""What one analysis is asked to do: :class:`AnalyzeConfig`, data only. The stages read it;
nothing here computes."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from analyzer.distill import ForestConfig
from analyzer.faithfulness import FaithfulnessConfig
from analyzer.selection import SelectionRule
from analyzer.viper import ViperConfig
from infra.executors import EXECUTOR_FLAG, RAY_ADDRESS_FLAG, check_executor
from infra.flags import NO_FLAG, changed_flags, flag
from infra.jsontypes import JsonObject
from infra.storage import path_or_uri
from recorder.env_flags import ALLOW_CLASS_FLAG

DEFAULT_SHAP_ESTIMATOR = "row-permutation"
"""``--shap-estimator``'s default (``analyzer.explainer.ESTIMATORS``)."""

PAPER_INSTANCE = {"d": 11.56, "ego_vx": 20.00, "front_vx": 21.17}
"""The instance whose path the paper's Fig. 6 follows (used where the features exist)."""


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


def scene_shap_policy(value: str | int) -> str | int:
    """``--scene-shap``: as ``--outcomes`` (:func:`outcomes_policy`), N counting steps."""
    try:
        return outcomes_policy(value)
    except ValueError:
        raise ValueError(
            f"--scene-shap must be one of {list(OUTCOMES_CHOICES)} or a number of steps "
            f"N >= 0, got {value!r}"
        ) from None


DEFAULT_SCENE_PLAYERS = 8
"""``--scene-players``' default: the nearest 8 other cars, 2^8 = 256 observations a step."""

MAX_SCENE_PLAYERS = 12
"""Exact enumeration stops here (2^12 = 4,096 observations a step; no sampling yet)."""


@dataclass(frozen=True)
class AnalyzeConfig:
    """One analysis. Defaults follow the paper where it says, and say so where it doesn't.

    The fields are the flags of ``shapdrive analyze`` (:mod:`infra.flags`), in the order of
    its ``--help``; those that change the result make the manifest's ``flags``."""

    inputs: tuple[Path, ...] = field(
        metadata=flag(positional=True, parse=path_or_uri, nargs="+", metavar="INPUT")
    )
    """MCAP files (.mcap, .mcap.part) or folders of them, all from one model; paths or
    URIs."""
    out: Path | str = field(metadata=flag(parse=path_or_uri, result=False))
    """The analysis folder to create: a path, or a URI (``s3://...``; built locally and
    uploaded, :mod:`infra.storage`)."""
    background: str = field(default="100", metadata=flag(metavar="SPEC"))
    """``N`` (a random sample of N recorded states), ``kmeans:K``, or
    ``reference:NAME=VALUE,...`` with every feature (e.g. for car-following-v0
    ``reference:d=20,ego_vx=20,ego_vy=0,front_vx=20,front_vy=0``); see
    :mod:`analyzer.background`.

    Not in the paper; 100 as in shap's examples."""
    seed: int = 0
    """Seeds the background sample, k-means, the drive split, the forest and the
    closed-loop episodes."""
    shap: Literal["auto", "exact", "sampled", "groups"] = "auto"
    """``exact`` enumeration, ``sampled`` values with standard errors, or ``groups``:
    exact values of groups of features plus sampled ones within; ``auto``: exact while
    2^M x background rows <= 2^14 x 100 (:data:`analyzer.pipeline.shap.EXACT_BUDGET`), else
    groups where the features form groups, else sampled.

    The paper enumerates its 5 features exactly."""
    groups: str | None = field(default=None, metadata=flag(metavar="NAME=F1+F2,..."))
    """Groups of features as players, ``NAME=F1+F2,...``; default the recording's
    (highway-env's Kinematics rows: ego, v1, ...); features left out form the group
    ``other``."""
    shap_tolerance: float = field(default=0.01, metadata=flag(metavar="X"))
    """Sampling stops once the largest standard error is X times the range of Q."""
    shap_max_rounds: int = field(default=64, metadata=flag("--shap-rounds", metavar="N"))
    """The cap: at most N sampling rounds a state, each ``2 B (M - 1)`` network
    evaluations."""
    shap_estimator: Literal["row-permutation", "permutation"] = "row-permutation"
    """The sampled values' estimator: ``row-permutation`` (antithetic walks per background
    row, each row's own dummies skipped, the standard error measured row by row, so that
    2 rounds can be trusted with 100 background rows: :mod:`analyzer.row_sampling`) or
    ``permutation`` (the same walks, the standard error from whole rounds, 16 at least:
    :mod:`analyzer.sampling`, the baseline of ``bench/shap_speed.py``)."""
    shap_target_se: float | None = field(default=None, metadata=flag(metavar="X"))
    """Sampling stops once every standard error of a state is at most X, in the scores'
    own units (Q), instead of ``--shap-tolerance`` times their range; a state that cannot
    get there stops at ``--shap-rounds`` (counted in the manifest, flagged per step in
    ``shap_se_reached``)."""
    selection: SelectionRule = field(default_factory=SelectionRule)
    """Which features D* keeps (the paper keeps d, ego_vx, front_vx)."""
    forest: ForestConfig = field(default_factory=ForestConfig)
    """The surrogate random forest."""
    closed_loop_episodes: int = field(default=100, metadata=flag("--episodes"))
    """Seeded closed-loop episodes the forest and the DQN each drive; 0 skips the closed
    loop (and VIPER)."""
    viper: ViperConfig = field(default_factory=ViperConfig)
    """One decision tree by Q-DAgger (:mod:`analyzer.viper`); wherever the closed loop runs."""
    outcomes: str | int = field(
        default="crashes", metadata=flag(parse=outcomes_policy, metavar="crashes|all|none|N")
    )
    """Which steps are branched by replay to see what every action would have led to
    (:mod:`analyzer.pipeline.outcomes`): ``crashes`` (every step of every crashed drive),
    ``all``, ``none``, or ``N`` (the crashes' steps plus N seeded random steps of the other
    drives). Not in the paper."""
    outcome_importance: int = field(default=0, metadata=flag(metavar="K"))
    """Global outcome Shapley values (SVERL's performance game, :mod:`analyzer.sverl`): for
    each coalition of players, K held-out seeded episodes driven by the policy that sees
    only them, and each player's share of the mean return and of the collision rate; 0
    skips it. It costs 2^P x K episodes (P players: exact up to 6, sampled beyond).

    Not in the paper; Beechey, Smith and Simsek (ICML 2023)."""
    scene_shap: str | int = field(
        default="crashes", metadata=flag(parse=scene_shap_policy, metavar="crashes|all|none|N")
    )
    """Which steps get the world-level vehicle game (:mod:`analyzer.scene_game`): each of
    the ``--scene-players`` nearest cars as a player, removed from the replayed world when
    outside a coalition, for any observation type; ``crashes`` (every step of every crashed
    drive), ``all``, ``none``, or ``N`` (the crashes' steps plus N seeded random steps of
    the other drives), as ``--outcomes``. Not in the paper."""
    scene_players: int = field(default=DEFAULT_SCENE_PLAYERS, metadata=flag(metavar="K"))
    """The scene game's players: the K other vehicles nearest the ego (centre distance),
    enumerated exactly (2^K observations a step, K at most 12)."""
    workers: int = field(default=2, metadata=flag(result=False))
    """Threads for SHAP and ingest, processes for the closed loop (2 cores here)."""
    executor: str = field(default="local", metadata=EXECUTOR_FLAG)
    """``local`` (threads and processes here) or ``ray`` (:mod:`analyzer.cluster`); the
    same bytes either way."""
    ray_address: str | None = field(default=None, metadata=RAY_ADDRESS_FLAG)
    """The Ray cluster to join; None starts a local Ray (with ``executor="ray"``)."""
    allow_class: tuple[str, ...] = field(default_factory=tuple, metadata=ALLOW_CLASS_FLAG)
    """Class paths the recording's env config may name beyond highway-env's and
    shapdrive's vehicles and lanes, for the envs the analysis makes (replay, closed loop,
    VIPER, outcome importance): ``--allow-class mypkg.MyVehicle``, repeatable. A recording
    never allows one itself, so one made with ``--allow-class`` needs it again here."""
    timelines: str | int = field(
        default=10, metadata=flag(parse=timelines_policy, metavar="all|none|N", result=False)
    )
    """Which drives get a Rerun timeline, ``timelines/<drive>.rrd``, now: the first N (in
    the steps table's order), ``all`` or ``none``. The others are made from the Parquet
    when first asked for (``shapdrive timeline``, ``view``, the service)."""
    overwrite: bool = field(default=False, metadata=flag(result=False))
    """Replace an existing analysis folder at ``out``."""
    instance: Mapping[str, float] = field(
        default_factory=lambda: dict(PAPER_INSTANCE), metadata=NO_FLAG
    )
    """The state whose tree path Fig. 6 highlights (features it does not name take the
    median recorded value)."""
    faithfulness: FaithfulnessConfig = field(default_factory=FaithfulnessConfig, metadata=NO_FLAG)
    """Deletion/insertion AOPC, AIM, AUM, PGI, PGU (:mod:`analyzer.faithfulness`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "timelines", timelines_policy(self.timelines))
        object.__setattr__(self, "outcomes", outcomes_policy(self.outcomes))
        object.__setattr__(self, "scene_shap", scene_shap_policy(self.scene_shap))
        k = self.scene_players
        if not 1 <= k <= MAX_SCENE_PLAYERS:
            raise ValueError(
                f"--scene-players must be 1 to {MAX_SCENE_PLAYERS}, got {k}"
                + (
                    f": {k} players would cost 2^{k} = {2**k:,} observations and network "
                    f"rows a step, exactly enumerated ({MAX_SCENE_PLAYERS}: "
                    f"{2**MAX_SCENE_PLAYERS:,}); the scene game has no sampling yet"
                    if k > MAX_SCENE_PLAYERS
                    else ""
                )
            )
        target = self.shap_target_se
        if target is not None and not (math.isfinite(target) and target > 0):
            raise ValueError(
                f"--shap-target-se must be a positive number of Q units, got {target}; "
                "e.g. --shap-target-se 0.01"
            )
        if self.outcome_importance < 0:
            raise ValueError(
                f"--outcome-importance must be >= 0 episodes, got {self.outcome_importance}"
            )
        check_executor(self.executor, self.ray_address)

    def flags(self) -> list[str]:
        """The ``shapdrive analyze`` flags of the settings that differ from the defaults,
        so that a message can say how to remake the folder (:func:`infra.flags.changed_flags`).
        Settings no flag reaches (the instance, faithfulness, the forest's other
        parameters) are not listed."""
        return changed_flags(self)

    def id_settings(self) -> JsonObject:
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
            # only when asked for: the ids of analyses without it stay as they were
            **({"outcome_importance": self.outcome_importance} if self.outcome_importance else {}),
            **(
                {"shap_estimator": self.shap_estimator}
                if self.shap_estimator != DEFAULT_SHAP_ESTIMATOR
                else {}
            ),
            **({"shap_target_se": self.shap_target_se} if self.shap_target_se is not None else {}),
            **({"scene_shap": self.scene_shap} if self.scene_shap != "crashes" else {}),
            **(
                {"scene_players": self.scene_players}
                if self.scene_players != DEFAULT_SCENE_PLAYERS
                else {}
            ),
        }

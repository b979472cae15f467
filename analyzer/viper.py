"""VIPER (Bastani, Pu and Solar-Lezama, NeurIPS 2018): one decision tree that *is* the
policy it explains, extracted by Q-weighted DAgger with the DQN as the oracle.

The forest's Fig. 6 shows one of 100 voting trees, a rule that does not decide. The
VIPER tree decides alone: its path for a state is the whole reason for its action.

1. Iteration 1 rolls out the DQN; iteration i > 1 rolls out tree i - 1 (DAgger: the
   states the student visits, not only the teacher's).
2. Every visited state s is labelled with the DQN's action argmax_a Q(s, a) and weighted
   by l(s) = max_a Q(s, a) - min_a Q(s, a): states where the choice matters more weigh
   more (VIPER's Q-DAgger loss bound).
3. Each iteration fits one ``DecisionTreeClassifier`` on all states gathered so far, on
   the selected features D*.
4. The tree kept is the one with the best mean closed-loop return on held-out seeds.

Depth by outcome: the depth cap is a choice of how long a rule may be, and VIPER's goal is
a closed loop like the DQN's. So one tree per depth of :data:`SWEEP_DEPTHS` is fitted on
the final aggregated, Q-weighted dataset D (:class:`Aggregated`, no DAgger rerun per
depth), each is driven, and :func:`choose_depth` picks the smallest depth whose collisions
and return are within the goal's margins of the DQN's (:func:`within_goal`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from analyzer.distill import ForestPolicy
from infra.flags import NO_FLAG, flag
from infra.jsontypes import JsonMapping, JsonObject, as_float, as_int
from infra.seeding import episode_seeds
from recorder.rollout import rollout
from recorder.scenario import make_env

if TYPE_CHECKING:
    import gymnasium as gym
    from sklearn.tree import DecisionTreeClassifier

    from analyzer.forest import FlatForest
    from recorder.qnet import MLP


@dataclass(frozen=True)
class ViperConfig:
    """Q-DAgger's settings. The VIPER paper gives no fixed values for these; these keep
    the extraction short on car-following (docs/scale.md, "Measured behind the code")."""

    enabled: bool = field(default=True, metadata=flag("--viper"))
    """Extract one decision tree by Q-DAgger (VIPER), wherever the closed loop runs."""
    iterations: int = field(default=5, metadata=flag("--viper-iterations"))
    """N: DAgger iterations, one tree each."""
    rollouts: int = field(default=8, metadata=flag("--viper-rollouts"))
    """M: episodes rolled out per iteration."""
    max_depth: int = field(default=6, metadata=flag("--viper-depth"))
    """The tree's depth at most: a rule of at most 6 tests."""
    depth_sweep: bool = field(default=True, metadata=flag("--viper-depth-sweep"))
    """Also fit one tree per depth 2 to 12 on Q-DAgger's final dataset, drive each, and keep
    the smallest within the closed-loop goal."""
    eval_episodes: int = field(default=10, metadata=NO_FLAG)
    """Held-out seeds on which each iteration's tree is driven, to choose the best."""
    start_from_recorded: bool = field(default=True, metadata=NO_FLAG)
    """Start D with the recorded training drives: they are the DQN's own rollouts (with
    ``--epsilon 0``), labelled and weighted like the rest; they lower the tree's
    collisions (docs/scale.md, "Measured behind the code")."""

    def __post_init__(self) -> None:
        for name in ("iterations", "rollouts", "max_depth", "eval_episodes"):
            if getattr(self, name) < 1:
                option = "--viper-" + name.replace("max_", "").replace("_", "-")
                raise ValueError(f"{option} must be >= 1, got {getattr(self, name)}")


SWEEP_DEPTHS = tuple(range(2, 13))
"""The depths of the sweep: 2 (one test under the root) to 12 (the depth of VIPER's Pong
tree, Bastani et al. 2018)."""

COLLISION_POINTS = 0.01
"""VIPER's goal: the tree's collision rate within 1 percentage point of the DQN's."""

RETURN_SHARE = 0.02
"""VIPER's goal: the tree's mean return within 2% of the DQN's."""


class Aggregated(NamedTuple):
    """D after DAgger's last iteration: every state gathered (``x``, on the selected
    features), its DQN label ``y`` and its weight ``w`` = l(s)."""

    x: np.ndarray
    y: np.ndarray
    w: np.ndarray


def collisions_within(rate: float | None, dqn_rate: float | None) -> bool:
    """``|rate - dqn_rate| <= 1 point``: fidelity to the DQN, in both directions (a tree
    that crashes less than the DQN does not imitate it either)."""
    return (
        rate is not None
        and dqn_rate is not None
        and abs(rate - dqn_rate) <= (COLLISION_POINTS + 1e-12)
    )


def return_within(mean: float | None, dqn_mean: float | None) -> bool:
    """``|mean - dqn_mean| <= 2% of |dqn_mean|``."""
    return (
        mean is not None
        and dqn_mean is not None
        and abs(mean - dqn_mean) <= RETURN_SHARE * max(abs(dqn_mean), 1e-12)
    )


def within_goal(drive: JsonMapping, dqn: JsonMapping) -> bool:
    """Both of the goal's closed-loop margins, for one driver's summary against the
    DQN's on the same episodes."""
    return collisions_within(
        driving_number(drive, "collision_rate"), driving_number(dqn, "collision_rate")
    ) and return_within(driving_number(drive, "mean_return"), driving_number(dqn, "mean_return"))


def driving_number(summary: JsonMapping, key: str) -> float | None:
    """``summary[key]``, a number or null (a driver with no episodes)."""
    value = summary[key]
    return None if value is None else as_float(value, key)


def choose_depth(table: Sequence[Mapping[str, object]]) -> int | None:
    """The smallest ``depth`` of the sweep's rows whose ``within_goal`` is true; None when
    no depth is: then no tree of these depths drives like the DQN on these episodes."""
    ok = [as_int(r["depth"], "depth") for r in table if r["within_goal"]]
    return min(ok) if ok else None


def same_tree(a: DecisionTreeClassifier, b: DecisionTreeClassifier) -> bool:
    """Whether two fitted trees are the same tree: same splits, same leaves' values. A
    tree whose depth cap is past the depth it grows to is the tree of any larger cap."""
    ta, tb = a.tree_, b.tree_
    return all(
        np.array_equal(getattr(ta, k), getattr(tb, k))
        for k in ("children_left", "children_right", "feature", "threshold", "value")
    ) and list(a.classes_) == list(b.classes_)


def q_weight(q: np.ndarray) -> np.ndarray:
    """l(s) = max_a Q(s, a) - min_a Q(s, a), for ``q`` ``(n, A)``."""
    weight: np.ndarray = q.max(axis=1) - q.min(axis=1)
    return weight


class OneTree:
    """A fitted ``DecisionTreeClassifier`` in the shape :class:`FlatForest` flattens."""

    def __init__(self, tree: DecisionTreeClassifier) -> None:
        self.estimators_ = [tree]
        self.classes_ = tree.classes_
        self.n_features_in_ = tree.n_features_in_
        self.n_outputs_ = 1
        self.feature_names_in_ = getattr(tree, "feature_names_in_", None)


def flatten(
    tree: DecisionTreeClassifier, features: Sequence[str], actions: Sequence[str]
) -> FlatForest:
    """``tree`` as a one-tree :class:`~analyzer.forest.FlatForest` over ``features``."""
    from analyzer.forest import FlatForest  # its numba kernels are slow to import

    return FlatForest.from_sklearn(
        OneTree(tree), list(features), [actions[c] for c in tree.classes_]
    )


class TreePolicy(ForestPolicy):
    """A flattened tree drives (in memory); reports the DQN's Q for agreement."""

    name = "viper"

    def __init__(self, flat: FlatForest, qnet: MLP, columns: Sequence[int]) -> None:
        self.forest, self.qnet, self.columns = flat, qnet, list(columns)
        self.classes = np.asarray(flat.classes)


def fit_tree(
    x: np.ndarray,
    y: np.ndarray,
    w: np.ndarray | None,
    features: Sequence[str],
    depth: int,
    seed: int,
) -> DecisionTreeClassifier:
    """A ``DecisionTreeClassifier`` with ``feature_names_in_`` (fitted on a DataFrame)."""
    import pandas as pd  # slow to import: only where a tree is fitted
    from sklearn.tree import DecisionTreeClassifier  # slow to import, likewise

    frame = pd.DataFrame(np.asarray(x, dtype=np.float32), columns=list(features))
    return DecisionTreeClassifier(max_depth=depth, random_state=seed).fit(frame, y, sample_weight=w)


def _visit(
    env: gym.Env[np.ndarray, int], policy: _QPolicy | TreePolicy, seeds: Sequence[int], qnet: MLP
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``policy``'s episodes on ``seeds``: the visited states (float32), the DQN's Q-values
    at them, each episode's return and the number of crashes (as a 1-array)."""
    states: list[np.ndarray] = []
    returns, crashes = [], 0
    for seed in seeds:
        ret = 0.0
        for s in rollout(env, policy, seed):
            states.append(s.state)
            ret += s.reward
            crashes += bool(s.crashed)
        returns.append(ret)
    x = np.asarray(states, dtype=np.float32)
    q = qnet.outputs(x).astype(np.float64)
    return x, q, np.asarray(returns), np.asarray([crashes])


@dataclass
class _Dataset:
    """D: every state gathered so far (float32, all features), the DQN's action at it and
    its weight l(s)."""

    xs: list[np.ndarray] = field(default_factory=list)
    ys: list[np.ndarray] = field(default_factory=list)
    ws: list[np.ndarray] = field(default_factory=list)

    def add(self, x: np.ndarray, q: np.ndarray) -> None:
        """Label the states ``x`` with argmax_a Q and weight them by :func:`q_weight`."""
        self.xs.append(x)
        self.ys.append(np.argmax(q, axis=1))
        self.ws.append(q_weight(q))

    def aggregated(self, cols: Sequence[int]) -> Aggregated:
        """D on the selected feature columns ``cols``."""
        X, Y, W = np.concatenate(self.xs), np.concatenate(self.ys), np.concatenate(self.ws)
        return Aggregated(X[:, list(cols)], Y, W)


def _account(
    history: list[JsonObject], best: int, cfg: ViperConfig, held_out: int, recorded: int
) -> JsonObject:
    """The JSON-ready account of the iterations and the choice among them."""
    return {
        "iterations": [*history],
        "chosen_iteration": best + 1,
        "held_out_seeds": held_out,
        "rollouts_per_iteration": cfg.rollouts,
        "max_depth": cfg.max_depth,
        "weighting": "l(s) = max_a Q(s, a) - min_a Q(s, a)",
        "labels": "the DQN's argmax action at every visited state",
        "chosen_by": "mean closed-loop return on the held-out seeds",
        "started_from_recorded_states": recorded,
    }


def extract(
    qnet: MLP,
    env_id: str,
    env_config: JsonMapping,
    columns: Sequence[int],
    features: Sequence[str],
    actions: Sequence[str],
    cfg: ViperConfig,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
    recorded: np.ndarray | None = None,
    allow_classes: tuple[str, ...] = (),
) -> tuple[DecisionTreeClassifier, JsonObject, Aggregated]:
    """Q-DAgger; returns the chosen tree, a JSON-ready account of the iterations, and the
    final aggregated dataset D (for the depth sweep). ``recorded`` states, if given, start
    the dataset; ``allow_classes``: see :func:`recorder.scenario.make_env`.

    Rollout seeds are drawn from the root seed's stream at offsets that the analysis'
    closed-loop episodes (offset 0) never use."""
    env = make_env(env_id, dict(env_config), allow_classes=allow_classes)
    train_seeds = episode_seeds(seed + 7_919, cfg.iterations * cfg.rollouts)
    eval_seeds = episode_seeds(seed + 104_729, cfg.eval_episodes)
    cols = list(columns)
    data = _Dataset()
    history: list[JsonObject] = []
    trees: list[DecisionTreeClassifier] = []
    mean_returns: list[float | None] = []  # each iteration's held_out_mean_return
    final = Aggregated(np.zeros((0, len(cols)), np.float32), np.zeros(0, np.int64), np.zeros(0))
    policy: _QPolicy | TreePolicy = _QPolicy(qnet)
    if recorded is not None and len(recorded):
        # the recorded drives are the DQN's own rollouts: D starts with them
        x0 = np.asarray(recorded, dtype=np.float32)
        data.add(x0, qnet.outputs(x0).astype(np.float64))
    try:
        for it in range(cfg.iterations):
            seeds = train_seeds[it * cfg.rollouts : (it + 1) * cfg.rollouts]
            x, q, _, _ = _visit(env, policy, seeds, qnet)
            data.add(x, q)
            final = data.aggregated(cols)
            tree = fit_tree(final.x, final.y, final.w, features, cfg.max_depth, seed)
            policy = TreePolicy(flatten(tree, features, actions), qnet, cols)
            _, _, returns, crashes = _visit(env, policy, eval_seeds, qnet)
            trees.append(tree)
            mean_returns.append(float(returns.mean()) if len(returns) else None)
            history.append(
                {
                    "iteration": it + 1,
                    "rolled_out": "DQN" if it == 0 else f"tree {it}",
                    "states_added": len(x),
                    "dataset": len(final.y),
                    "depth": int(tree.get_depth()),
                    "leaves": int(tree.get_n_leaves()),
                    "held_out_mean_return": mean_returns[-1],
                    "held_out_collisions": int(crashes[0]),
                }
            )
            if progress:
                progress(it + 1, cfg.iterations)
    finally:
        env.close()
    scores = [r or -np.inf for r in mean_returns]
    best = int(np.argmax(scores))  # the first of equal returns
    n_recorded = 0 if recorded is None else len(recorded)
    return trees[best], _account(history, best, cfg, len(eval_seeds), n_recorded), final


class _QPolicy:
    """The DQN drives, from the analysis' loaded network."""

    name = "dqn"

    def __init__(self, qnet: MLP) -> None:
        self.qnet = qnet

    def reset(self, env: object, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        q = self.qnet.outputs(np.asarray(obs, dtype=np.float32).reshape(-1))
        return int(np.argmax(q)), q


__all__ = [
    "SWEEP_DEPTHS",
    "Aggregated",
    "TreePolicy",
    "ViperConfig",
    "choose_depth",
    "driving_number",
    "extract",
    "fit_tree",
    "flatten",
    "q_weight",
    "same_tree",
    "within_goal",
]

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

What it costs is env steps (the simulator is nearly all of an episode's time), so the
trees of the sweep drive each seed's episode together (:func:`drive_together`): one env
while they agree, a copy of it where they first choose differently. The figures are those
of each tree driving alone, to the bit; only the steps the trees share are not repeated.
And Q-DAgger's episodes of one driver are independent, so :func:`extract` takes a
:data:`Visit` that may spread them over processes.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, cast

import numpy as np

from analyzer.distill import ForestPolicy
from infra.flags import NO_FLAG, flag
from infra.jsontypes import JsonMapping, JsonObject, as_float, as_int
from infra.seeding import episode_seeds
from recorder.evaluate import EpisodeStats, episode_stats, speed_floor
from recorder.rollout import Step, rollout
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


class Visited(NamedTuple):
    """One driver's episodes on a list of seeds: the states it visited (float32, every
    feature, the episodes in seed order), each episode's return, and its crashed steps."""

    x: np.ndarray
    returns: np.ndarray
    crashes: int


Visit = Callable[["FlatForest | None", Sequence[Sequence[int]]], list["Visited"]]
"""``visit(tree, [seeds, ...])``: the flattened tree's episodes (None: the DQN's) on each
list of seeds, one :class:`Visited` a list. An episode depends only on its driver and its
seed, so a visit may run them anywhere (:func:`visit_here`: in this process)."""


def visit_episodes(
    env: gym.Env[np.ndarray, int], policy: _QPolicy | TreePolicy, seeds: Sequence[int]
) -> Visited:
    """``policy``'s episodes on ``seeds``, in ``env``."""
    states: list[np.ndarray] = []
    returns, crashes = [], 0
    for seed in seeds:
        ret = 0.0
        for s in rollout(env, policy, seed):
            states.append(s.state)
            ret += s.reward
            crashes += bool(s.crashed)
        returns.append(ret)
    x = np.asarray(states, dtype=np.float32).reshape(len(states), -1)
    return Visited(x, np.asarray(returns), crashes)


def driver(flat: FlatForest | None, qnet: MLP, columns: Sequence[int]) -> _QPolicy | TreePolicy:
    """The flattened tree on ``columns`` (None: the DQN), reporting the DQN's Q."""
    return _QPolicy(qnet) if flat is None else TreePolicy(flat, qnet, columns)


def visit_here(env: gym.Env[np.ndarray, int], qnet: MLP, columns: Sequence[int]) -> Visit:
    """A :data:`Visit` that drives every episode in ``env``, in this process."""

    def visit(flat: FlatForest | None, groups: Sequence[Sequence[int]]) -> list[Visited]:
        policy = driver(flat, qnet, columns)
        return [visit_episodes(env, policy, seeds) for seeds in groups]

    return visit


def joined(parts: Sequence[Visited]) -> Visited:
    """Visits of consecutive seeds as one visit of all of them."""
    return Visited(
        np.concatenate([p.x for p in parts]),
        np.concatenate([p.returns for p in parts]),
        sum(p.crashes for p in parts),
    )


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
    visit: Visit | None = None,
) -> tuple[DecisionTreeClassifier, JsonObject, Aggregated]:
    """Q-DAgger; returns the chosen tree, a JSON-ready account of the iterations, and the
    final aggregated dataset D (for the depth sweep). ``recorded`` states, if given, start
    the dataset; ``allow_classes``: see :func:`recorder.scenario.make_env`; ``visit``
    drives the episodes (default :func:`visit_here`, in one env of this process).

    Tree i is driven on the held-out seeds and on iteration i + 1's rollout seeds in one
    visit, so that a visit that spreads episodes has 18 to spread, not 8 then 10.

    Rollout seeds are drawn from the root seed's stream at offsets that the analysis'
    closed-loop episodes (offset 0) never use."""
    env = None
    if visit is None:
        env = make_env(env_id, dict(env_config), allow_classes=allow_classes)
        visit = visit_here(env, qnet, columns)
    train_seeds = episode_seeds(seed + 7_919, cfg.iterations * cfg.rollouts)
    eval_seeds = episode_seeds(seed + 104_729, cfg.eval_episodes)
    cols = list(columns)
    data = _Dataset()
    history: list[JsonObject] = []
    trees: list[DecisionTreeClassifier] = []
    mean_returns: list[float | None] = []  # each iteration's held_out_mean_return
    final = Aggregated(np.zeros((0, len(cols)), np.float32), np.zeros(0, np.int64), np.zeros(0))

    def rollout_seeds(it: int) -> list[int]:
        return train_seeds[it * cfg.rollouts : (it + 1) * cfg.rollouts]

    if recorded is not None and len(recorded):
        # the recorded drives are the DQN's own rollouts: D starts with them
        x0 = np.asarray(recorded, dtype=np.float32)
        data.add(x0, qnet.outputs(x0).astype(np.float64))
    try:
        (rolled,) = visit(None, [rollout_seeds(0)])  # iteration 1 rolls out the DQN
        for it in range(cfg.iterations):
            data.add(rolled.x, qnet.outputs(rolled.x).astype(np.float64))
            final = data.aggregated(cols)
            tree = fit_tree(final.x, final.y, final.w, features, cfg.max_depth, seed)
            more = [rollout_seeds(it + 1)] if it + 1 < cfg.iterations else []
            held, *next_rolled = visit(flatten(tree, features, actions), [eval_seeds, *more])
            trees.append(tree)
            returns = held.returns
            mean_returns.append(float(returns.mean()) if len(returns) else None)
            history.append(
                {
                    "iteration": it + 1,
                    "rolled_out": "DQN" if it == 0 else f"tree {it}",
                    "states_added": len(rolled.x),
                    "dataset": len(final.y),
                    "depth": int(tree.get_depth()),
                    "leaves": int(tree.get_n_leaves()),
                    "held_out_mean_return": mean_returns[-1],
                    "held_out_collisions": int(held.crashes),
                }
            )
            rolled = next_rolled[0] if next_rolled else rolled
            if progress:
                progress(it + 1, cfg.iterations)
    finally:
        if env is not None:
            env.close()
    scores = [r or -np.inf for r in mean_returns]
    best = int(np.argmax(scores))  # the first of equal returns
    n_recorded = 0 if recorded is None else len(recorded)
    return trees[best], _account(history, best, cfg, len(eval_seeds), n_recorded), final


# -- the sweep's trees on the same seeds, together ------------------------------------------


def drive_together(
    env: gym.Env[np.ndarray, int],
    trees: Sequence[FlatForest],
    qnet: MLP,
    columns: Sequence[int],
    seeds: Sequence[int],
    action_names: tuple[str, ...] = (),
) -> list[list[EpisodeStats]]:
    """``out[i][j]``: tree i's episode on ``seeds[j]``, as :func:`recorder.evaluate.run_episodes`
    gives it, from one episode a seed that the trees share while they agree.

    An episode's states follow from its seed and its actions alone, so trees that have
    chosen the same actions so far are at the same state. They drive as one; at a state
    where some choose another action, those go on from a ``copy.deepcopy`` of the env made
    before the step (a copy branches a highway-env episode exactly, as
    :mod:`analyzer.replay` relies on), and the steps before it are theirs too."""
    out: list[list[EpisodeStats]] = [[] for _ in trees]
    for seed in seeds:
        for i, stats in enumerate(_together(env, trees, qnet, columns, seed, action_names)):
            out[i].append(stats)
    return out


@dataclass
class _Branch:
    """Trees that chose the same action at every state of an episode so far: the env they
    share (None: the episode's start, from ``reset``), the flat state it is at, and the
    steps that led there."""

    members: list[int]
    env: gym.Env[np.ndarray, int] | None = None
    state: np.ndarray | None = None
    before: list[Step] = field(default_factory=list)
    at: int = 0
    """The step of the branch it came from at which it left it."""


def _together(
    env: gym.Env[np.ndarray, int],
    trees: Sequence[FlatForest],
    qnet: MLP,
    columns: Sequence[int],
    seed: int,
    names: tuple[str, ...],
) -> list[EpisodeStats]:
    """Every tree's episode on ``seed`` (:func:`drive_together`), in tree order."""
    got: dict[int, EpisodeStats] = {}
    todo = [_Branch(list(range(len(trees))))]
    while todo:
        branch = todo.pop()
        here = env if branch.env is None else branch.env
        policy = _Together(trees, branch.members, qnet, columns, here)
        driven = env if branch.state is None else _resumed(here, branch.state)
        steps = list(rollout(driven, policy, seed))
        for fork in policy.forks:
            fork.before = branch.before + steps[: fork.at]
        todo.extend(policy.forks)
        stats = _episode(here, branch.before + steps, seed, names)
        got.update(dict.fromkeys(policy.members, stats))
    return [got[i] for i in range(len(trees))]


class _Together:
    """The trees of a branch drive as one; at a state where some choose another action,
    each such action's trees become a new branch, from a copy of the env before the step."""

    name = "viper"

    def __init__(
        self,
        trees: Sequence[FlatForest],
        members: list[int],
        qnet: MLP,
        columns: Sequence[int],
        env: gym.Env[np.ndarray, int],
    ) -> None:
        self.trees, self.members, self.qnet = trees, members, qnet
        self.columns, self.env = list(columns), env
        self.forks: list[_Branch] = []
        self.steps = 0

    def reset(self, env: object, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        flat = np.asarray(obs, dtype=np.float32).reshape(-1)
        x = flat.astype(np.float64)[self.columns][None, :]
        # as ForestPolicy.act, tree by tree
        chosen = {
            m: int(self.trees[m].classes[int(self.trees[m].predict(x)[0])]) for m in self.members
        }
        action = chosen[self.members[0]]
        for other in dict.fromkeys(a for a in chosen.values() if a != action):
            group = [m for m in self.members if chosen[m] == other]
            self.forks.append(_Branch(group, copy.deepcopy(self.env), flat.copy(), at=self.steps))
        self.members = [m for m in self.members if chosen[m] == action]
        self.steps += 1
        return action, self.qnet.outputs(flat)


class _Resumed:
    """``env`` part-way through an episode, as :func:`recorder.rollout.rollout` drives it:
    ``reset`` hands back the state it is at instead of starting again."""

    def __init__(self, env: gym.Env[np.ndarray, int], state: np.ndarray) -> None:
        self.env, self.state = env, state

    @property
    def unwrapped(self) -> object:
        return self.env.unwrapped

    @property
    def action_space(self) -> object:
        return self.env.action_space

    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict[str, object]]:
        return self.state, {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, object]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward), terminated, truncated, dict(info)


def _resumed(env: gym.Env[np.ndarray, int], state: np.ndarray) -> gym.Env[np.ndarray, int]:
    # rollout reads only reset, step, unwrapped and action_space: a gym.Env to it
    return cast("gym.Env[np.ndarray, int]", _Resumed(env, state))


def _episode(
    env: gym.Env[np.ndarray, int], steps: list[Step], seed: int, names: tuple[str, ...]
) -> EpisodeStats:
    """One episode's figures from its steps and the env it ended in, as
    :func:`recorder.evaluate.run_episodes` makes them (the speed floor from the ego's
    target speeds, the env's rescoring)."""
    rescore = getattr(env.unwrapped, "rescore", None)
    return episode_stats(steps, seed, *speed_floor(env), rescore, names)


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
    "Visit",
    "Visited",
    "choose_depth",
    "drive_together",
    "driver",
    "driving_number",
    "extract",
    "fit_tree",
    "flatten",
    "joined",
    "q_weight",
    "same_tree",
    "visit_episodes",
    "visit_here",
    "within_goal",
]

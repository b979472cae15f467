"""Outcomes by replay, against a tiny deterministic env whose every branch is worked out by
hand, and against the shipped sample's crashed drive; local outcome Shapley values against
a brute force over coalitions."""

from __future__ import annotations

import itertools
from math import factorial

import gymnasium as gym
import numpy as np
import pytest

from analyzer.outcome_shapley import exact_values, local_values, sampled_values
from analyzer.replay import DriveRecord, critical_decision, replay
from analyzer.shapley import MLPShapley
from recorder.qnet import MLP

BRAKE, GO = 0, 1


class BrakeOrGo(gym.Env):
    """A 1-D stop-before-the-wall task. State ``[gap, speed]``; braking takes 2 m/s off the
    speed (not below 0), going keeps it; each step the gap shrinks by the speed and the
    reward is the speed (progress); a gap below 0 is a crash (reward -10, terminated);
    the episode is truncated after ``horizon`` steps."""

    def __init__(self, gap: float = 10.0, speed: float = 3.0, horizon: int = 5) -> None:
        self.observation_space = gym.spaces.Box(-100, 100, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.start, self.horizon = (gap, speed), horizon

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.gap, self.speed = self.start
        self.t = 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([self.gap, self.speed], dtype=np.float32)

    def step(self, action: int):
        if action == BRAKE:
            self.speed = max(self.speed - 2.0, 0.0)
        self.gap -= self.speed
        self.t += 1
        crashed = self.gap < 0
        reward = -10.0 if crashed else self.speed
        return (
            self._obs(),
            reward,
            crashed,
            not crashed and self.t >= self.horizon,
            {"crashed": crashed},
        )


def always_go(obs: np.ndarray) -> int:
    return GO


def recorded(env: gym.Env, actions: list[int], seed: int | None = 0) -> DriveRecord:
    """Drive ``actions`` in ``env`` and record it as the recorder would."""
    obs, _ = env.reset(seed=seed)
    states, rewards, term, trunc, coll = [], [], [], [], []
    for a in actions:
        states.append(obs)
        obs, r, te, tr, info = env.step(a)
        rewards.append(r)
        term.append(te)
        trunc.append(tr)
        coll.append(info["crashed"])
        if te or tr:
            break
    n = len(states)
    return DriveRecord(
        "d",
        seed,
        np.asarray(actions[:n]),
        np.asarray(states, dtype=np.float64),
        np.asarray(term),
        np.asarray(trunc),
        np.asarray(rewards),
        np.asarray(coll),
    )


def test_every_branch_of_the_brake_or_go_task() -> None:
    """Going all the way crashes at step 3 (gaps 7, 4, 1, -2). Worked by hand:
    - step 2 (gap 4, speed 3): braking gives speed 1, gaps 3, 2, 1 to the horizon, return
      1 + 1 + 1 = 3, no crash; going crashes at step 3, return 3 - 10 = -7;
    - step 3 (gap 1, speed 3): braking leaves speed 1 and gap 0, then going crashes at
      step 4 (gap -1), return 1 - 10; going crashes at once, -10;
    so the critical decision is step 2, where only braking avoids the crash."""
    env = BrakeOrGo()
    rec = recorded(env, [GO] * 5)
    assert rec.crashed and len(rec.actions) == 4
    r = replay(env, rec, always_go, gamma=0.5, steps=range(4))
    assert r.exact and r.max_abs_diff == 0.0
    b2, b3 = r.branches[2], r.branches[3]
    assert (b2[BRAKE].return_to_go, b2[BRAKE].crashed, b2[BRAKE].length) == (3.0, False, 3)
    assert b2[BRAKE].discounted_return == pytest.approx(1 + 0.5 + 0.25)
    assert (b2[GO].return_to_go, b2[GO].crash_step) == (-7.0, 3)
    assert b2[GO].discounted_return == pytest.approx(3 - 0.5 * 10)
    assert (b3[BRAKE].return_to_go, b3[BRAKE].crash_step) == (1.0 - 10.0, 4)
    assert (b3[GO].return_to_go, b3[GO].crash_step) == (-10.0, 3)
    # the recorded action's branch is the recording (the drive was greedy)
    for t, bs in r.branches.items():
        assert bs[GO].return_to_go == pytest.approx(rec.rewards[t:].sum())
        assert bs[GO].crashed and bs[GO].crash_step == 3
    crash = critical_decision(rec, r)
    assert (crash.crash_step, crash.critical_step) == (3, 2)
    assert (crash.chosen_action, crash.avoiding_actions) == (GO, (BRAKE,))


def test_a_crash_no_single_deviation_avoids() -> None:
    env = BrakeOrGo(gap=2.0, speed=3.0)  # crashes at step 0 whatever it does
    rec = recorded(env, [GO])
    crash = critical_decision(rec, replay(env, rec, always_go, 0.5, steps=[0]))
    assert crash.critical_step is None and crash.avoiding_actions == ()


def test_a_drive_that_does_not_replay_gets_no_outcomes() -> None:
    env = BrakeOrGo()
    rec = recorded(env, [GO] * 5)
    moved = DriveRecord(
        rec.drive,
        rec.seed,
        rec.actions,
        rec.states + np.array([[0, 0], [0, 0], [0.5, 0], [0, 0]]),
        rec.terminated,
        rec.truncated,
        rec.rewards,
        rec.collision,
    )
    r = replay(env, moved, always_go, 0.5, steps=range(4))
    assert r.status == "diverged at step 2" and r.branches == {}
    flags = DriveRecord(
        *[getattr(rec, f) for f in ("drive", "seed", "actions", "states")],
        np.zeros(4, bool),
        rec.truncated,
        rec.rewards,
        rec.collision,
    )
    assert replay(env, flags, always_go, 0.5).status == "diverged at step 3"
    no_seed = recorded(env, [GO] * 5, seed=None)
    assert replay(env, no_seed, always_go, 0.5).status.startswith("not replayable")


def test_the_samples_crashed_drive_replays_and_branches() -> None:
    """The shipped sample's one crashed drive: it replays exactly, the recorded action's
    branch is the recording, and only braking (Slower or Idle) at step 0 avoids it."""
    from analyzer.ingest import load
    from analyzer.pipeline.outcomes import drive_records
    from recorder.qnet import load_qnet
    from recorder.scenario import make_env
    from tests.conftest import DATA

    ds = load([DATA / "drives" / "sample.mcap"])
    records = drive_records(ds, ds.states())
    (rec,) = [r for r in records.values() if r.crashed]
    qnet = load_qnet(DATA / "models" / "dqn_paper.zip").qnet

    def greedy(obs: np.ndarray) -> int:
        return int(np.argmax(qnet.outputs(obs)))

    r = replay(make_env(ds.spec.env_id, ds.env_config), rec, greedy, 0.5, range(len(rec.actions)))
    assert r.exact
    for t, bs in r.branches.items():
        mine = bs[int(rec.actions[t])]
        assert mine.return_to_go == pytest.approx(rec.rewards[t:].sum(), abs=1e-9)
        assert mine.crashed and mine.crash_step == len(rec.actions) - 1
    crash = critical_decision(rec, r)
    assert crash.critical_step == 0
    assert [ds.actions[a] for a in crash.avoiding_actions] == ["Slower", "Idle"]


# -- local outcome Shapley ------------------------------------------------------------------


def brute_force_outcome(net: MLP, x: np.ndarray, bg: np.ndarray, outcome: np.ndarray):
    """The game u(C) = outcome[argmax_a sum_b w_b Q_a(x_C, z_b)] and its Shapley values,
    from the definitions, in float64."""
    layers = net.linears()
    m = len(x)

    def q(z: np.ndarray) -> np.ndarray:
        h = z
        for i, lay in enumerate(layers):
            h = h @ lay.weight.astype(np.float64).T + lay.bias.astype(np.float64)
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        return h

    def u(c: tuple[int, ...]) -> float:
        mixed = bg.copy()
        mixed[:, list(c)] = x[list(c)]
        return float(outcome[int(np.argmax(q(mixed).mean(axis=0)))])

    phi = np.zeros(m)
    for i in range(m):
        rest = [j for j in range(m) if j != i]
        for size in range(m):
            for c in itertools.combinations(rest, size):
                w = factorial(size) * factorial(m - size - 1) / factorial(m)
                phi[i] += w * (u((*c, i)) - u(c))
    return phi, u(tuple(range(m))) - u(())


@pytest.mark.slow  # a brute force over every coalition
def test_local_outcome_values_against_a_brute_force() -> None:
    net = MLP((4, 16, 16, 3), seed=4)
    rng = np.random.default_rng(5)
    bg = rng.normal(size=(12, 4)).astype(np.float32).astype(np.float64)
    x = rng.normal(size=(6, 4)).astype(np.float32).astype(np.float64)
    outcome = rng.normal(size=(6, 3))
    v = MLPShapley(net.linears(), bg, dtype=np.float64).coalition_values(x)
    ours = local_values(v, outcome)
    changed = 0
    for i in range(len(x)):
        want, total = brute_force_outcome(net, x[i], bg, outcome[i])
        np.testing.assert_allclose(ours[i], want, atol=1e-12)
        assert abs(ours[i].sum() - total) < 1e-9  # efficiency
        changed += total != 0
    assert changed  # the games are not all trivial


def test_coalition_values_of_groups_are_the_groups_game() -> None:
    net = MLP((4, 8, 2), seed=6)
    rng = np.random.default_rng(7)
    bg, x = rng.normal(size=(5, 4)), rng.normal(size=(3, 4))
    ex = MLPShapley(net.linears(), bg, dtype=np.float64)
    groups = [[0, 2], [1], [3]]
    v = ex.coalition_values(x, groups)
    from analyzer.shapley import shapley_matrix

    np.testing.assert_allclose(
        np.einsum("mk,nka->nam", shapley_matrix(3), v),
        ex.explain_groups(x, groups).values,
        atol=1e-12,
    )


def test_sampled_game_values_cover_the_exact_ones() -> None:
    rng = np.random.default_rng(8)
    weights = rng.normal(size=6)
    pairs = rng.normal(size=(6, 6))

    def game(masks: np.ndarray) -> np.ndarray:
        m = masks.astype(float)
        return m @ weights + np.einsum("ki,ij,kj->k", m, np.triu(pairs, 1), m)

    exact = exact_values(game, 6)
    s = sampled_values(game, 6, rounds=64, seed=0)
    assert (
        abs(s.values.sum() - (game(np.ones((1, 6), bool)) - game(np.zeros((1, 6), bool)))[0]) < 1e-9
    )
    assert np.all(np.abs(s.values - exact) <= 4 * s.se + 1e-12) and (s.se > 0).all()

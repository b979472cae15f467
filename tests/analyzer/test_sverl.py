"""SVERL's performance game (analyzer.sverl): every v(C) and Shapley value of a tiny
deterministic task worked out by hand, efficiency, the players constant on the background
shared to the bit, and the sampled values covering the exact ones within their SE."""

from __future__ import annotations

import numpy as np
import pytest

from analyzer import sverl
from analyzer.outcome_shapley import exact_values
from analyzer.sampling import t_correction
from analyzer.shapley import MLPShapley
from recorder.qnet import MLP
from tests.analyzer.test_replay import BrakeOrGo

GAP, SPEED, LANE = 0, 1, 2


class LaneBrakeOrGo(BrakeOrGo):
    """The brake-or-go task with the start gap set by the seed (10 m for an even seed, 6 m
    for an odd one, speed 3 m/s) and a third observation, the lane, always 0."""

    def __init__(self) -> None:
        super().__init__()
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(-100, 100, (3,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.start = (10.0 if (seed or 0) % 2 == 0 else 6.0, 3.0)
        return super().reset(seed=seed, options=options)

    def _obs(self) -> np.ndarray:
        return np.array([self.gap, self.speed, 0.0], dtype=np.float32)


def hand_net() -> MLP:
    """Q(brake) - Q(go) = speed - gap / 2 + 5 lane + 1/4, Q(go) = 0: brake when the gap is
    short for the speed. Linear where it is queried (every input >= 0, the ReLU is the
    identity there), so v_a(C; s) = Q_a(s_C, mean background)."""
    net = MLP((3, 3, 2))
    first, last = net.linears()
    first.weight[:] = np.eye(3)
    first.bias[:] = 0.0
    last.weight[:] = [[-0.5, 1.0, 5.0], [0.0, 0.0, 0.0]]
    last.bias[:] = [0.25, 0.0]
    return net


# The background: gaps 1 and 4 m weighted 2:1 (mean 2 m), speed 0, lane 0; so speed and
# lane are constant on it.
BACKGROUND = np.array([[1.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
WEIGHTS = np.array([2.0, 1.0])
SEEDS = (0, 1)

# Worked by hand (brake iff speed - gap / 2 + 1/4 > 0, with what C does not see taken from
# the background's mean: gap 2, speed 0):
# - all (the DQN). Seed 0, gap 10: go, go, brake at gap 4 (speed 1), go, brake at gap 2:
#   rewards 3 + 3 + 1 + 1 + 0 = 8, no crash. Seed 1, gap 6: brake at once (speed 1), go,
#   go, go, brake at gap 2: 1 + 1 + 1 + 1 + 0 = 4.
# - none: go always (-1/2 + 1/4 < 0). Seed 0: gaps 7, 4, 1, -2: 3 + 3 + 3 - 10 = -1, a
#   crash; seed 1: gaps 3, 0, -3: 3 + 3 - 10 = -4, a crash.
# - {gap} (speed 0): go while gap > 1/2. Seed 0 as none: -1. Seed 1: at gap 0 it brakes,
#   too late (speed 1, gap -1): 3 + 3 - 10 = -4. Both crash.
# - {speed} (gap 2): brake at speed 3 and at speed 1, then go at speed 0: 1 + 0 + 0 + 0 +
#   0 = 1 on both seeds, no crash.
# The lane is 0 everywhere, as on the background: seeing it changes nothing.
RETURNS = {(): (-1, -4), (GAP,): (-1, -4), (SPEED,): (1, 1), (GAP, SPEED): (8, 4)}
CRASHES = {(): (1, 1), (GAP,): (1, 1), (SPEED,): (0, 0), (GAP, SPEED): (0, 0)}
MEMBERS = [[GAP], [SPEED], [LANE]]


def bits(players: tuple[int, ...]) -> int:
    return sum(1 << i for i in players)


def driver(env, net, log: list[int] | None = None):
    def drive(coalitions: list[sverl.Coalition]) -> list[sverl.CoalitionEpisodes]:
        if log is not None:
            log.extend(c.coalition for c in coalitions)
        return [
            sverl.coalition_episodes(
                env, net, BACKGROUND, WEIGHTS, c.mask, SEEDS, c.coalition, c.watch
            )
            for c in coalitions
        ]

    return drive


@pytest.fixture(scope="module")
def game():
    env, net, log = LaneBrakeOrGo(), hand_net(), []
    needed = sverl.coalitions_needed(3, 16, 0)
    results, shared = sverl.drive_game(needed, MEMBERS, BACKGROUND, driver(env, net, log))
    return env, net, log, needed, results, shared


def test_every_coalition_drives_as_worked_by_hand(game) -> None:
    _, _, _, needed, results, _ = game
    assert needed == list(range(8))
    for players, want in RETURNS.items():
        for lane in ((), (LANE,)):
            r = results[bits(players + lane)]
            assert r.returns.tolist() == list(want), (players, lane)
            assert r.crashed.tolist() == [bool(c) for c in CRASHES[players]], (players, lane)
    assert results[bits((GAP, SPEED, LANE))].agreement == 1.0  # seeing all is the DQN
    assert results[bits((GAP, SPEED))].lengths.tolist() == [5, 5]


def test_the_values_are_worked_out_by_hand(game) -> None:
    """v(C), mean of the two seeds: none -2.5, {gap} -2.5, {speed} 1, both 6. So the
    return values are gap (0 + 5) / 2 = 2.5 and speed (3.5 + 8.5) / 2 = 6; the collision
    values gap (0 + 0) / 2 = 0 and speed (-1 - 1) / 2 = -1; the lane 0 in both. Seed by
    seed the return values are (3.5, 5.5) and (1.5, 6.5), whose spread is the episode SE."""
    *_, results, _ = game
    ret = sverl.performance_values({c: r.returns for c, r in results.items()}, 3, 16, 0)
    np.testing.assert_allclose(ret.values, [2.5, 6.0, 0.0], atol=1e-12)
    assert (ret.v_all, ret.v_empty) == (6.0, -2.5)
    assert ret.values.sum() == pytest.approx(ret.v_all - ret.v_empty, abs=1e-12)  # efficiency
    assert ret.values[LANE] == 0.0 and (ret.se == 0).all() and ret.method.startswith("exact")
    c = t_correction(1) / np.sqrt(2)
    np.testing.assert_allclose(
        ret.episode_se,
        [np.std([3.5, 1.5], ddof=1) * c, np.std([5.5, 6.5], ddof=1) * c, 0.0],
        atol=1e-12,
    )
    crash = sverl.performance_values(
        {c: r.crashed.astype(float) for c, r in results.items()}, 3, 16, 0
    )
    np.testing.assert_allclose(crash.values, [0.0, -1.0, 0.0], atol=1e-12)
    assert crash.values.sum() == pytest.approx(crash.v_all - crash.v_empty)


def test_the_constant_lane_is_shared_and_speed_is_not(game) -> None:
    """The lane is constant on the background and stays 0: C + lane shares C's episodes;
    the speed is constant (0) on the background too, but the drives leave it (3 m/s), so
    the coalitions with it are driven; the shared episodes are those a drive gives."""
    env, net, log, _, results, shared = game
    assert set(sverl.constant_players(BACKGROUND, MEMBERS)) == {SPEED, LANE}
    lane = 1 << LANE
    assert shared == {c | lane: c for c in range(4)}
    assert sorted(log) == list(range(4))  # 4 of the 8 driven
    for c, b in shared.items():
        again = driver(env, net)([sverl.Coalition(c, sverl.feature_mask(c, MEMBERS, 3), {})])
        assert again[0].returns.tolist() == results[b].returns.tolist()
        assert again[0].agreement == results[b].agreement


def test_coalition_policies_are_the_shap_values_value_function(paper_model) -> None:
    """pi_C on the sample's states and a recorded background is argmax_a of
    MLPShapley.coalition_values (Eq. 9, what the SHAP values are made of), for every C."""
    from analyzer.ingest import load
    from recorder.qnet import load_qnet
    from tests.conftest import DATA

    x = load([DATA / "drives" / "sample.mcap"]).states()
    rng = np.random.default_rng(1)
    bg, states = x[rng.choice(len(x), 30, replace=False)], x[rng.choice(len(x), 40)]
    w = rng.uniform(0.5, 2.0, len(bg))
    qnet = load_qnet(paper_model).qnet
    v = MLPShapley(qnet.linears(), bg, w).coalition_values(states)
    members = [[j] for j in range(x.shape[1])]
    for c in range(2 ** x.shape[1]):
        pi = sverl.CoalitionPolicy(qnet, bg, w, sverl.feature_mask(c, members, x.shape[1]))
        got = [pi.act(s)[0] for s in states.astype(np.float32)]
        assert got == np.argmax(v[:, c], axis=1).tolist(), c


def test_groups_are_players_with_their_features() -> None:
    members = [[0, 2], [1], [3, 4]]
    assert sverl.feature_mask(0b101, members, 5) == (True, False, True, True, True)
    assert sverl.feature_mask(0, members, 5) == (False,) * 5
    bg = np.array([[1.0, 2.0, 3.0, 0.0, 0.0], [1.0, 5.0, 3.0, 0.0, 0.0]])
    assert sverl.constant_players(bg, members) == {0: (0, 2), 2: (3, 4)}


def test_the_sampled_path_covers_the_exact_values() -> None:
    """Beyond 6 players the values are sampled over the coalitions the permutations visit
    (only those are given: a coalition outside them would be a KeyError); they sum to
    v(all) - v(empty) exactly and cover the exact values (all 2^8 coalitions) within 4
    standard errors."""
    p, k = 8, 4
    rng = np.random.default_rng(3)
    weights, pairs = rng.normal(size=p), np.triu(rng.normal(size=(p, p)), 1)
    noise = rng.normal(scale=0.1, size=(2**p, k))

    def outcome(c: int) -> np.ndarray:
        m = np.array([c >> i & 1 for i in range(p)], float)
        return m @ weights + m @ pairs @ m + noise[c]

    assert sverl.coalitions_needed(sverl.EXACT_PLAYERS, 16, 0) == list(range(64))  # exact
    needed = sverl.coalitions_needed(p, 16, 0)
    assert 0 in needed and 2**p - 1 in needed and len(needed) < 2**p
    s = sverl.performance_values({c: outcome(c) for c in needed}, p, 16, 0)
    assert s.method.startswith("sampled") and (s.se > 0).all()
    assert s.values.sum() == pytest.approx(s.v_all - s.v_empty, abs=1e-9)
    table = np.array([outcome(c).mean() for c in range(2**p)])
    exact = exact_values(lambda masks: table[(masks * (1 << np.arange(p))).sum(1)], p)
    assert np.all(np.abs(s.values - exact) <= 4 * s.se)
    assert np.isfinite(s.episode_se).all() and (s.episode_se > 0).all()

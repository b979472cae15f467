"""Smoke training with a tiny budget; seeded determinism; the files it writes."""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from recorder.envs.car_following import ENV_ID
from recorder.qnet import load_qnet
from recorder.train import TRAINING_LOG_COLUMNS, TrainConfig, train


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    out = tmp_path_factory.mktemp("train")
    cfg = TrainConfig(total_timesteps=300, seed=7)
    a = train(cfg, out / "a.zip").model
    b = train(cfg, out / "b.zip").model
    return a, b


@pytest.mark.slow  # trains DQNs
def test_writes_model_log_and_figure(two_runs: tuple[Path, Path]) -> None:
    a, _ = two_runs
    assert a.is_file() and a.with_suffix(".png").stat().st_size > 1000
    with open(a.with_suffix(".csv")) as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TRAINING_LOG_COLUMNS
    assert len(rows) > 1
    steps = [int(r[1]) for r in rows[1:]]
    assert steps == sorted(steps) and steps[-1] <= 300
    assert {r[4] for r in rows[1:]} <= {"0", "1"}
    assert not list(a.parent.glob("tmp*")), "no temporary files may remain"


@pytest.mark.slow  # trains DQNs
def test_table_one_hyperparameters(two_runs: tuple[Path, Path]) -> None:
    from stable_baselines3 import DQN

    model = DQN.load(two_runs[0], device="cpu")  # our own file: SB3's loader is fine here
    assert model.gamma == 0.5
    assert model.learning_rate == 2e-4
    assert model.target_update_interval == 50
    assert model.batch_size == 64 and model.buffer_size == 15_000 and model.learning_starts == 50
    layers = [m for m in model.q_net.q_net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in layers] == [(5, 64), (64, 64), (64, 3)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in model.q_net.q_net) == 2


@pytest.mark.slow  # trains DQNs
def test_safe_loader_matches_sb3(two_runs: tuple[Path, Path]) -> None:
    from stable_baselines3 import DQN

    sb3 = DQN.load(two_runs[0], device="cpu")
    ours = load_qnet(two_runs[0])
    assert ours.meta["env_config"]["reward"] == "paper"
    obs = np.random.default_rng(0).uniform([0, 0, -1, 0, -1], [100, 30, 1, 30, 1], (256, 5))
    obs = obs.astype(np.float32)
    with torch.no_grad():
        want = sb3.q_net(torch.as_tensor(obs)).numpy()
    # different summation order than the GEMM: float32 rounding on sums of size ~100
    np.testing.assert_allclose(ours.qnet.outputs(obs), want, atol=1e-5, rtol=1e-5)
    actions, _ = sb3.predict(obs, deterministic=True)
    np.testing.assert_array_equal(np.argmax(want, axis=1), actions)


@pytest.mark.slow  # trains DQNs
def test_same_seed_same_weights_and_actions(two_runs: tuple[Path, Path]) -> None:
    a, b = (load_qnet(p).qnet for p in two_runs)
    for la, lb in zip(a.linears(), b.linears(), strict=True):
        assert np.array_equal(la.weight, lb.weight) and np.array_equal(la.bias, lb.bias)
    env = gym.make(ENV_ID)
    for model in (a, b):
        obs, _ = env.reset(seed=3)
        acts = []
        for _ in range(15):
            act = int(np.argmax(model.outputs(obs)))
            acts.append(act)
            obs, _, term, trunc, _ = env.step(act)
            if term or trunc:
                break
        model.actions = acts  # type: ignore[attr-defined]
    assert a.actions == b.actions  # type: ignore[attr-defined]


@pytest.mark.slow  # trains DQNs
def test_different_seed_different_weights(tmp_path: Path, two_runs: tuple[Path, Path]) -> None:
    c = train(TrainConfig(total_timesteps=100, seed=8, n_envs=1), tmp_path / "c.zip").model
    w_a = load_qnet(two_runs[0]).qnet.linears()[0].weight
    w_c = load_qnet(c).qnet.linears()[0].weight
    assert not np.array_equal(w_a, w_c)


def test_bad_train_config() -> None:
    with pytest.raises(ValueError, match="unknown reward"):
        TrainConfig(reward="nope")
    with pytest.raises(ValueError, match="total_timesteps"):
        TrainConfig(total_timesteps=0)


def test_out_must_be_zip(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.zip"):
        train(TrainConfig(total_timesteps=10), tmp_path / "model.pt")


@pytest.mark.slow  # trains QR-DQN, PPO and A2C models
@pytest.mark.parametrize("algo", ["qrdqn", "ppo", "a2c"])
def test_other_algorithms_train_with_their_documented_settings(tmp_path: Path, algo: str) -> None:
    """``--algo``: the settings recorder/train.py documents, in a zip shapdrive loads and
    acts by as SB3 does."""
    import sb3_contrib
    import stable_baselines3 as sb3

    from recorder.qnet import load_policy

    cfg = TrainConfig(algo=algo, total_timesteps=160, seed=1, n_envs=1)
    path = train(cfg, tmp_path / f"{algo}.zip").model
    cls = {"qrdqn": sb3_contrib.QRDQN, "ppo": sb3.PPO, "a2c": sb3.A2C}[algo]
    model = cls.load(path, device="cpu")  # our own file: SB3's loader is fine here
    net, z = load_policy(path)
    assert z.algo == algo and z.meta["shapdrive_train_config"]["algo"] == algo
    if algo == "qrdqn":
        assert model.gamma == 0.5 and model.learning_rate == 2e-4
        assert model.target_update_interval == 50 and net.scores.sizes == (5, 64, 64, 3)
        assert net.scores.activation == "relu"
    else:
        assert model.gamma == 0.8
        assert model.learning_rate == (5e-4 if algo == "ppo" else 7e-4)
        assert net.scores.sizes == (5, 256, 256, 3) and net.value is not None
        assert net.value.sizes == (5, 256, 256, 1) and net.scores.activation == "tanh"
        if algo == "ppo":
            assert model.n_steps == 768 and model.batch_size == 64 and model.n_epochs == 10
    obs = np.random.default_rng(0).uniform([0, 0, -1, 0, -1], [100, 30, 1, 30, 1], (256, 5))
    want, _ = model.predict(obs.astype(np.float32), deterministic=True)
    assert np.array_equal(net.greedy(obs.astype(np.float32)), want)


def test_unknown_algo() -> None:
    with pytest.raises(ValueError, match="unknown algo 'sac'"):
        TrainConfig(algo="sac")

"""Every supported algorithm's zip loads without unpickling and computes what SB3 computes;
every unsupported one is refused with a message naming what is supported.

The models are trained here by plain SB3 and sb3-contrib (which may unpickle: the test
wrote the files) on highway-env's Kinematics observation, a few hundred steps each.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from recorder.qnet import ModelFileError, load_policy, load_qnet
from recorder.sb3_zip import read_zip

ENV = "highway-fast-v0"
CASES = [
    ("dqn", "ReLU"),
    ("dqn", "Tanh"),
    ("qrdqn", "ReLU"),
    ("qrdqn", "ELU"),
    ("ppo", "Tanh"),
    ("ppo", "ReLU"),
    ("a2c", "Tanh"),
    ("a2c", "LeakyReLU"),
]


def _algo_class(algo: str):  # type: ignore[no-untyped-def]
    import sb3_contrib
    import stable_baselines3 as sb3

    return {"dqn": sb3.DQN, "qrdqn": sb3_contrib.QRDQN, "ppo": sb3.PPO, "a2c": sb3.A2C}[algo]


def train(algo: str, activation: str, path: Path, steps: int = 160, **kwargs) -> Path:  # type: ignore[no-untyped-def]
    import highway_env  # noqa: F401  (registers its envs)

    env = gym.make(ENV)
    policy_kwargs = {
        "activation_fn": getattr(torch.nn, activation),
        **kwargs.pop("policy_kwargs", {}),
    }
    extra = {
        "dqn": {"learning_starts": 32, "buffer_size": 1000},
        "qrdqn": {"learning_starts": 32, "buffer_size": 1000},
        "ppo": {"n_steps": 64, "batch_size": 32, "n_epochs": 2},
        "a2c": {"n_steps": 8},
    }[algo]
    model = _algo_class(algo)(
        "MlpPolicy", env, seed=0, policy_kwargs=policy_kwargs, **extra, **kwargs
    )
    model.learn(steps)
    model.save(path)
    env.close()
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], Path]:
    out = tmp_path_factory.mktemp("sb3")
    arch = {"ppo": {"net_arch": {"pi": [32, 16], "vf": [24]}}, "qrdqn": {"n_quantiles": 9}}
    return {
        (algo, act): train(
            algo,
            act,
            out / f"{algo}_{act}.zip",
            policy_kwargs=arch.get(algo, {}) if act != "Tanh" else {},
        )
        for algo, act in CASES
    }


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    """Observations of a few drives, flattened, and random states around them."""
    import highway_env  # noqa: F401

    env = gym.make(ENV)
    rows = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(15):
            rows.append(obs.ravel())
            obs, _, done, trunc, _ = env.step(env.action_space.sample())
            if done or trunc:
                break
    env.close()
    real = np.asarray(rows, dtype=np.float32)
    rng = np.random.default_rng(0)
    noise = real[rng.integers(0, len(real), 400)] + rng.normal(0, 0.3, (400, real.shape[1]))
    return np.concatenate([real, noise.astype(np.float32)])


@pytest.mark.slow  # trains a model of each case (the models fixture)
@pytest.mark.parametrize(("algo", "activation"), CASES)
def test_greedy_action_and_outputs_equal_sb3(models, states, algo: str, activation: str) -> None:
    path = models[(algo, activation)]
    net, z = load_policy(path)
    assert (net.algo, z.algo) == (algo, algo)
    assert net.scores.activation == z.activation
    sb3 = _algo_class(algo).load(path, device="cpu")  # unpickles: this test wrote the file
    want, _ = sb3.predict(states.reshape(len(states), 5, 5), deterministic=True)
    assert np.array_equal(net.greedy(states), want)
    t = torch.as_tensor(states.reshape(len(states), 5, 5))
    with torch.no_grad():
        if algo == "dqn":
            ref = sb3.policy.q_net(t).numpy()
        elif algo == "qrdqn":
            quantiles = sb3.policy.quantile_net(t)
            ref = quantiles.mean(1).numpy()
            np.testing.assert_allclose(
                net.quantile_spread(states), quantiles.std(1, unbiased=False).numpy(), atol=1e-5
            )
        else:
            features = sb3.policy.extract_features(t)
            pi, vf = sb3.policy.mlp_extractor(features)
            ref = np.concatenate(
                [sb3.policy.action_net(pi).numpy(), sb3.policy.value_net(vf).numpy()], axis=1
            )
            probs = sb3.policy.get_distribution(t).distribution.probs.numpy()
            np.testing.assert_allclose(net.probabilities(states), probs, atol=1e-6)
    np.testing.assert_allclose(net.explained(states), ref, atol=2e-5, rtol=1e-5)


@pytest.mark.slow  # trains a model of each case (the models fixture)
def test_defaults_follow_sb3(models) -> None:
    """A PPO or A2C zip that names no activation is Tanh (SB3's ActorCriticPolicy default),
    and LeakyReLU is not read as ReLU."""
    assert read_zip(models[("a2c", "LeakyReLU")]).activation == "leaky_relu"
    p = models[("a2c", "Tanh")]
    with zipfile.ZipFile(p) as z:
        data = json.loads(z.read("data"))
    data["policy_kwargs"].pop("activation_fn")
    bare = p.with_name("bare.zip")
    _rewrite(p, bare, data=data)
    assert read_zip(bare).activation == "tanh"


@pytest.mark.slow  # trains a model of each case (the models fixture)
def test_load_qnet_gives_the_action_scores(models) -> None:
    m = load_qnet(models[("qrdqn", "ELU")])
    assert m.qnet.activation == "elu" and m.qnet.sizes[-1] == 5 and m.gamma == 0.99
    ppo = load_qnet(models[("ppo", "Tanh")])
    assert ppo.qnet is ppo.policy.scores and ppo.policy.value is not None


def _rewrite(src: Path, dst: Path, *, data: dict | None = None, state: dict | None = None) -> Path:
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for name in a.namelist():
            blob = a.read(name)
            if name == "data" and data is not None:
                blob = json.dumps(data).encode()
            if name == "policy.pth" and state is not None:
                buf = io.BytesIO()
                torch.save({k: torch.as_tensor(v) for k, v in state.items()}, buf)
                blob = buf.getvalue()
            b.writestr(name, blob)
    return dst


@pytest.mark.slow  # trains a model of each case (the models fixture)
def test_weights_that_do_not_match_the_architecture(models, tmp_path: Path) -> None:
    p = models[("ppo", "ReLU")]
    z = read_zip(p)
    state = dict(z.state)
    state["mlp_extractor.policy_net.2.weight"] = torch.zeros(16, 31)
    with pytest.raises(ModelFileError, match="do not chain"):
        load_policy(_rewrite(p, tmp_path / "chain.zip", state=state))
    data = dict(z.data)
    data["policy_kwargs"] = {**data["policy_kwargs"], "net_arch": {"pi": [64, 64], "vf": [24]}}
    with pytest.raises(ModelFileError, match="do not match its architecture"):
        load_policy(_rewrite(p, tmp_path / "arch.zip", data=data))
    q = models[("qrdqn", "ReLU")]
    zq = read_zip(q)
    state = dict(zq.state)
    state["quantile_net.quantile_net.4.weight"] = state["quantile_net.quantile_net.4.weight"][:-1]
    state["quantile_net.quantile_net.4.bias"] = state["quantile_net.quantile_net.4.bias"][:-1]
    with pytest.raises(ModelFileError, match="not n_quantiles"):
        load_policy(_rewrite(q, tmp_path / "quant.zip", state=state))


@pytest.mark.slow  # trains a model of each case (the models fixture)
@pytest.mark.parametrize("bad", ["x", {}, [9], float("inf"), -3, "99999999999", None])
def test_a_bad_n_quantiles_is_refused(models, tmp_path: Path, bad: object) -> None:
    """Issue 35: n_quantiles of the wrong type or value is the loader's error, not a
    TypeError or OverflowError traceback."""
    q = models[("qrdqn", "ReLU")]
    data = dict(read_zip(q).data)
    data["n_quantiles"] = bad
    data["policy_kwargs"] = {**data["policy_kwargs"], "n_quantiles": bad}
    with pytest.raises(ModelFileError, match="not n_quantiles"):
        load_policy(_rewrite(q, tmp_path / "quantiles.zip", data=data))


@pytest.mark.slow  # trains a model of each case (the models fixture)
def test_unknown_activation_names_the_supported_ones(models, tmp_path: Path) -> None:
    p = models[("dqn", "ReLU")]
    data = dict(read_zip(p).data)
    data["policy_kwargs"] = {
        **data["policy_kwargs"],
        "activation_fn": "<class 'torch.nn.modules.activation.Softsign'>",
    }
    with pytest.raises(ModelFileError, match=r"Softsign.*supported: ReLU, Tanh, ELU"):
        load_policy(_rewrite(p, tmp_path / "softsign.zip", data=data))


class _Image(gym.Env):
    observation_space = gym.spaces.Box(0, 255, (36, 36, 1), np.uint8)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):  # type: ignore[no-untyped-def]
        return self.observation_space.sample(), 0.0, False, False, {}


class _Dict(_Image):
    observation_space = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (3,), np.float32)})


def test_unsupported_policies_are_refused(tmp_path: Path) -> None:
    import stable_baselines3 as sb3
    from sb3_contrib import RecurrentPPO

    cases = [
        (sb3.PPO("MlpPolicy", "Pendulum-v1", n_steps=16, batch_size=16), "Box action space"),
        (sb3.DQN("CnnPolicy", _Image(), buffer_size=10), "CNN policy"),
        (sb3.PPO("MultiInputPolicy", _Dict(), n_steps=16, batch_size=16), "multi-input"),
        (RecurrentPPO("MlpLstmPolicy", "CartPole-v1", n_steps=16), "recurrent policy"),
        (sb3.SAC("MlpPolicy", "Pendulum-v1", buffer_size=10), "does not know"),
    ]
    for i, (model, message) in enumerate(cases):
        path = tmp_path / f"{i}.zip"
        model.save(path)
        with pytest.raises(ModelFileError, match=message) as e:
            load_policy(path)
        assert "Supported: stable-baselines3 DQN, PPO and A2C" in str(e.value)

"""recorder.policy_code: a user's own feature extractor, found only in the code the user
passed, built as SB3 builds it from the zip's JSON and tensors, and acting as SB3's own
``PPO.load``/``DQN.load`` (run here on files these tests wrote) predicts."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from recorder.policy_code import PolicyCodeError, build_policy, load_modules
from recorder.sb3_zip import ModelFileError, read_zip

CODE = Path(__file__).resolve().parents[1] / "data" / "policy_code"
MYEXT = CODE / "myext.py"


def _train(algo: str, out: Path) -> Path:
    from stable_baselines3 import DQN, PPO

    (ext,) = load_modules([MYEXT])
    kwargs = {
        "features_extractor_class": ext.Ext,
        "features_extractor_kwargs": {"features_dim": 8, "hidden": 16},
        "net_arch": [16],
    }
    if algo == "ppo":
        model = PPO(
            "MlpPolicy",
            "CartPole-v1",
            n_steps=64,
            batch_size=32,
            n_epochs=1,
            policy_kwargs=kwargs,
            seed=0,
        )
    else:
        model = DQN(
            "MlpPolicy",
            "CartPole-v1",
            learning_starts=16,
            train_freq=4,
            policy_kwargs=kwargs,
            seed=0,
        )
    model.learn(128)
    path = out / f"{algo}_ext.zip"
    model.save(path)
    return path


@pytest.fixture(scope="module")
def zips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("policy_code")
    return {algo: _train(algo, out) for algo in ("ppo", "dqn")}


def _observations(n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.normal(scale=[1.0, 1.0, 0.2, 1.0], size=(n, 4)).astype(np.float32)


def _env() -> gym.Env:
    return gym.make("CartPole-v1")


@pytest.mark.parametrize("algo", ["ppo", "dqn"])
def test_the_built_policy_acts_as_sb3s_own_load(zips: dict[str, Path], algo: str) -> None:
    from stable_baselines3 import DQN, PPO

    env = _env()
    z = read_zip(zips[algo], extractor=True)
    ours = build_policy(z, env.observation_space, env.action_space, [MYEXT])
    theirs = (PPO if algo == "ppo" else DQN).load(zips[algo], device="cpu")  # our own file
    obs = _observations()
    a, _ = ours.predict(obs, deterministic=True)
    b, _ = theirs.predict(obs, deterministic=True)
    assert np.array_equal(a, b)
    for name, tensor in theirs.policy.state_dict().items():
        assert np.array_equal(ours.state_dict()[name].numpy(), tensor.numpy()), name


def _with_kwargs(src: Path, dst: Path, **changes: object) -> Path:
    """A copy of ``src`` whose data JSON's policy_kwargs have ``changes``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            body = zin.read(item)
            if item.filename == "data":
                data = json.loads(body)
                data["policy_kwargs"].update(changes)
                body = json.dumps(data).encode()
            zout.writestr(item, body)
    return dst


def test_a_class_of_the_training_script_is_found_by_its_bare_name(
    zips: dict[str, Path], tmp_path: Path
) -> None:
    env = _env()
    main = _with_kwargs(
        zips["ppo"], tmp_path / "main.zip", features_extractor_class="<class '__main__.Ext'>"
    )
    policy = build_policy(
        read_zip(main, extractor=True), env.observation_space, env.action_space, [MYEXT]
    )
    assert type(policy.features_extractor).__name__ == "Ext"


def test_without_the_code_the_error_names_the_class_and_the_flag(zips: dict[str, Path]) -> None:
    env = _env()
    with pytest.raises(ModelFileError, match=r"myext\.Ext.*--policy-code"):
        read_zip(zips["ppo"])  # refused before anything is built
    z = read_zip(zips["ppo"], extractor=True)
    missing = r"myext\.Ext.*searched: none.*module myext.*--policy-code"
    with pytest.raises(PolicyCodeError, match=missing):
        build_policy(z, env.observation_space, env.action_space, [])
    with pytest.raises(PolicyCodeError, match=r"searched: reexport"):
        build_policy(z, env.observation_space, env.action_space, [CODE / "reexport.py"])


def test_bad_code_and_bad_weights_are_named(zips: dict[str, Path], tmp_path: Path) -> None:
    env = _env()
    z = read_zip(zips["ppo"], extractor=True)
    with pytest.raises(PolicyCodeError, match="failed to import: RuntimeError: the user's"):
        build_policy(z, env.observation_space, env.action_space, [CODE / "broken.py"])
    with pytest.raises(PolicyCodeError, match="no such file"):
        build_policy(z, env.observation_space, env.action_space, [tmp_path / "gone.py"])
    other = _with_kwargs(
        zips["ppo"], tmp_path / "w.zip", features_extractor_kwargs={"features_dim": 8, "hidden": 12}
    )
    with pytest.raises(
        PolicyCodeError,
        match=r"weight features_extractor\.net\.1\.weight is "
        r"\(16, 4\), but the class built from its kwargs has \(12, 4\)",
    ):
        build_policy(
            read_zip(other, extractor=True), env.observation_space, env.action_space, [MYEXT]
        )
    odd = _with_kwargs(
        zips["ppo"], tmp_path / "o.zip", features_extractor_class="<class 'myext.NotAnExtractor'>"
    )
    with pytest.raises(PolicyCodeError, match="not a stable-baselines3 BaseFeaturesExtractor"):
        build_policy(
            read_zip(odd, extractor=True), env.observation_space, env.action_space, [MYEXT]
        )
    sneaky = _with_kwargs(zips["ppo"], tmp_path / "s.zip", squash_output="<class 'os.system'>")
    with pytest.raises(PolicyCodeError, match="'squash_output' is not one shapdrive builds"):
        build_policy(
            read_zip(sneaky, extractor=True), env.observation_space, env.action_space, [MYEXT]
        )


def test_evaluate_drives_a_highway_policy_with_its_own_extractor(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``shapdrive evaluate --policy-code``: the user's PPO on highway-fast-v0, its actions
    SB3's own on the observations of a drive; without the flag, exit 2 naming both."""
    from stable_baselines3 import PPO

    from recorder.policies import make_policy
    from recorder.scenario import make_env
    from service.entry import main

    (ext,) = load_modules([MYEXT])
    env = make_env("highway-fast-v0", {})
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        seed=0,
        policy_kwargs={"features_extractor_class": ext.Ext, "net_arch": [16]},
    )
    model.learn(32)
    path = tmp_path / "ppo_highway_ext.zip"
    model.save(path)
    policy = make_policy(str(path), [str(MYEXT)])
    obs, _ = env.reset(seed=3)
    policy.reset(env, 3)
    theirs = PPO.load(path, device="cpu")  # our own file
    for _ in range(15):
        action, _ = policy.act(obs.reshape(-1))
        expected, _ = theirs.predict(obs, deterministic=True)
        assert action == int(expected)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    out = tmp_path / "eval.json"
    argv = [
        "evaluate",
        "--policy",
        str(path),
        "--env",
        "highway-fast-v0",
        "--episodes",
        "2",
        "--workers",
        "1",
        "--json",
        str(out),
    ]
    assert main([*argv, "--policy-code", str(MYEXT)]) == 0
    assert json.loads(out.read_text())["policies"]["ppo_highway_ext"]["episodes"] == 2
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "myext.Ext" in err and "--policy-code" in err

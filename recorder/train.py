"""Training, on both cores: the paper's DQN (Table I), or QR-DQN, PPO or A2C.

Table I fixes gamma 0.5, the 5x64x64x3 ReLU network, learning rate 2e-4, a target
update every 50 steps and 50,000 steps. Everything else is passed explicitly (SB3's
defaults drift between releases) and marked "not in the paper"; where the authors'
published code set it, that value is used.

The other algorithms (``--algo``) are not in the paper; their settings, in
:data:`ALGO_SETTINGS`, are documented where they come from:

- ``qrdqn``: sb3-contrib's QR-DQN with every DQN setting above (Table I's gamma, rate,
  network and target updates), so that the two differ only in the distributional loss;
  sb3-contrib's 200 quantiles.
- ``ppo``: highway-env's published PPO recipe for highway-fast-v0
  (``scripts/sb3_highway_ppo.py``): separate 256x256 actor and critic (Tanh, SB3's
  default), 12 minibatches of 64 a rollout, 10 epochs, learning rate 5e-4, gamma 0.8.
- ``a2c``: the same networks and gamma as PPO, SB3's A2C defaults otherwise (5-step
  rollouts, learning rate 7e-4, RMSprop).
"""

from __future__ import annotations

import csv
import json
import logging
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from infra.flags import NO_FLAG, flag
from infra.jsontypes import JsonMapping, JsonObject, JsonValue
from recorder.env_flags import ALLOW_CLASS_FLAG, ENV_CONFIG_FLAG, ENV_ID_FLAG
from recorder.reward import REWARD_VARIANTS
from recorder.scenario import make_env

if TYPE_CHECKING:  # torch and SB3 are imported where used: they cost seconds of start-up
    import gymnasium as gym
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecEnv

log = logging.getLogger(__name__)

TRAINING_LOG_COLUMNS = ("episode", "timesteps", "return", "length", "collision")

LogRow = tuple[int, int, float, int, int]
"""One finished episode of the training log, as :data:`TRAINING_LOG_COLUMNS`."""


ALGOS = ("dqn", "qrdqn", "ppo", "a2c")


@dataclass(frozen=True)
class AlgoSettings:
    """The settings that differ between the algorithms (see the module docstring)."""

    gamma: float
    """Discount factor."""
    net_arch: tuple[int, ...]
    """Hidden layer widths (of the Q-network, or of the actor and the critic apiece)."""
    learning_rate: float


ALGO_SETTINGS: dict[str, AlgoSettings] = {
    "dqn": AlgoSettings(gamma=0.5, net_arch=(64, 64), learning_rate=2e-4),
    "qrdqn": AlgoSettings(gamma=0.5, net_arch=(64, 64), learning_rate=2e-4),
    "ppo": AlgoSettings(gamma=0.8, net_arch=(256, 256), learning_rate=5e-4),
    "a2c": AlgoSettings(gamma=0.8, net_arch=(256, 256), learning_rate=7e-4),
}
"""Each algorithm's defaults for the fields left None."""


@dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters. Defaults cite Table I (DQN) or say where they come from."""

    reward: str | None = field(
        default="paper", metadata=flag(choices=REWARD_VARIANTS, default=None)
    )
    """Reward variant of shapdrive's envs: ``paper`` (Eq. 5 as published) or ``safe-gap``;
    None keeps the env's own (car-following-v0: paper, cut-in-v0: safe-gap) and is the only
    choice for envs without variants. On the command line the default is None."""
    total_timesteps: int = field(default=50_000, metadata=flag("--timesteps"))
    """Table I: 50,000 env steps (summed over the vectorised envs)."""
    seed: int = 0
    """Seeds torch, numpy, the action space and env i (with ``seed + i``)."""
    algo: str = field(default="dqn", metadata=flag(choices=ALGOS))
    """The algorithm: ``dqn`` (the paper's), ``qrdqn`` (sb3-contrib), ``ppo`` or ``a2c``."""
    gamma: float | None = None
    """Discount factor; None: the algorithm's (Table I's 0.5 for DQN and QR-DQN, which
    looks about 1 / (1 - 0.5) = 2 steps (2 s) ahead; highway-env's 0.8 for PPO and A2C)."""
    learning_rate: float | None = field(default=None, metadata=NO_FLAG)
    """None: Table I's 2e-4 (DQN, QR-DQN), 5e-4 (PPO, highway-env), 7e-4 (A2C, SB3)."""
    net_arch: tuple[int, ...] | None = field(default=None, metadata=NO_FLAG)
    """Hidden layers; None: Table I's 64x64 ReLU (DQN, QR-DQN), 256x256 Tanh actor and
    critic apiece (PPO, A2C: highway-env's recipe)."""
    target_update_interval: int = field(default=50, metadata=NO_FLAG)
    """Table I: env steps between target-network updates."""
    buffer_size: int = field(default=15_000, metadata=NO_FLAG)
    """Not in the paper: the authors' published code."""
    batch_size: int = field(default=64, metadata=NO_FLAG)
    """Not in the paper: the authors' published code."""
    learning_starts: int = field(default=50, metadata=NO_FLAG)
    """Not in the paper: the authors' published code."""
    train_freq: int = field(default=1, metadata=NO_FLAG)
    """Not in the paper: one update round per vectorised env step."""
    gradient_steps: int = field(default=-1, metadata=NO_FLAG)
    """Not in the paper: -1 = as many gradient steps as transitions collected (n_envs)."""
    exploration_fraction: float = field(default=0.3, metadata=NO_FLAG)
    """Not in the paper (SB3's default is 0.1): 0.3, against the early crashes that the
    initial spacing causes."""
    exploration_initial_eps: float = field(default=1.0, metadata=NO_FLAG)
    """Not in the paper."""
    exploration_final_eps: float = field(default=0.05, metadata=NO_FLAG)
    """Not in the paper."""
    tau: float = field(default=1.0, metadata=NO_FLAG)
    """Not in the paper: hard target updates."""
    max_grad_norm: float = field(default=10.0, metadata=NO_FLAG)
    """Not in the paper."""
    n_envs: int = field(default=2, metadata=flag("--envs"))
    """Not in the paper: vectorised env processes, one per core."""
    # not JsonMapping: infra.flags evaluates this hint, whose JsonValue must be named here
    env_config: Mapping[str, JsonValue] = field(default_factory=dict, metadata=ENV_CONFIG_FLAG)
    """Extra env config: a JSON object (e.g. ``{"lanes_count": 2}``) or ``@file.json``; its
    ``reward`` key comes from the reward field (``--reward``)."""
    env_id: str = field(default="car-following-v0", metadata=ENV_ID_FLAG)
    """The gymnasium env to train on: shapdrive's car-following-v0 or cut-in-v0, or any
    highway-env env (e.g. highway-fast-v0)."""
    allow_class: tuple[str, ...] = field(default_factory=tuple, metadata=ALLOW_CLASS_FLAG)
    """Class paths the env config may name beyond highway-env's and shapdrive's vehicles
    and lanes (``--allow-class mypkg.MyVehicle``, repeatable); given here only, never
    written to the model's zip, so recording it needs them again."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; choose one of {list(ALGOS)}")
        if self.reward is not None and self.reward not in REWARD_VARIANTS:
            raise ValueError(
                f"unknown reward {self.reward!r}; choose one of {list(REWARD_VARIANTS)}"
            )
        if self.total_timesteps <= 0:
            raise ValueError(f"total_timesteps must be > 0, got {self.total_timesteps}")
        if self.n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {self.n_envs}")

    def settings(self) -> AlgoSettings:
        """``gamma``, ``net_arch`` and ``learning_rate``: each field, or the algorithm's."""
        own = ALGO_SETTINGS[self.algo]
        return AlgoSettings(
            gamma=own.gamma if self.gamma is None else self.gamma,
            net_arch=own.net_arch if self.net_arch is None else self.net_arch,
            learning_rate=own.learning_rate if self.learning_rate is None else self.learning_rate,
        )

    def full_env_config(self) -> JsonObject:
        extra: JsonObject = {} if self.reward is None else {"reward": self.reward}
        return {**dict(self.env_config), **extra}


@dataclass(frozen=True)
class TrainResult:
    model: Path
    log_csv: Path
    figure: Path
    seconds: float
    episodes: int


def _make_env(
    env_id: str, config: JsonMapping, allow_classes: tuple[str, ...] = ()
) -> gym.Env[np.ndarray, int]:
    """One env, picklable for SB3's subprocess envs."""
    return make_env(env_id, config, allow_classes=allow_classes)


def train(
    cfg: TrainConfig, out: str | Path, progress: Callable[[int], None] | None = None
) -> TrainResult:
    """Train, then write ``out`` (the model zip), ``<out>.csv`` and ``<out>.png`` (Fig. 3).

    Files appear complete or not at all: each is written beside its target and renamed.
    """
    import torch  # lazy, as every torch and SB3 import here (start-up time)
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    out = Path(out)
    if out.suffix != ".zip":
        raise ValueError(f"--out must end in .zip, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    env_config = cfg.full_env_config()
    allow = cfg.allow_class
    _make_env(cfg.env_id, env_config, allow).close()  # validate here, not in a subprocess

    torch.set_num_threads(1)  # a 64-unit MLP gains nothing from threads; workers need the cores
    vec_cls = SubprocVecEnv if cfg.n_envs > 1 else DummyVecEnv
    vec_kwargs = {"start_method": "forkserver"} if cfg.n_envs > 1 else {}
    venv = make_vec_env(
        partial(_make_env, cfg.env_id, env_config, allow),
        n_envs=cfg.n_envs,
        seed=cfg.seed,
        vec_env_cls=vec_cls,
        vec_env_kwargs=vec_kwargs,
    )
    rows: list[LogRow] = []

    class _Log(BaseCallback):
        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                if done:
                    ep = info["episode"]
                    rows.append(
                        (
                            len(rows),
                            self.num_timesteps,
                            float(ep["r"]),
                            int(ep["l"]),
                            int(bool(info.get("crashed", False))),
                        )
                    )
            if progress:
                progress(self.training_env.num_envs)
            return True

    model = build_model(cfg, venv)
    t0 = time.perf_counter()
    try:
        model.learn(total_timesteps=cfg.total_timesteps, callback=_Log(), progress_bar=False)
    finally:
        venv.close()
    seconds = time.perf_counter() - t0
    _write_outputs(cfg, out, model, rows, seconds)
    log.info("trained %d steps in %.0f s: %s", cfg.total_timesteps, seconds, out)
    return TrainResult(out, out.with_suffix(".csv"), out.with_suffix(".png"), seconds, len(rows))


def _write_outputs(
    cfg: TrainConfig, out: Path, model: BaseAlgorithm, rows: list[LogRow], seconds: float
) -> None:
    """Write the model zip (with its ``shapdrive.json``), ``<out>.csv`` and ``<out>.png``,
    each beside its target first and then renamed; ``seconds`` is the training time [s]."""
    meta = {
        "shapdrive_train_config": {
            **{k: v for k, v in asdict(cfg).items() if k != "allow_class"},  # not a file's
            "env_config": dict(cfg.env_config),
        },
        "env_id": cfg.env_id,
        "env_config": cfg.full_env_config(),
        "train_seconds": round(seconds, 1),
        "episodes": len(rows),
    }
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        tmp_zip = Path(tmp) / out.name
        model.save(tmp_zip)
        with zipfile.ZipFile(tmp_zip, "a") as z:
            z.writestr("shapdrive.json", json.dumps(meta, indent=2, sort_keys=True))
        tmp_csv = Path(tmp) / "log.csv"
        write_training_log(rows, tmp_csv)
        tmp_png = Path(tmp) / "fig3.png"
        reward = f", {cfg.reward} reward" if cfg.reward else ""
        name = {"qrdqn": "QR-DQN"}.get(cfg.algo, cfg.algo.upper())
        title = f"{name} on {cfg.env_id}{reward}, seed {cfg.seed}"
        plot_training_curve(rows, tmp_png, title=title)
        tmp_zip.replace(out)
        tmp_csv.replace(out.with_suffix(".csv"))
        tmp_png.replace(out.with_suffix(".png"))


def build_model(cfg: TrainConfig, venv: VecEnv) -> BaseAlgorithm:
    """The SB3 (or sb3-contrib) model of ``cfg.algo`` on ``venv``, every setting explicit."""
    import torch  # lazy, as SB3 below (start-up time)

    settings = cfg.settings()
    common: dict[str, Any] = {  # Any: splatted into SB3's constructors, typed per keyword
        "learning_rate": settings.learning_rate,
        "gamma": settings.gamma,
        "seed": cfg.seed,
        "device": "cpu",
        "verbose": 0,
    }
    arch = list(settings.net_arch)
    if cfg.algo in ("dqn", "qrdqn"):
        from sb3_contrib import QRDQN
        from stable_baselines3 import DQN

        q: dict[str, Any] = {  # Any: as ``common``
            "buffer_size": cfg.buffer_size,
            "learning_starts": cfg.learning_starts,
            "batch_size": cfg.batch_size,
            "tau": cfg.tau,
            "train_freq": cfg.train_freq,
            "gradient_steps": cfg.gradient_steps,
            "target_update_interval": cfg.target_update_interval,
            "exploration_fraction": cfg.exploration_fraction,
            "exploration_initial_eps": cfg.exploration_initial_eps,
            "exploration_final_eps": cfg.exploration_final_eps,
            "max_grad_norm": cfg.max_grad_norm,
            "optimize_memory_usage": False,
            "policy_kwargs": {"net_arch": arch, "activation_fn": torch.nn.ReLU},
        }
        return (DQN if cfg.algo == "dqn" else QRDQN)("MlpPolicy", venv, **q, **common)
    policy_kwargs = {"net_arch": {"pi": arch, "vf": arch}, "activation_fn": torch.nn.Tanh}
    if cfg.algo == "ppo":
        from stable_baselines3 import PPO

        batch = 64  # highway-env: 12 minibatches of 64 a rollout, over all envs
        return PPO(
            "MlpPolicy",
            venv,
            n_steps=max(batch * 12 // cfg.n_envs, 2),
            batch_size=batch,
            n_epochs=10,
            policy_kwargs=policy_kwargs,
            **common,
        )
    from stable_baselines3 import A2C

    return A2C("MlpPolicy", venv, n_steps=5, policy_kwargs=policy_kwargs, **common)


def write_training_log(rows: list[LogRow], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRAINING_LOG_COLUMNS)
        w.writerows(rows)


def plot_training_curve(rows: list[LogRow], path: Path, title: str, window: int = 100) -> None:
    """Fig. 3: the reward per episode against timesteps, with its running mean over the
    last ``window`` episodes (SB3's ``ep_rew_mean``, the curve the paper plots)."""
    import matplotlib  # lazy: a second of start-up, for the one figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.4), dpi=100)
    if rows:
        steps = np.array([r[1] for r in rows])
        avg = np.array([r[2] for r in rows])
        ax.plot(steps, avg, color="0.75", lw=0.8, label="per episode")
        running = np.cumsum(avg)
        running[window:] = running[window:] - running[:-window]
        smooth = running / np.minimum(np.arange(1, len(avg) + 1), window)
        ax.plot(steps, smooth, color="C0", lw=2, label=f"mean of the last {window} episodes")
        crashes = np.array([r[4] for r in rows], dtype=bool)
        ax.scatter(steps[crashes], avg[crashes], s=6, color="C3", label="collision", zorder=3)
    ax.set_xlabel("timesteps")
    ax.set_ylabel("reward per episode (return)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=3, frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

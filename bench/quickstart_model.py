"""Train the DQN most highway-env users have: highway-env's quickstart recipe on
``highway-fast-v0`` with plain stable-baselines3 (no shapdrive), and save it as a plain
SB3 zip. ``make quickstart`` writes the shipped ``data/models/dqn_highway_fast.zip``;
the benches and the README's "Your own model" section use it, and the benches take
states of its drives from :func:`quickstart_states`.

The recipe: ``DQN("MlpPolicy", env, policy_kwargs=dict(net_arch=[256, 256]),
learning_rate=5e-4, buffer_size=15000, learning_starts=200, batch_size=32, gamma=0.8,
train_freq=1, gradient_steps=1, target_update_interval=50)``, 2e4 steps, highway-fast-v0's
default config (Kinematics: 5 rows x [presence, x, y, vx, vy], 5 actions). Seeded.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "data" / "models" / "dqn_highway_fast.zip"


def train(out: Path, timesteps: int, seed: int) -> Path:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-fast-v0)
    import torch
    from stable_baselines3 import DQN

    torch.set_num_threads(1)
    env = gym.make("highway-fast-v0")
    model = DQN(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [256, 256]},
        learning_rate=5e-4,
        buffer_size=15000,
        learning_starts=200,
        batch_size=32,
        gamma=0.8,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=50,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, progress_bar=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.part.zip")
    model.save(tmp)
    tmp.replace(out)
    print(f"trained {timesteps} steps in {time.perf_counter() - t0:.0f} s -> {out}")
    return out


def quickstart_states(n: int, seed: int = 0) -> tuple[Path, np.ndarray, str]:
    """The quickstart model and ``n`` flattened observations of its own drives; without
    the shipped model, one trained here for 600 steps (the note says which)."""
    import gymnasium as gym
    import highway_env  # noqa: F401
    import numpy as np

    from recorder.policies import ModelPolicy

    model, note = OUT, "shipped"
    if not model.is_file():
        model = train(Path(tempfile.mkdtemp()) / "quickstart.zip", 600, seed)
        note = "missing: trained here for 600 steps"
    policy = ModelPolicy(model)
    env = gym.make("highway-fast-v0")
    states = []
    episode = 0
    while len(states) < n:
        obs, _ = env.reset(seed=seed + episode)
        episode += 1
        done = False
        while not done and len(states) < n:
            flat = np.asarray(obs, dtype=np.float32).reshape(-1)
            states.append(flat)
            action, _ = policy.act(flat)
            obs, _, term, trunc, _ = env.step(action)
            done = term or trunc
    return model, np.asarray(states, dtype=np.float64), note


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--timesteps", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    train(args.out, args.timesteps, args.seed)


if __name__ == "__main__":
    main()

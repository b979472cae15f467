"""``shapdrive train``, ``evaluate``, ``record``, ``drives`` and ``recover``: thin wrappers
over the library.

Imports stay light here so that ``shapdrive --help`` is instant; each handler imports
what it needs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from infra.files import write_text
from recorder.reward import REWARD_VARIANTS


def _progress(total: int, desc: str, unit: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr)


def cmd_train(args: argparse.Namespace) -> int:
    from recorder.train import TrainConfig, train

    cfg = TrainConfig(
        reward=args.reward,
        total_timesteps=args.timesteps,
        seed=args.seed,
        n_envs=args.envs,
        env_id=args.env,
        env_config=args.env_config or {},
        **({"gamma": args.gamma} if args.gamma is not None else {}),
    )
    label = args.env + (f" {args.reward}" if args.reward else "")
    with _progress(cfg.total_timesteps, f"train {label}", "step") as bar:
        result = train(cfg, args.out, progress=bar.update)
    print(
        f"model    {result.model}\nlog      {result.log_csv}\nfigure   {result.figure}\n"
        f"episodes {result.episodes}, {result.seconds:.0f} s"
    )
    return 0


def _speeds(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated speeds in m/s, got {text!r}"
        ) from None


def _env_override(text: str) -> tuple[str, object]:
    import json

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=JSON, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(f"the value of {key} is not JSON: {value!r}") from None


def _env_id(text: str) -> str:
    if "=" in text:
        raise argparse.ArgumentTypeError(
            f"--env takes an env id (e.g. highway-fast-v0), got {text!r}; "
            "set a config key with --set KEY=JSON or --env-config JSON"
        )
    return text


def env_config_arg(text: str) -> dict:
    """``--env-config``: a JSON object, or ``@file.json``."""
    import json

    source = text
    if text.startswith("@"):
        path = Path(text[1:])
        try:
            text = path.read_text()
        except OSError as e:
            raise argparse.ArgumentTypeError(f"cannot read {path}: {e.strerror or e}") from None
        source = str(path)
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"--env-config {source!r} is not JSON: {e}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(
            f"--env-config must be a JSON object of config keys, got {type(value).__name__}"
        )
    return value


def _add_env_args(p: argparse.ArgumentParser, default: str | None, what: str) -> None:
    p.add_argument(
        "--env",
        type=_env_id,
        default=default,
        metavar="ENV_ID",
        help=f"gymnasium env id ({what})",
    )
    p.add_argument(
        "--env-config",
        type=env_config_arg,
        metavar="JSON|@FILE",
        help="env config: a JSON object, e.g. '{\"lanes_count\": 2}', or @file.json",
    )
    p.add_argument(
        "--set",
        type=_env_override,
        action="append",
        metavar="KEY=JSON",
        help="set one env config key, e.g. other_speed_range=[12,18] (repeatable)",
    )


def _config(args: argparse.Namespace) -> dict:
    return {**(args.env_config or {}), **dict(args.set or [])}


def cmd_evaluate(args: argparse.Namespace) -> int:
    from recorder.evaluate import EvalConfig, evaluate_policy, markdown_table, summarise, to_json
    from recorder.policies import make_policy

    env_config = _config(args)
    if args.target_speeds:
        from recorder.scenario import default_config

        action = dict(default_config(args.env).get("action") or {})
        env_config["action"] = {**action, **env_config.get("action", {})}
        env_config["action"]["target_speeds"] = args.target_speeds
    cfg = EvalConfig(
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        env_config=env_config,
        env_id=args.env,
    )
    for spec in args.policy:  # fail before any work on a bad name or file
        make_policy(spec)
    results = {}
    for spec in args.policy:
        name = Path(spec).stem if spec.endswith(".zip") else spec
        with _progress(cfg.episodes, f"evaluate {name}", "episode") as bar:
            results[name] = summarise(evaluate_policy(spec, cfg, progress=bar.update))
    table = markdown_table(results)
    print(table)
    if args.json:
        write_text(Path(args.json), to_json(cfg, results) + "\n")
    if args.markdown:
        write_text(Path(args.markdown), table + "\n")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from recorder.record import RecordConfig, record

    workers = args.workers
    if workers is None:
        workers = 1
        if args.executor == "ray":
            from infra.ray_cluster import cluster_cpus, connect

            connect(args.ray_address)
            workers = cluster_cpus()
    from infra.storage import is_uri

    cfg = RecordConfig(
        model=Path(args.model),
        out=args.out if is_uri(args.out) else Path(args.out),
        drives=args.drives,
        seed=args.seed,
        workers=workers,
        executor=args.executor,
        ray_address=args.ray_address,
        epsilon=args.epsilon,
        name=args.name,
        overwrite=args.overwrite,
        env_id=args.env,
        env_config=_config(args),
    )
    with _progress(cfg.drives, "record", "drive") as bar:
        steps = [0]

        def on_progress(drives: int, n: int) -> None:
            steps[0] += n
            bar.update(drives)
            bar.set_postfix(steps=steps[0], refresh=False)

        results = record(cfg, progress=on_progress)
    for r in results:
        print(f"{r.path}  {r.drives} drives, {r.steps} steps, {r.status}")
    return 0 if all(r.status == "complete" for r in results) else 130


def cmd_drives(args: argparse.Namespace) -> int:
    from recorder.reader import find_drive_files, is_part, read_session
    from recorder.recover import plural

    for path in find_drive_files(args.inputs):
        s = read_session(path)
        crashes = sum(d.outcome == "collision" for d in s.drives)
        print(
            f"{path}: {s.status}, {s.env_id}, model {s.model_sha256[:12]}, reward {s.reward}, seed "
            f"{s.seed}, {len(s.drives)} drives, {s.steps} steps, {crashes} collisions"
        )
        print(f"  {'drive':<24} {'seed':>10} {'steps':>5}  {'outcome':<12} {'return':>7}")
        for d in s.drives:
            seed = "?" if d.seed is None else d.seed
            print(f"  {d.id:<24} {seed:>10} {d.steps:>5}  {d.outcome:<12} {d.episode_return:>7.3f}")
        if s.status == "recovered" and s.end:
            e = s.end
            print(
                f"  recovered from {e.get('recovered_from', '?')}: "
                f"{plural(e.get('chunks_kept', 0), 'chunk')} kept; lost "
                f"{plural(e.get('chunks_damaged', 0), 'damaged chunk')} and "
                f"{plural(e.get('bytes_discarded', 0), 'byte')}"
            )
        if is_part(Path(path)):
            skipped = s.damaged_chunks
            damaged = f" ({plural(skipped, 'damaged chunk')} skipped)" if skipped else ""
            print(f"  unfinished recording{damaged}; make it a .mcap: shapdrive recover {path}")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from recorder.recover import recover

    failed = False
    for part in args.files:
        try:
            print(recover(Path(part), remove_part=args.remove_part).line(), flush=True)
        except (ValueError, OSError) as e:  # refuse this file, go on with the others
            print(f"shapdrive recover: error: {e}", file=sys.stderr)
            failed = True
    return 2 if failed else 0


def add_executor_args(p: argparse.ArgumentParser) -> None:
    """``--executor local|ray`` and ``--ray-address``, shared by record and analyze."""
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: processes and threads on this machine (default); ray: Ray tasks and "
        "actors, on a local Ray or the cluster at --ray-address",
    )
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="join this Ray cluster (HOST:PORT from `ray start --head`, or auto); "
        "default: start a local Ray. Paths must be on storage every node sees",
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train the DQN (Table I) on car-following-v0 or another env",
        description="Train an SB3 DQN with the paper's Table I on both cores. "
        "Writes OUT (.zip), OUT.csv (training log) and OUT.png (Fig. 3).",
    )
    p.add_argument(
        "--reward",
        choices=REWARD_VARIANTS,
        default=None,
        help="reward variant of shapdrive's envs: Eq. 5 as published, or safe-gap "
        "(default: the env's; car-following-v0: paper, cut-in-v0: safe-gap)",
    )
    p.add_argument(
        "--env",
        type=_env_id,
        default="car-following-v0",
        metavar="ENV_ID",
        help="env to train on (default car-following-v0; also cut-in-v0, highway-fast-v0, ...)",
    )
    p.add_argument(
        "--env-config", type=env_config_arg, metavar="JSON|@FILE", help="env config (JSON)"
    )
    p.add_argument("--timesteps", type=int, default=50_000, help="env steps (Table I: 50000)")
    p.add_argument("--gamma", type=float, default=None, help="discount factor (Table I: 0.5)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--envs", type=int, default=2, help="vectorised env processes (default 2)")
    p.add_argument("--out", required=True, help="model path, ending in .zip")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="driving quality of policies on seeded episodes",
        description="Run N seeded episodes per policy (the same seeds for each) "
        "and report return, collisions, speed, gap and time headway, and "
        "action shares, as a Markdown table and optionally JSON.",
    )
    p.add_argument(
        "--policy",
        nargs="+",
        required=True,
        help="DQN .zip paths and/or idm, idle, random, slower, faster",
    )
    p.add_argument("--episodes", type=int, default=100, help="episodes per policy (default 100)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument(
        "--target-speeds",
        type=_speeds,
        default=None,
        help="override the ego's target speeds, e.g. 20,25,30 (highway-env's default)",
    )
    _add_env_args(p, "car-following-v0", "default car-following-v0")
    p.add_argument("--json", help="write the figures as JSON here")
    p.add_argument("--markdown", help="write the table as Markdown here")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "record",
        help="roll a DQN out and write each drive to MCAP",
        description="Record N seeded drives of a DQN into DIR, one MCAP file per "
        "worker session: states, Q-values, actions, rewards, the scene, the "
        "model itself, and the names, units and ranges of every feature. Any SB3 DQN "
        "on a gymnasium env with a flat Box observation and Discrete actions "
        "(e.g. highway-env's quickstart: --env highway-fast-v0). Files are written as "
        ".part and renamed when complete.",
    )
    p.add_argument(
        "--model",
        required=True,
        help="SB3 DQN .zip: shapdrive's (data/models/*.zip) or any DQN with an MlpPolicy",
    )
    _add_env_args(p, None, "required for a model not trained by `shapdrive train`")
    p.add_argument("--drives", type=int, default=40, help="drives to record (default 40)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--workers",
        type=int,
        help="sessions (files) recorded in parallel: worker processes, or Ray tasks "
        "(default 1; with --executor ray, the cluster's CPUs)",
    )
    add_executor_args(p)
    p.add_argument(
        "--epsilon",
        type=float,
        default=0.0,
        help="rate of random actions, for wider state coverage (default 0)",
    )
    p.add_argument("--name", help="session file stem (default <model sha8>-s<seed>)")
    p.add_argument("--overwrite", action="store_true", help="replace existing session files")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "drives",
        help="list the drives in MCAP files or folders",
        description="For each session file: its drives with step counts, "
        "outcomes and returns, and its model hash.",
    )
    p.add_argument("inputs", nargs="+", metavar="DIR", help="folders or .mcap/.part files")
    p.set_defaults(func=cmd_drives)

    p = sub.add_parser(
        "recover",
        help="make a .mcap of the .part file a killed recording left",
        description="Write FILE.mcap from FILE.mcap.part, as the mcap CLI's recover does: "
        "every message of every complete chunk (damaged chunks are skipped and counted), "
        "the metadata and the model, a summary and a chunk index, and a session-end record "
        "saying `recovered` with what was kept and lost. Refuses if FILE.mcap exists. The "
        ".part is kept unless --remove-part.",
    )
    p.add_argument("files", nargs="+", metavar="FILE.mcap.part", help=".part files to recover")
    p.add_argument(
        "--remove-part",
        action="store_true",
        help="delete each .part once its .mcap is in place",
    )
    p.set_defaults(func=cmd_recover)


__all__ = ["register"]

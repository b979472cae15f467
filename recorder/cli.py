"""``shapdrive train``, ``evaluate``, ``record``, ``drives`` and ``recover``: thin wrappers
over the library.

Each command's flags are generated from its config dataclasses (:mod:`infra.flags`) when
the command is used, and the config is built back from them. Imports stay light here so
that ``shapdrive --help`` is instant; each handler imports what it needs.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

from infra.files import write_text
from infra.flags import CommandParser, flag, from_args
from infra.jsontypes import JsonMapping, JsonObject, JsonValue, as_object
from infra.progress import bar
from recorder.env_flags import env_override


@dataclass(frozen=True)
class TrainOptions:
    """``shapdrive train``'s own flags, beside :class:`recorder.train.TrainConfig`'s."""

    out: Path
    """Model path, ending in .zip; OUT.csv and OUT.png are written beside it."""


def _speeds(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"expected comma-separated speeds in m/s, got {text!r}") from None


@dataclass(frozen=True)
class EvaluateOptions:
    """``shapdrive evaluate``'s own flags, beside :class:`recorder.evaluate.EvalConfig`'s."""

    policy: tuple[str, ...]
    """SB3 model .zip paths (DQN, QR-DQN, PPO, A2C) and/or idm, idle, random, slower,
    faster."""
    target_speeds: tuple[float, ...] | None = field(default=None, metadata=flag(parse=_speeds))
    """Override the ego's target speeds [m/s], comma-separated, e.g. 20,25,30
    (highway-env's default)."""
    json: str | None = None
    """Write the figures as JSON here."""
    markdown: str | None = None
    """Write the table as Markdown here."""


@dataclass(frozen=True)
class EnvOverrides:
    """``--set``, of ``evaluate`` and ``record``: env config keys over ``--env-config``."""

    set: tuple[tuple[str, JsonValue], ...] | None = field(
        default=None, metadata=flag(parse=env_override, repeat=True, metavar="KEY=JSON")
    )
    """Set one env config key, e.g. other_speed_range=[12,18] (repeatable)."""

    def merged(self, env_config: JsonMapping | None) -> JsonObject:
        return {**(env_config or {}), **dict(self.set or ())}


def cmd_train(args: argparse.Namespace) -> int:
    from recorder.train import TrainConfig, train  # lazy: start-up time

    cfg = from_args(TrainConfig, args)
    out = from_args(TrainOptions, args).out
    label = cfg.env_id + (f" {cfg.reward}" if cfg.reward else "")
    with bar(cfg.total_timesteps, f"train {label}", "step") as b:
        result = train(cfg, out, progress=b.update)
    print(
        f"model    {result.model}\nlog      {result.log_csv}\nfigure   {result.figure}\n"
        f"episodes {result.episodes}, {result.seconds:.0f} s"
    )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    # lazy: start-up time
    from recorder.evaluate import EvalConfig, evaluate_policy, markdown_table, summarise, to_json
    from recorder.policies import make_policy
    from recorder.scenario import default_config

    opts = from_args(EvaluateOptions, args)
    env_config = from_args(EnvOverrides, args).merged(args.env_config)
    if opts.target_speeds:
        action = as_object(default_config(args.env).get("action") or {}, "the env's action")
        given = as_object(env_config.get("action", {}), "the env config's action")
        env_config["action"] = {**action, **given, "target_speeds": list(opts.target_speeds)}
    cfg = from_args(EvalConfig, args, env_config=env_config)
    for spec in opts.policy:  # fail before any work on a bad name or file
        make_policy(spec, cfg.policy_code)
    results = {}
    for spec in opts.policy:
        name = Path(spec).stem if spec.endswith(".zip") else spec
        with bar(cfg.episodes, f"evaluate {name}", "episode") as b:
            results[name] = summarise(evaluate_policy(spec, cfg, progress=b.update))
    table = markdown_table(results)
    print(table)
    if opts.json:
        write_text(Path(opts.json), to_json(cfg, results) + "\n")
    if opts.markdown:
        write_text(Path(opts.markdown), table + "\n")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from recorder.record import RecordConfig, record  # lazy: start-up time

    workers = args.workers
    if workers is None:
        workers = 1
        if args.executor == "ray":
            from infra.ray_cluster import cluster_cpus, connect  # lazy: start-up time

            connect(args.ray_address)
            workers = cluster_cpus()
    env_config = from_args(EnvOverrides, args).merged(args.env_config)
    cfg = from_args(RecordConfig, args, workers=workers, env_config=env_config)
    with bar(cfg.drives, "record", "drive") as b:
        steps = [0]

        def on_progress(drives: int, n: int) -> None:
            steps[0] += n
            b.update(drives)
            b.set_postfix(steps=steps[0], refresh=False)

        results = record(cfg, progress=on_progress)
    for r in results:
        print(f"{r.path}  {r.drives} drives, {r.steps} steps, {r.status}")
    return 0 if all(r.status == "complete" for r in results) else 130


@dataclass(frozen=True)
class DrivesOptions:
    """``shapdrive drives``."""

    inputs: tuple[str, ...] = field(metadata=flag(positional=True, metavar="DIR"))
    """Folders or .mcap/.part files."""


def cmd_drives(args: argparse.Namespace) -> int:
    from recorder.reader import find_drive_files, is_part, read_session  # lazy: start-up time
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
    from recorder.recover import recover  # lazy: start-up time

    failed = False
    for part in args.files:
        try:
            print(recover(Path(part), remove_part=args.remove_part).line(), flush=True)
        except (ValueError, OSError) as e:  # refuse this file, go on with the others
            print(f"shapdrive recover: error: {e}", file=sys.stderr)
            failed = True
    return 2 if failed else 0


@dataclass(frozen=True)
class RecoverOptions:
    """``shapdrive recover``."""

    files: tuple[str, ...] = field(metadata=flag(positional=True, metavar="FILE.mcap.part"))
    """.part files to recover."""
    remove_part: bool = False
    """Delete each .part once its .mcap is in place."""


def _train_flags() -> tuple[type, ...]:
    from recorder.train import TrainConfig  # lazy: start-up time

    return TrainConfig, TrainOptions


def _evaluate_flags() -> tuple[type, ...]:
    from recorder.evaluate import EvalConfig  # lazy: start-up time

    return EvaluateOptions, EvalConfig, EnvOverrides


def _record_flags() -> tuple[type, ...]:
    from recorder.record import RecordConfig  # lazy: start-up time

    return RecordConfig, EnvOverrides


def register(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "train",
        help="train the DQN (Table I), or a QR-DQN, PPO or A2C, on car-following-v0 or another env",
        description="Train an SB3 DQN with the paper's Table I on both cores, or "
        "(--algo) sb3-contrib's QR-DQN with the same settings, or PPO or A2C with "
        "highway-env's published PPO settings. "
        "Writes OUT (.zip), OUT.csv (training log) and OUT.png (Fig. 3).",
        flags=_train_flags,
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="driving quality of policies on seeded episodes",
        description="Run N seeded episodes per policy (the same seeds for each) "
        "and report return, collisions, speed, gap and time headway, and "
        "action shares, as a Markdown table and optionally JSON.",
        flags=_evaluate_flags,
    )
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "record",
        help="roll a policy out and write each drive to MCAP",
        description="Record N seeded drives of a policy into DIR, one MCAP file per "
        "worker session: states, the policy's outputs (Q-values, or logits, V(s) and "
        "probabilities), actions, rewards, the scene, the model itself, and the names, "
        "units and ranges of every field. Any SB3 DQN, PPO or A2C, or sb3-contrib "
        "QR-DQN, with an MlpPolicy, on a gymnasium env with a flat Box observation and "
        "Discrete actions "
        "(e.g. highway-env's quickstart: --env highway-fast-v0). Files are written as "
        ".part and renamed when complete.",
        flags=_record_flags,
    )
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "drives",
        help="list the drives in MCAP files or folders",
        description="For each session file: its drives with step counts, "
        "outcomes and returns, and its model hash.",
        flags=lambda: (DrivesOptions,),
    )
    p.set_defaults(func=cmd_drives)

    p = sub.add_parser(
        "recover",
        help="make a .mcap of the .part file a killed recording left",
        description="Write FILE.mcap from FILE.mcap.part, as the mcap CLI's recover does: "
        "every message of every complete chunk (damaged chunks are skipped and counted), "
        "the metadata and the model, a summary and a chunk index, and a session-end record "
        "saying `recovered` with what was kept and lost. Refuses if FILE.mcap exists. The "
        ".part is kept unless --remove-part.",
        flags=lambda: (RecoverOptions,),
    )
    p.set_defaults(func=cmd_recover)


__all__ = ["register"]

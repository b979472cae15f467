"""``shapdrive record``: roll a policy out and write each drive to MCAP.

Drive ``i`` of seed ``S`` is always the same drive: its env seed is
``episode_seeds(S, N)[i]`` and its id ``<sha8>-<S>-<i>``, whatever the number of
workers. Worker ``k`` of ``K`` records drives ``k, k + K, ...`` into its own session file.

Workers run behind :class:`infra.executors.Executor`, a ``map`` seam: the local process pool is the
default, and Ray (:class:`infra.ray_cluster.RayExecutor`, ``--executor ray``) runs one task
a session; the same ``--workers`` gives the same files, byte for byte.
"""

from __future__ import annotations

import json
import logging
import shutil
import signal
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, TypedDict

import numpy as np
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message

from infra import storage
from infra.executors import (
    EXECUTOR_FLAG,
    RAY_ADDRESS_FLAG,
    Channel,
    Executor,
    LocalExecutor,
    ProgressFn,
    check_executor,
)
from infra.flags import NO_FLAG, flag
from infra.ids import validate_id
from infra.jsontypes import JsonMapping, JsonObject, JsonValue, as_object
from infra.ray_cluster import RayExecutor
from infra.seeding import episode_seeds
from infra.storage import path_or_uri, upload_file
from infra.versions import package_versions
from recorder.env_flags import ALLOW_CLASS_FLAG, ENV_CONFIG_FLAG, ENV_ID_FLAG
from recorder.policies import ModelPolicy
from recorder.qnet import LoadedModel, check_sizes, load_qnet
from recorder.reader import outputs_of
from recorder.rollout import Capture, rollout
from recorder.rollout import Step as RolloutStep
from recorder.scenario import (
    ScenarioError,
    ScenarioSpec,
    describe,
    identifier,
    make_env,
    takes_config,
)
from recorder.scene import Scene, VehicleIds, scene_update, snapshot
from recorder.schema import (
    SCHEMA_VERSION,
    MessageClass,
    message_classes,
    output_fields,
    policy_outputs,
)
from recorder.vehicle_rows import RowMap, row_field, row_mapper
from recorder.writer import DriveFileWriter

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv

log = logging.getLogger(__name__)

DRIVE_GAP_NS = 1_000_000_000
"""Simulated time between two drives of a session on its log_time clock [ns]."""


@dataclass(frozen=True)
class RecordConfig:
    """What to record. Not in the paper; it used 1000 recorded steps (Sec. IV)."""

    model: Path
    """SB3 model zip: written by ``shapdrive train`` (data/models/*.zip), or any SB3 DQN,
    PPO or A2C, or sb3-contrib QR-DQN, with an MlpPolicy."""
    out: Path | str = field(metadata=flag(parse=path_or_uri, result=False))
    """Output folder; one ``<session>.mcap`` per worker. A URI (``s3://...``): each session
    is written to a local temporary file and uploaded when finished."""
    drives: int = 40
    """Drives (episodes) to record."""
    seed: int = 0
    """Root seed; drive i gets ``episode_seeds(seed, drives)[i]``."""
    workers: int = field(default=1, metadata=flag(default=None, result=False))
    """Sessions (files) recorded in parallel, each by its own worker process or Ray task;
    on the command line the default is 1, or with ``--executor ray`` the cluster's CPUs."""
    epsilon: float = 0.0
    """Rate of uniformly random actions, for wider coverage of the state space."""
    name: str | None = None
    """Session file stem; default ``<sha8>-s<seed>``, with ``-w<k>`` per worker if K > 1."""
    # not JsonMapping: infra.flags evaluates this hint, whose JsonValue must be named here
    env_config: Mapping[str, JsonValue] = field(default_factory=dict, metadata=ENV_CONFIG_FLAG)
    """Overrides of the env config the model was trained in (shapdrive's models), or the
    config of ``env_id`` (any other model): a JSON object or ``@file.json``."""
    env_id: str | None = field(default=None, metadata=ENV_ID_FLAG)
    """The gymnasium env to drive; None: the one the model's zip names (shapdrive's own
    models carry it in ``shapdrive.json``), so any other model needs it."""
    allow_class: tuple[str, ...] = field(default_factory=tuple, metadata=ALLOW_CLASS_FLAG)
    """Class paths the env config may name beyond highway-env's and shapdrive's vehicles
    and lanes (``--allow-class mypkg.MyVehicle``, repeatable); given here only, never read
    from a file nor written to the recording, so analyzing it needs them again."""
    flush_steps: int = field(default=200, metadata=NO_FLAG)
    """Steps per chunk at most; bounds what a SIGKILL can lose (the unflushed chunk)."""
    overwrite: bool = field(default=False, metadata=flag(result=False))
    """Replace existing session files."""
    executor: str = field(default="local", metadata=EXECUTOR_FLAG)
    """``local`` (worker processes here) or ``ray`` (one Ray task a session; the same
    files, byte for byte)."""
    ray_address: str | None = field(default=None, metadata=RAY_ADDRESS_FLAG)
    """The Ray cluster to join (``ray start --head`` prints it); None starts a local Ray."""

    def __post_init__(self) -> None:
        if self.drives < 1:
            raise ValueError(f"--drives must be >= 1, got {self.drives}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"--epsilon must be in [0, 1], got {self.epsilon}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        check_executor(self.executor, self.ray_address)
        if self.name is not None:
            validate_id(self.name, "--name")


@dataclass(frozen=True)
class SessionTask:
    path: Path
    model: Path
    drive_indices: tuple[int, ...]
    drive_seeds: tuple[int, ...]
    drive_ids: tuple[str, ...]
    env_config: JsonObject
    metadata: dict[str, str]
    epsilon: float
    flush_steps: int
    env_id: str = "car-following-v0"
    allow_classes: tuple[str, ...] = ()
    """:attr:`RecordConfig.allow_class`, handed to the worker (not in ``metadata``)."""
    upload: str | None = None
    """Where the finished file goes (a URI); ``path`` is then only its name, written in a
    temporary folder of whichever machine runs the session."""


@dataclass(frozen=True)
class SessionResult:
    path: Path | str
    drives: int
    steps: int
    status: str


class RecordError(OSError):
    """Recording failed; the message says where the partial file is and what to do."""


def session_metadata(
    cfg: RecordConfig, spec: ScenarioSpec, sha256: str, session: str, policy: PolicyRecord
) -> dict[str, str]:
    """The ``shapdrive`` MCAP metadata record: what was driven, by which model, how, and
    what every field of the step messages means (names, units, ranges). ``policy`` is
    the model's ``algo``, layer ``sizes`` and ``activation``."""
    outputs = policy_outputs(str(policy["algo"]), spec.actions)
    clash = set(output_fields(outputs)) & (set(spec.feature_names) | set(spec.reward_terms))
    if clash:
        raise ScenarioError(f"names {sorted(clash)} are used twice in the step message")
    return {
        "schema_version": SCHEMA_VERSION,
        **spec.to_metadata(),
        "policy": json.dumps(policy, sort_keys=True),
        "outputs": json.dumps(outputs),
        "reward": str(spec.env_config.get("reward", "env")),
        "seed": str(cfg.seed),
        "drives_total": str(cfg.drives),
        "epsilon": repr(cfg.epsilon),
        "session": session,
        "model_sha256": sha256,
        "model_name": cfg.model.name,
        "log_time": "ns of simulated time since the session start; drives 1 s apart",
        "package_versions": json.dumps(package_versions(), sort_keys=True),
    }


class PolicyRecord(TypedDict):
    """What the metadata's ``policy`` entry says of the model (:func:`policy_record`)."""

    algo: str
    """``dqn``, ``qrdqn``, ``ppo`` or ``a2c``."""
    sizes: list[list[int]]
    """Each network's layer sizes, inputs first (the scores', then ``V(s)``'s if any)."""
    activation: str
    """A key of :data:`recorder.activations.CODES`."""


def policy_record(model: LoadedModel) -> PolicyRecord:
    """What the metadata says of a loaded model (:class:`recorder.qnet.LoadedModel`): its
    ``algo``, each network's layer ``sizes`` and the ``activation``."""
    net = model.policy
    return {
        "algo": net.algo,
        "sizes": [list(h.sizes) for h in net.heads],
        "activation": model.qnet.activation,
    }


def resolve_env(
    model_meta: JsonMapping, env_id: str | None, overrides: JsonMapping
) -> tuple[str, JsonObject]:
    """The env id and config to drive a model in.

    A model that ``shapdrive train`` wrote names its env and config; ``overrides`` refine
    that config. Any other model needs ``env_id``, and ``overrides`` are its config.
    """
    own = model_meta.get("env_id")
    if env_id is None:
        if own is None:
            raise ValueError(
                "this model was not trained by `shapdrive train`, so its zip does not say "
                "which env it drove: pass --env ENV_ID (and --env-config for its config, "
                "e.g. --env highway-fast-v0)"
            )
        env_id = str(own)
    given = model_meta.get("env_config", {})
    base = dict(as_object(given, "the model's env_config")) if env_id == own else {}
    return env_id, {**base, **dict(overrides)}


def describe_env(
    env_id: str, config: JsonMapping, allow_classes: tuple[str, ...] = ()
) -> ScenarioSpec:
    """Build the env once (validating id, config, its class paths and spaces) and name its
    data. The config recorded is the env's full resolved config (highway-env), or the
    keyword arguments given (other envs)."""
    env = make_env(env_id, config, allow_classes=allow_classes)
    try:
        env.reset(seed=0)
        spec = describe(env, env_id)
    finally:
        env.close()
    return spec if takes_config(env_id) else replace(spec, env_config=dict(config))


def plan(cfg: RecordConfig) -> list[SessionTask]:
    """Check the inputs and the output folder, and split the drives into sessions."""
    model = load_qnet(cfg.model)
    env_id, config = resolve_env(model.meta, cfg.env_id, cfg.env_config)
    spec = describe_env(env_id, config, cfg.allow_class)  # validate here, not in a worker
    inputs, outputs = len(spec.features), len(spec.actions)  # describe: one per value
    check_sizes(model.qnet.sizes, inputs, outputs, f"env {env_id}", cfg.model)
    notice = ids_notice(spec)
    if notice:
        print(notice, file=sys.stderr)
    env_config = {k: spec.env_config[k] for k in sorted(spec.env_config)}
    uri = str(cfg.out).rstrip("/") if storage.is_uri(cfg.out) else None
    out = Path("." if uri else cfg.out)
    if uri is None:
        _check_writable(out)
    sha8 = model.sha256[:8]
    policy = policy_record(model)
    seeds = episode_seeds(cfg.seed, cfg.drives)
    stem = cfg.name or f"{sha8}-s{cfg.seed}"
    tasks = []
    for k in range(min(cfg.workers, cfg.drives)):
        idx = tuple(range(k, cfg.drives, cfg.workers))
        session = stem if cfg.workers == 1 else f"{stem}-w{k}"
        path = out / f"{session}.mcap"
        upload = f"{uri}/{path.name}" if uri else None
        taken = _existing(path, upload)
        if taken is not None and not cfg.overwrite:
            raise FileExistsError(
                f"{taken} exists; choose another --out or --name, or pass --overwrite"
            )
        tasks.append(
            SessionTask(
                path=path,
                model=Path(cfg.model),
                drive_indices=idx,
                drive_seeds=tuple(seeds[i] for i in idx),
                drive_ids=tuple(f"{sha8}-{cfg.seed}-{i:04d}" for i in idx),
                env_config=env_config,
                metadata=session_metadata(cfg, spec, model.sha256, session, policy),
                epsilon=cfg.epsilon,
                flush_steps=cfg.flush_steps,
                env_id=env_id,
                allow_classes=cfg.allow_class,
                upload=upload,
            )
        )
    return tasks


def _existing(path: Path, upload: str | None) -> str | Path | None:
    """The session's file that exists already: the upload target, else the file or its .part."""
    if upload is not None:
        return upload if storage.exists(upload) else None
    return next((p for p in (path, path.with_name(path.name + ".part")) if p.exists()), None)


def ids_notice(spec: ScenarioSpec) -> str | None:
    """The one line said when a road's observation rows cannot be mapped to vehicles."""
    if not spec.scene or spec.vehicle_rows:
        return None
    return (
        f"record: {spec.env_id}'s observation ({spec.observation.get('type')}) does not list "
        "vehicles by row, so no vehicle ids are recorded per row (the scene keeps its ids; "
        "the analysis has no per-vehicle values)"
    )


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe-"):
            pass
    except OSError as e:
        raise PermissionError(
            f"cannot write to {out}: {e.strerror or e}; choose a writable --out folder"
        ) from None


def record_session(task: SessionTask, channel: Channel | None = None) -> SessionResult:
    """Record one session's drives into ``task.path`` (or upload them to ``task.upload``);
    runs inline, in a worker process or in a Ray task. ``channel`` reports each finished
    drive and says when to stop (:mod:`infra.executors`)."""
    channel = channel or Channel()
    if task.upload is None:
        return _record_session(task, channel)
    local = Path(tempfile.mkdtemp(prefix="shapdrive-rec-")) / Path(task.path).name
    result = _record_session(replace(task, path=local), channel)
    upload_file(local, task.upload)
    shutil.rmtree(local.parent, ignore_errors=True)
    return replace(result, path=task.upload)


@dataclass(frozen=True)
class _Session:
    """What every drive of one session shares: its names, message classes, policy and env."""

    task: SessionTask
    spec: ScenarioSpec
    fields: tuple[str, ...]
    """The policy's recorded outputs' field names (:func:`recorder.schema.output_fields`)."""
    step_cls: MessageClass
    event_cls: MessageClass
    policy: ModelPolicy
    env: gym.Env[np.ndarray, int]
    mapper: RowMap | None
    stop_requested: Callable[[], bool]

    @property
    def dt_ns(self) -> int:
        return round(1e9 * self.spec.dt)


def _record_session(task: SessionTask, channel: Channel) -> SessionResult:
    stopping = {"flag": False}

    def _stop(signum: int, frame: FrameType | None) -> None:
        stopping["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    spec = ScenarioSpec.from_metadata(task.metadata)
    fields = tuple(output_fields(outputs_of(task.metadata)))
    rows = spec.vehicle_rows
    Step, Event = message_classes(spec.feature_names, spec.actions, spec.reward_terms, fields, rows)
    policy = ModelPolicy(task.model)
    env = make_env(task.env_id, task.env_config, allow_classes=task.allow_classes)
    session = _Session(
        task,
        spec,
        fields,
        Step,
        Event,
        policy,
        env,
        row_mapper(env.unwrapped, rows),
        lambda: stopping["flag"] or channel.stopping(),
    )
    clock = 0
    steps_total = drives_done = 0
    status = "complete"
    try:
        with DriveFileWriter(
            task.path, task.metadata, task.model.read_bytes(), flush_steps=task.flush_steps
        ) as w:
            for index, seed, drive in zip(
                task.drive_indices, task.drive_seeds, task.drive_ids, strict=True
            ):
                if session.stop_requested():
                    status = "interrupted"
                    break
                n, end_ns, finished = _record_drive(w, session, index, seed, drive, clock)
                clock += end_ns + DRIVE_GAP_NS
                steps_total += n
                drives_done += 1
                channel.progress(1, n)
                if not finished:
                    status = "interrupted"
                    break
            w.finish({"status": status, "drives": drives_done, "steps": steps_total})
    except OSError as e:
        raise RecordError(
            f"writing {task.path} failed: {e.strerror or e}. What was flushed is kept in "
            f"{task.path.name}.part ({drives_done} complete drives); free space or choose "
            "another --out, then record again"
        ) from None
    finally:
        env.close()
        for s, h in old.items():
            signal.signal(s, h)
    return SessionResult(task.path, drives_done, steps_total, status)


def _record_drive(
    w: DriveFileWriter, session: _Session, index: int, seed: int, drive: str, clock: int
) -> tuple[int, int, bool]:
    """Write one drive's start event, its steps and its end event, from ``clock`` [ns].

    Returns the steps written, the drive's end time since ``clock`` [ns], and whether the
    drive ended in the env (terminated or truncated) rather than by a stop request."""
    spec = session.spec
    w.event(session.event_cls(drive=drive, kind=0, index=index, seed=seed, t=0.0), clock)
    ret, last, n = 0.0, None, 0
    capture = _capture(VehicleIds(), session.mapper) if spec.scene else None
    for s in rollout(
        session.env, session.policy, seed, epsilon=session.task.epsilon, capture=capture, dt=spec.dt
    ):
        t_ns = clock + round(s.t * 1e9)
        msg, scene = _step_message(session, drive, s, t_ns)
        w.step(msg, scene, t_ns)
        ret += s.reward
        last, n = s, n + 1
        if session.stop_requested():
            break
    assert last is not None
    end_t = last.t + session.dt_ns / 1e9
    finished = last.terminated or last.truncated
    outcome = ("collision" if last.crashed else "truncated") if finished else "interrupted"
    end = session.event_cls(
        drive=drive,
        kind=1,
        index=index,
        seed=seed,
        t=end_t,
        outcome=outcome,
        collision=last.crashed,
        truncated=last.truncated,
        length=n,
        episode_return=ret,
    )
    for name, value in zip(spec.feature_names, np.asarray(last.next_state).tolist(), strict=True):
        setattr(end, f"final_{name}", value)
    w.event(end, clock + round(end_t * 1e9))
    return n, round(end_t * 1e9), finished


def _step_message(
    session: _Session, drive: str, s: RolloutStep, t_ns: int
) -> tuple[Message, SceneUpdate | None]:
    """One step's ``DriveStep`` message, and its scene (None if the env has none)."""
    spec = session.spec
    msg = session.step_cls(
        drive=drive,
        step=s.index,
        t=s.t,
        action=s.action,
        greedy=s.greedy,
        reward=s.reward,
        collision=s.crashed,
        terminated=s.terminated,
        truncated=s.truncated,
    )
    for name, value in zip(spec.feature_names, s.state.tolist(), strict=True):
        setattr(msg, name, value)
    recorded = session.policy.recorded(s.state)
    for name, value in zip(session.fields, recorded.tolist(), strict=True):
        setattr(msg, name, value)
    named = {identifier(k, "r"): v for k, v in s.terms.items()}
    for term in spec.reward_terms:
        setattr(msg, term, named.get(term, 0.0))
    scene = None
    if s.scene is not None:
        vehicles, in_rows = s.scene
        scene = scene_update(vehicles, t_ns)
        for row, vid in zip(spec.vehicle_rows, in_rows, strict=True):
            setattr(msg, row_field(row), vid or "")
    return msg, scene


def _capture(ids: VehicleIds, mapper: RowMap | None) -> Capture:
    """One drive's capture: ``(env, observation) -> (vehicles, id in each row)``, naming
    vehicles with ``ids`` (one :class:`recorder.scene.VehicleIds` a drive)."""

    def capture(base: AbstractEnv, obs: np.ndarray) -> Scene:
        vehicles = snapshot(base, ids)
        if mapper is None:
            return vehicles, []
        return vehicles, [None if v is None else ids(v) for v in mapper(base, obs)]

    return capture


def record(
    cfg: RecordConfig,
    executor: Executor | None = None,
    progress: ProgressFn | None = None,
) -> list[SessionResult]:
    """Record ``cfg.drives`` drives; ``progress(drives, steps)`` is called as they finish.

    SIGINT and SIGTERM ask every session to end its drive and finish its file.
    """
    tasks = plan(cfg)
    if executor is None and cfg.executor == "ray":
        executor = RayExecutor(cfg.ray_address)
    executor = executor or LocalExecutor(cfg.workers)

    def _stop(signum: int, frame: FrameType | None) -> None:
        executor.request_stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        results = list(executor.map(record_session, tasks, on_progress=progress))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return sorted(results, key=lambda r: str(r.path))

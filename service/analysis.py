"""A loaded analysis: the DQN, the exact explainer, the surrogate forest and the recorded
steps, checked against the manifest before anything is served.

Every number the service returns comes from the analyzer's own code: the same
:class:`analyzer.shapley.MLPShapley` (batch-invariant, so a state's values are the same
bits alone, in a batch, or in ``steps.parquet``), the same
:class:`analyzer.forest.FlatForest` and the same Q-network.
"""

from __future__ import annotations

import json
import logging
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from analyzer.analyze import base_column, shap_column
from analyzer.forest import FlatForest, rule_text
from analyzer.shapley import MLPShapley
from recorder.ids import validate_id
from recorder.names import ACTIONS, FEATURES
from recorder.qnet import load_qnet, sha256_file
from recorder.schema import q_field

log = logging.getLogger(__name__)

REQUIRED = (
    "manifest.json",
    "model.zip",
    "steps.parquet",
    "background.parquet",
    "surrogate_trees.npz",
    "surrogate.skops",
    "fidelity.json",
)
DEFAULT_BASELINE = "analysis"


class AnalysisError(ValueError):
    """The analysis folder cannot be served; the message says what is wrong."""


class NotFound(LookupError):
    """An unknown drive or step."""


@dataclass(frozen=True)
class Computed:
    """The model's view of a batch of states: every array row-aligned with the input."""

    states: np.ndarray  # (n, M)
    q: np.ndarray  # (n, A)
    phi: np.ndarray  # (n, A, M)
    base: np.ndarray  # (A,)
    votes: np.ndarray  # (n, C) forest class shares
    surrogate: np.ndarray  # (n,) action index


class Analysis:
    """Everything one analysis folder serves."""

    def __init__(self, folder: str | Path, *, verify: bool = True) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise AnalysisError(
                f"analysis folder {self.folder} does not exist; make one with "
                "`shapdrive analyze DRIVES --out DIR`"
            )
        missing = [n for n in REQUIRED if not (self.folder / n).is_file()]
        if missing:
            raise AnalysisError(f"{self.folder} is not a complete analysis: it lacks {missing}")
        self.manifest = json.loads((self.folder / "manifest.json").read_text())
        if verify:
            self._verify_hashes()
        if (
            tuple(self.manifest["features"]) != FEATURES
            or tuple(self.manifest["actions"]) != ACTIONS
        ):
            raise AnalysisError(
                f"{self.folder} explains features {self.manifest['features']} and actions "
                f"{self.manifest['actions']}; this service serves {list(FEATURES)} and "
                f"{list(ACTIONS)}"
            )
        self.analysis_id = str(self.manifest["analysis_id"])
        self.model_sha256 = str(self.manifest["model_sha256"])
        model = load_qnet(self.folder / "model.zip")
        if model.sha256 != self.model_sha256:
            raise AnalysisError(
                f"{self.folder / 'model.zip'} has sha256 {model.sha256[:12]}, "
                f"the manifest says {self.model_sha256[:12]}"
            )
        self.qnet = model.qnet
        self.forest = FlatForest.load_npz(self.folder / "surrogate_trees.npz")
        self.forest.warm_up()
        self.selected = tuple(self.manifest["selection"]["selected"])
        self.sel_idx = [FEATURES.index(f) for f in self.selected]
        self.forest_classes = np.asarray(self.forest.classes)
        self.fidelity = json.loads((self.folder / "fidelity.json").read_text())
        self._load_background()
        self._load_steps()
        self.ranges = physical_ranges(self.manifest["env_config"])
        self._bounds = {f: self.ranges[f] for f in self.selected}
        self._class_pos = {int(c): k for k, c in enumerate(self.forest_classes)}

    # -- loading -----------------------------------------------------------------------

    def _verify_hashes(self) -> None:
        expected = self.manifest.get("artefacts")
        if not isinstance(expected, dict) or not expected:
            raise AnalysisError(
                f"{self.folder}/manifest.json lists no artefact hashes; "
                "re-run `shapdrive analyze` with this version"
            )
        for name, sha in expected.items():
            path = self.folder / name
            if not path.is_file():
                raise AnalysisError(f"{path} is listed in the manifest but missing")
            got = sha256_file(path)
            if got != sha:
                raise AnalysisError(
                    f"{path} has sha256 {got[:12]}, the manifest says "
                    f"{sha[:12]}: the analysis was altered; re-run it"
                )

    def _load_background(self) -> None:
        import pyarrow.parquet as pq

        bg = pq.read_table(self.folder / "background.parquet")
        states = np.column_stack([bg.column(f).to_numpy().astype(np.float64) for f in FEATURES])
        weights = bg.column("weight").to_numpy().astype(np.float64)
        self.baseline_spec = str(self.manifest["baseline"]["spec"])
        self._explainers: OrderedDict[Any, MLPShapley] = OrderedDict()
        self._explainers[DEFAULT_BASELINE] = MLPShapley(self.qnet.linears(), states, weights)
        self._explainers[DEFAULT_BASELINE].warm_up()

    def _load_steps(self) -> None:
        import pyarrow.parquet as pq

        t = pq.read_table(self.folder / "steps.parquet")
        self.steps = t
        drives = t.column("drive").to_pylist()
        steps = t.column("step").to_numpy()
        self._row = {(d, int(s)): i for i, (d, s) in enumerate(zip(drives, steps, strict=True))}
        self.x = np.column_stack([t.column(f).to_numpy().astype(np.float64) for f in FEATURES])
        self.q = np.column_stack(
            [t.column(q_field(a)).to_numpy().astype(np.float64) for a in ACTIONS]
        )
        self.phi = np.stack(
            [
                np.column_stack([t.column(shap_column(a, f)).to_numpy() for f in FEATURES])
                for a in ACTIONS
            ],
            axis=1,
        )
        self.base = (
            np.array([t.column(base_column(a))[0].as_py() for a in ACTIONS])
            if t.num_rows
            else np.zeros(len(ACTIONS))
        )
        self.source = {i["path"] for i in self.manifest["inputs"]}
        self.drive_rows: dict[str, list[int]] = {}
        for i, d in enumerate(drives):
            self.drive_rows.setdefault(d, []).append(i)

    # -- explaining --------------------------------------------------------------------

    def explainer(self, baseline: str | Sequence[float] | None) -> tuple[str, MLPShapley]:
        """The explainer for the analysis' baseline or for a reference state (LRU of 32)."""
        if baseline is None or (isinstance(baseline, str) and baseline == DEFAULT_BASELINE):
            return f"{DEFAULT_BASELINE} ({self.baseline_spec})", self._explainers[DEFAULT_BASELINE]
        if isinstance(baseline, str):
            raise ValueError(
                f"unknown baseline {baseline!r}; use {DEFAULT_BASELINE!r} or "
                "{'reference': {feature: value, ...}}"
            )
        key = tuple(float(v) for v in baseline)
        ex = self._explainers.get(key)
        if ex is None:
            ex = MLPShapley(self.qnet.linears(), np.asarray([key]), np.ones(1))
            self._explainers[key] = ex
            self._explainers.move_to_end(DEFAULT_BASELINE, last=False)
            while len(self._explainers) > 33:  # the default stays; the oldest reference goes
                oldest = list(self._explainers)[1]
                del self._explainers[oldest]
        else:
            self._explainers.move_to_end(key)
        name = (
            "reference ("
            + ", ".join(f"{f} = {v:g}" for f, v in zip(FEATURES, key, strict=True))
            + ")"
        )
        return name, ex

    def compute(self, x: np.ndarray, explainer: MLPShapley) -> Computed:
        """Q, exact SHAP and the forest's votes for states ``x (n, M)``, in one pass."""
        exp = explainer.explain(x)
        votes = self.forest.proba(x[:, self.sel_idx])
        surrogate = self.forest_classes[np.argmax(votes, axis=1)]
        return Computed(x, exp.output, exp.values, exp.base, votes, surrogate)

    def recorded(self, drive: str, step: int) -> int:
        """The row of a recorded step; :class:`NotFound` if there is none."""
        validate_id(drive, "drive")
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        row = self._row.get((drive, int(step)))
        if row is None:
            raise NotFound(
                f"drive {drive!r} has no step {step} (it has "
                f"{len(self.drive_rows[drive])} steps, from 0)"
            )
        return row

    def describe(
        self, c: Computed, i: int, *, contrast: str | None = None, counterfactual: bool = True
    ) -> dict[str, Any]:
        """The JSON-ready explanation of row ``i`` of a computation."""
        x = c.states[i]
        q = c.q[i]
        act = int(np.argmax(q))
        phi = c.phi[i]
        sur = int(c.surrogate[i])
        xs = x[self.sel_idx]
        steps = self.forest.path(xs, tree=0)
        leaf_action = ACTIONS[int(self.forest_classes[self.forest.leaf_class(xs, tree=0)])]
        out: dict[str, Any] = {
            "state": dict(zip(FEATURES, x.tolist(), strict=True)),
            "action": ACTIONS[act],
            "q_values": dict(zip(ACTIONS, q.tolist(), strict=True)),
            "shap": {
                a: dict(zip(FEATURES, phi[k].tolist(), strict=True)) for k, a in enumerate(ACTIONS)
            },
            "base_values": dict(zip(ACTIONS, c.base.tolist(), strict=True)),
            "surrogate": {
                "action": ACTIONS[sur],
                "votes": {
                    ACTIONS[int(k)]: float(v)
                    for k, v in zip(self.forest_classes, c.votes[i], strict=True)
                },
                "agrees": sur == act,
                "rule": [
                    {"feature": s.feature, "op": s.op, "threshold": s.threshold, "value": s.value}
                    for s in steps
                ],
                "rule_tree": 0,
                "rule_action": leaf_action,
                "text": rule_text(leaf_action, steps),
            },
            "contrast": None,
            "counterfactual": None,
        }
        if contrast is not None:
            other = ACTIONS.index(contrast)
            diff = phi[act] - phi[other]
            out["contrast"] = {
                "action": ACTIONS[act],
                "other": contrast,
                "shap": dict(zip(FEATURES, diff.tolist(), strict=True)),
                "base": float(c.base[act] - c.base[other]),
                "q_difference": float(q[act] - q[other]),
            }
        if counterfactual:
            out["counterfactual"] = self.counterfactuals(xs, sur)
        return out

    def counterfactuals(self, xs: np.ndarray, current: int) -> dict[str, Any]:
        """For each other action: the smallest change of one selected feature after which
        the forest chooses it, within the physical ranges; None where no single change does."""
        pos = self._class_pos
        out: dict[str, Any] = {}
        targets = [pos[a] for a in range(len(ACTIONS)) if a != current and a in pos]
        found = self.forest.counterfactuals(
            xs, targets, features=self.selected, bounds=self._bounds
        )
        for a in range(len(ACTIONS)):
            if a == current:
                continue
            cf = found.get(pos[a]) if a in pos else None
            out[ACTIONS[a]] = (
                None
                if cf is None
                else {
                    "feature": cf.feature,
                    "from_value": cf.from_value,
                    "to_value": cf.to_value,
                    "delta": cf.delta,
                }
            )
        return out

    def provenance(self, row: int | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "analysis_id": self.analysis_id,
            "model_sha256": self.model_sha256,
            "source": None,
            "drive": None,
            "step": None,
        }
        if row is not None:
            inputs = self.manifest["inputs"]
            out.update(
                {
                    "source": inputs[0]["path"]
                    if len(inputs) == 1
                    else [i["path"] for i in inputs],
                    "drive": self.steps.column("drive")[row].as_py(),
                    "step": int(self.steps.column("step")[row].as_py()),
                }
            )
        return out

    def recorded_context(self, row: int) -> dict[str, Any]:
        col = self.steps.column
        return {
            "t": float(col("t")[row].as_py()),
            "action": col("action")[row].as_py(),
            "greedy": bool(col("greedy")[row].as_py()),
            "reward": float(col("reward")[row].as_py()),
            "collision": bool(col("collision")[row].as_py()),
            "split": col("split")[row].as_py(),
        }

    def recorded_computed(self, rows: Sequence[int]) -> Computed:
        """The analyzer's own values for recorded rows (the default baseline)."""
        idx = np.asarray(rows)
        x = self.x[idx]
        votes = self.forest.proba(x[:, self.sel_idx])
        return Computed(
            x,
            self.q[idx],
            self.phi[idx],
            self.base,
            votes,
            self.forest_classes[np.argmax(votes, axis=1)],
        )

    # -- listing -----------------------------------------------------------------------

    def drives(self) -> list[dict[str, Any]]:
        col = self.steps.column
        reward = col("reward").to_numpy()
        collision = col("collision").to_numpy(zero_copy_only=False)
        out = []
        for d, rows in sorted(self.drive_rows.items()):
            out.append(
                {
                    "id": d,
                    "steps": len(rows),
                    "collision": bool(collision[rows[-1]]),
                    "return": float(reward[rows].sum()),
                    "surrogate_agreement": float(
                        np.mean(col("surrogate_agrees").to_numpy(zero_copy_only=False)[rows])
                    ),
                }
            )
        return out

    def drive(self, drive: str) -> dict[str, Any]:
        validate_id(drive, "drive")
        rows = self.drive_rows.get(drive)
        if rows is None:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        col = self.steps.column
        steps = []
        for r in rows:
            steps.append(
                {
                    "step": int(col("step")[r].as_py()),
                    "t": float(col("t")[r].as_py()),
                    "state": dict(zip(FEATURES, self.x[r].tolist(), strict=True)),
                    "action": col("action")[r].as_py(),
                    "q_values": dict(zip(ACTIONS, self.q[r].tolist(), strict=True)),
                    "shap": {
                        a: dict(zip(FEATURES, self.phi[r, k].tolist(), strict=True))
                        for k, a in enumerate(ACTIONS)
                    },
                    "surrogate_action": col("surrogate_action")[r].as_py(),
                    "reward": float(col("reward")[r].as_py()),
                    "collision": bool(col("collision")[r].as_py()),
                }
            )
        return {
            "id": drive,
            "base_values": dict(zip(ACTIONS, self.base.tolist(), strict=True)),
            "steps": steps,
        }

    def timeline(self, drive: str) -> Path:
        """The drive's ``.rrd`` inside this analysis (the id is checked before any path is
        formed, and the path must stay inside the folder)."""
        validate_id(drive, "drive")
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        folder = (self.folder / "timelines").resolve()
        path = (folder / f"{drive}.rrd").resolve()
        if path.parent != folder or not path.is_file():
            raise NotFound(
                f"no timeline for drive {drive!r}; write it with "
                f"`shapdrive timeline {self.folder} --drive {drive}`"
            )
        return path

    def summary(self) -> dict[str, Any]:
        m = self.manifest
        return {
            "analysis_id": self.analysis_id,
            "model_sha256": self.model_sha256,
            "features": m["features"],
            "actions": m["actions"],
            "selection": m["selection"],
            "importance": m["importance"],
            "fidelity": m["fidelity"],
            "baseline": m["baseline"],
            "forest": m["forest"],
            "steps": m["steps"],
            "drives": m["drives"],
            "env_config": m["env_config"],
            "ranges": {f: list(r) for f, r in self.ranges.items()},
        }


def physical_ranges(env_config: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """Values a what-if state may take: gaps within the sensor range [m], speeds within
    highway-env's +-40 m/s. Outside them the network is extrapolating, not explaining."""
    from highway_env.vehicle.kinematics import Vehicle

    vmax = float(Vehicle.MAX_SPEED)
    sensor = float(env_config.get("sensor_range", 100.0))
    return {
        "d": (0.0, sensor),
        "ego_vx": (-vmax, vmax),
        "ego_vy": (-vmax, vmax),
        "front_vx": (-vmax, vmax),
        "front_vy": (-vmax, vmax),
    }

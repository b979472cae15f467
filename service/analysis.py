"""A loaded analysis: the DQN, its explainer, the surrogate forest and the recorded steps,
checked against the manifest before anything is served. Its names (features, actions,
groups), units and ranges are the manifest's.

Every number the service returns comes from the analyzer's own code: the same
:class:`analyzer.explainer.Explainer` with the analysis' settings (exact or sampled,
batch-invariant, so a state's values are the same bits alone, in a batch, or in
``steps.parquet``), the same :class:`analyzer.forest.FlatForest` and the same Q-network.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from analyzer.artefacts import (
    MODEL,
    REQUIRED,
    AnalysisFileError,
    AnalysisFolder,
    recorded_ranges,
    remake_command,
)
from analyzer.explainer import Explainer
from analyzer.forest import RuleStep, rule_text, warm_up
from analyzer.forest.counterfactuals import counterfactuals
from analyzer.rules import (
    HIGH_INCLUSIVE,
    LOW_INCLUSIVE,
    intervals_text,
    merge_path,
    threshold_units,
)
from analyzer.step_store import arrays, open_store
from infra.ids import validate_id
from recorder.qnet import load_qnet
from service import summary as overview
from service.outcomes import Outcomes
from service.page_budget import PageBudget

log = logging.getLogger(__name__)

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
    se: np.ndarray | None = None  # (n, A, M): sampled values' standard errors
    group_phi: np.ndarray | None = None  # (n, A, G): the groups' exact values


class Analysis:
    """Everything one analysis folder serves."""

    def __init__(
        self,
        folder: str | Path,
        *,
        verify: bool = True,
        sample_threads: int = 1,
        step_store: bool = True,
    ) -> None:
        """``step_store=False`` reads the steps from the Parquet into memory, as before the
        step store (:mod:`analyzer.step_store`): the reference its answers are tested against."""
        self.sample_threads = sample_threads
        try:
            self.store = AnalysisFolder(folder, require=REQUIRED)
            if verify:
                self.store.verify()
        except AnalysisFileError as e:
            raise AnalysisError(str(e)) from None
        self.folder = self.store.folder
        m = self.store.manifest
        self.manifest = m.raw
        self.features: tuple[str, ...] = m.features
        self.feature_set = frozenset(self.features)
        self.actions: tuple[str, ...] = m.actions
        self.feature_specs = m.feature_specs
        self._units, self._normalised = threshold_units(self.feature_specs)
        self.analysis_id = m.analysis_id
        self.model_sha256 = m.model_sha256
        model = load_qnet(
            self.store.path(MODEL),
            inputs=len(self.features),
            outputs=len(self.actions),
            against=f"analysis {self.analysis_id}",
        )
        if model.sha256 != self.model_sha256:
            raise AnalysisError(
                f"{self.store.path(MODEL)} has sha256 {model.sha256[:12]}, "
                f"the manifest says {self.model_sha256[:12]}"
            )
        self.qnet = model.qnet
        self.policy = model.policy
        self.score_kind = "logit" if m.score_label == "logit" else "q"
        self.extra_outputs = [o["name"] for o in m.outputs if o["kind"] not in ("q", "logit")]
        self.forest = self.store.read_forest()
        self.viper = self.store.read_viper()
        warm_up(self.forest)  # the kernels compiled, the forest's sweep index built
        self.shap_method = str(m.raw["shap"]["method"])
        self.groups: dict[str, list[str]] = dict(m.raw["shap"].get("groups") or {})
        self.selected = m.selected
        self.sel_idx = [self.features.index(f) for f in self.selected]
        self.forest_classes = np.asarray(self.forest.classes)
        self.fidelity = self.store.read_fidelity()
        self._load_background()
        self.source = {i["path"] for i in self.manifest["inputs"]}
        self.base = self.store.base_values()
        if step_store:
            self._map_steps()
        else:
            self._load_steps()
        self.recorded_ranges = m.recorded_ranges or recorded_ranges(self.features, self.x)
        self.constant = {f: lo for f, (lo, hi) in self.recorded_ranges.items() if lo == hi}
        """Features that never vary in the recording, and their one value."""
        self.outcomes = Outcomes.load(self.store)
        self.ranges = m.ranges
        self._bounds = {f: _finite(self.ranges[f]) for f in self.selected}
        self._class_pos = {int(c): k for k, c in enumerate(self.forest_classes)}
        self.overview = overview.load(self)  # GET /summary, /dependence, /drives
        self.pages = PageBudget(self._mapped)
        """The store's mapped pages of this process (:meth:`trim`)."""

    # -- loading -----------------------------------------------------------------------

    def _load_background(self) -> None:
        states, weights = self.store.read_background()
        self.baseline_spec = str(self.manifest["baseline"]["spec"])
        self._explainers: OrderedDict[Any, Explainer] = OrderedDict()
        self._explainers[DEFAULT_BASELINE] = self._explainer_for(states, weights)
        self._explainers[DEFAULT_BASELINE].warm_up()

    def _explainer_for(self, states: np.ndarray, weights: np.ndarray) -> Explainer:
        """The analysis' own explainer (its method, groups and sampling settings)."""
        try:
            return Explainer.from_manifest(
                self.qnet.linears(), states, weights, self.manifest, self.qnet.activation
            )
        except ValueError as e:
            raise AnalysisError(
                f"{self.folder}: {e}; remake it with `{remake_command(self.folder)}`"
            ) from None

    def _map_steps(self) -> None:
        """The steps from the memory-mapped store (built or rebuilt first if need be): the
        arrays are read-only views of the mapping, shared by every process through the page
        cache, and a recorded step is found by binary search in its drive's rows."""
        try:
            s = open_store(self.store)
        except ValueError as e:
            raise AnalysisError(str(e)) from None
        self.steps = s.table
        self.x, self.q, self.phi, self.se, self.group_phi = s.x, s.q, s.phi, s.se, s.group_phi
        self.drive_rows: Mapping[str, Sequence[int]] = s.drive_rows
        self.drive_table: Any | None = s.drives
        self.action_counts: dict[str, int] | None = s.action_counts
        self.first_drive = s.drive_rows.first()
        self._find = s.find
        self._mapped = s
        self.interactions: dict[str, Any] | bool | None = s.interactions

    def _load_steps(self) -> None:
        """The whole steps table in memory, with one dict entry per step (the reference)."""
        t = self.store.read_steps()
        self.steps = t
        drives = t.column("drive").to_pylist()
        steps = t.column("step").to_numpy()
        row = {(d, int(s)): i for i, (d, s) in enumerate(zip(drives, steps, strict=True))}
        made = arrays(self.store, t)
        self.x, self.q, self.phi = made["x"], made["q"], made["phi"]
        self.se, self.group_phi = made["se"], made["group_phi"]
        drive_rows: dict[str, list[int]] = {}
        for i, d in enumerate(drives):
            drive_rows.setdefault(d, []).append(i)
        self.drive_rows = drive_rows
        self.drive_table, self.action_counts = None, None
        self._mapped = None
        self.interactions = False  # read by the summary from interactions.parquet
        self.first_drive = min(drive_rows, default=None)
        self._find = lambda drive, step: row.get((drive, int(step)))

    def trim(self) -> bool:
        """Give back this process' mapped pages of the step store past the budget
        (:class:`service.page_budget.PageBudget`): called after each request and job, it
        bounds the resident set at any number of steps; whether it gave them back."""
        return self.pages.trim()

    # -- explaining --------------------------------------------------------------------

    def explainer(self, baseline: str | Sequence[float] | None) -> tuple[str, Explainer]:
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
            ex = self._explainer_for(np.asarray([key]), np.ones(1))
            self._explainers[key] = ex
            self._explainers.move_to_end(DEFAULT_BASELINE, last=False)
            while len(self._explainers) > 33:  # the default stays; the oldest reference goes
                oldest = list(self._explainers)[1]
                del self._explainers[oldest]
        else:
            self._explainers.move_to_end(key)
        name = (
            "reference ("
            + ", ".join(f"{f} = {v:g}" for f, v in zip(self.features, key, strict=True))
            + ")"
        )
        return name, ex

    def compute(self, x: np.ndarray, explainer: Explainer) -> Computed:
        """Q, SHAP (and the groups') and the forest's votes for states ``x (n, M)``."""
        e = explainer.explain(x)
        votes = self.forest.proba(x[:, self.sel_idx])
        surrogate = self.forest_classes[np.argmax(votes, axis=1)]
        return Computed(x, e.output, e.values, e.base, votes, surrogate, e.se, e.group_values)

    def recorded(self, drive: str, step: int) -> int:
        """The row of a recorded step; :class:`NotFound` if there is none."""
        validate_id(drive, "drive")
        row = self._find(drive, step)  # one search; which one missed is asked only on a miss
        if row is not None:
            return row
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        raise NotFound(
            f"drive {drive!r} has no step {step} (it has "
            f"{len(self.drive_rows[drive])} steps, from 0)"
        )

    def _viper_rule(self, xs: np.ndarray, dqn_action: int) -> dict[str, Any] | None:
        """The VIPER tree's path for the selected features ``xs``: its decision."""
        if self.viper is None:
            return None
        steps = self.viper.path(xs, tree=0)
        action = int(np.asarray(self.viper.classes)[self.viper.leaf_class(xs, tree=0)])
        name = self.actions[action]
        return {"action": name, "agrees": action == dqn_action, **self.rule(name, steps)}

    def rule(self, action: str, steps: Sequence[RuleStep]) -> dict[str, Any]:
        """A path's fields in an answer: the raw tests, their intervals and both texts."""
        intervals = merge_path(steps, self._units, self._normalised)
        return {
            "rule": [
                {"feature": s.feature, "op": s.op, "threshold": s.threshold, "value": s.value}
                for s in steps
            ],
            "rule_intervals": [
                {
                    "feature": i.feature,
                    "low": i.low,
                    "high": i.high,
                    "low_inclusive": LOW_INCLUSIVE,
                    "high_inclusive": HIGH_INCLUSIVE,
                    "value": i.value,
                    "unit": i.unit,
                    "normalised": i.normalised,
                    "text": i.text(),
                }
                for i in intervals
            ],
            "text": intervals_text(action, intervals),
            "raw_text": rule_text(action, steps),
        }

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
        features, actions = self.features, self.actions
        leaf_action = actions[int(self.forest_classes[self.forest.leaf_class(xs, tree=0)])]
        scores = dict(zip(actions, q.tolist(), strict=True))
        out: dict[str, Any] = {
            "state": dict(zip(features, x.tolist(), strict=True)),
            "action": actions[act],
            "score_kind": self.score_kind,
            "scores": scores,
            "q_values": scores if self.score_kind == "q" else None,
            "logits": scores if self.score_kind == "logit" else None,
            "outputs": self.other_outputs(x),
            "shap": {
                a: dict(zip(features, phi[k].tolist(), strict=True)) for k, a in enumerate(actions)
            },
            "shap_se": None
            if c.se is None
            else {
                a: dict(zip(features, c.se[i, k].tolist(), strict=True))
                for k, a in enumerate(actions)
            },
            "group_shap": None
            if c.group_phi is None
            else {
                a: dict(zip(self.groups, c.group_phi[i, k].tolist(), strict=True))
                for k, a in enumerate(actions)
            },
            "base_values": dict(zip(actions, c.base.tolist(), strict=True)),
            "surrogate": {
                "action": actions[sur],
                "votes": {
                    actions[int(k)]: float(v)
                    for k, v in zip(self.forest_classes, c.votes[i], strict=True)
                },
                "agrees": sur == act,
                **self.rule(leaf_action, steps),
                "rule_tree": 0,
                "rule_action": leaf_action,
                "viper": self._viper_rule(xs, act),
            },
            "contrast": None,
            "counterfactual": None,
        }
        if contrast is not None:
            other = actions.index(contrast)
            diff = phi[act] - phi[other]
            out["contrast"] = {
                "action": actions[act],
                "other": contrast,
                "shap": dict(zip(features, diff.tolist(), strict=True)),
                "base": float(c.base[act] - c.base[other]),
                "q_difference": float(q[act] - q[other]),
            }
        if counterfactual:
            out["counterfactual"] = self.counterfactuals(xs, sur)
        return out

    def other_outputs(self, x: np.ndarray) -> dict[str, float]:
        """The policy's outputs besides the scores at state ``x``, by their recorded names
        (in recorded order): what the recorder wrote for a recorded state, to the bit."""
        if not self.extra_outputs:
            return {}
        rest = self.policy.recorded(np.asarray(x, dtype=np.float32))[len(self.actions) :]
        return dict(zip(self.extra_outputs, rest.tolist(), strict=True))

    def counterfactuals(self, xs: np.ndarray, current: int) -> dict[str, Any]:
        """For each other action: the smallest change of one selected feature after which
        the forest chooses it, within the physical ranges; None where no single change does."""
        pos = self._class_pos
        out: dict[str, Any] = {}
        n = len(self.actions)
        targets = [pos[a] for a in range(n) if a != current and a in pos]
        found = counterfactuals(
            self.forest, xs, targets, features=self.selected, bounds=self._bounds
        )
        for a in range(n):
            if a == current:
                continue
            cf = found.get(pos[a]) if a in pos else None
            out[self.actions[a]] = (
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
            None if self.se is None else self.se[idx],
            None if self.group_phi is None else self.group_phi[idx],
        )

    # -- listing -----------------------------------------------------------------------

    def drives(
        self,
        offset: int = 0,
        limit: int = overview.DRIVES_PAGE,
        collision: bool | None = None,
        cursor: str | None = None,
    ) -> tuple[int, list[dict[str, Any]], str | None]:
        """A page of the drives (:meth:`service.summary.Overview.page`)."""
        if cursor is not None:
            validate_id(cursor, "cursor")
        return self.overview.page(offset, limit, collision, cursor)

    def drive_page(
        self, drive: str, cursor: int | None, limit: int
    ) -> tuple[Sequence[int], int | None]:
        """The rows of a page of drive ``drive``'s steps: ``limit`` of them from the first
        whose step is ``cursor`` or after it, and the step the next page starts at (None
        on the last)."""
        validate_id(drive, "drive")
        rows = self.drive_rows.get(drive)
        if rows is None:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        first = 0
        if cursor is not None:
            steps = self.steps.column("step")
            lo, hi = rows[0], rows[-1] + 1  # the rows of a drive are contiguous
            first = int(np.searchsorted(steps.slice(lo, hi - lo).to_numpy(), cursor))
        page = rows[first : first + limit]
        more = first + limit < len(rows)
        nxt = int(self.steps.column("step")[rows[first + limit]].as_py()) if more else None
        return page, nxt

    def drive(
        self, drive: str, cursor: int | None = None, limit: int = overview.STEPS_PAGE
    ) -> dict[str, Any]:
        """A page of the drive's steps (:meth:`drive_page`), with ``next_cursor``."""
        rows, nxt = self.drive_page(drive, cursor, limit)
        col = self.steps.column
        steps = []
        for r in rows:
            steps.append(
                {
                    "step": int(col("step")[r].as_py()),
                    "t": float(col("t")[r].as_py()),
                    "state": dict(zip(self.features, self.x[r].tolist(), strict=True)),
                    "action": col("action")[r].as_py(),
                    "scores": (scores := dict(zip(self.actions, self.q[r].tolist(), strict=True))),
                    "q_values": scores if self.score_kind == "q" else None,
                    "shap": {
                        a: dict(zip(self.features, self.phi[r, k].tolist(), strict=True))
                        for k, a in enumerate(self.actions)
                    },
                    "surrogate_action": col("surrogate_action")[r].as_py(),
                    "reward": float(col("reward")[r].as_py()),
                    "collision": bool(col("collision")[r].as_py()),
                }
            )
        return {
            "id": drive,
            "base_values": dict(zip(self.actions, self.base.tolist(), strict=True)),
            "total_steps": len(self.drive_rows[drive]),
            "steps": steps,
            "next_cursor": nxt,
        }

    def scene(
        self, drive: str, cursor: int | None = None, limit: int = overview.STEPS_PAGE
    ) -> dict[str, Any]:
        """The drive's vehicles at every step (``scene.parquet``), for the page's top-down
        view: ``steps[k]`` lists step k's boxes [m, rad], with each car's values where the
        recording names the vehicle in each row (:mod:`service.scene`). Empty where the env
        had no road. A page of ``limit`` steps from step ``cursor``; ``next_cursor`` starts
        the next."""
        from service.scene import drive_scene

        validate_id(drive, "drive")
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        made = (self.manifest.get("vehicles") or {}).get("table") is not None
        rows = self.store.manifest.vehicle_rows if made else ()
        n = len(self.drive_rows[drive])
        return drive_scene(self.store, drive, n, self.actions, rows, cursor or 0, limit)

    def drive_outcomes(self, drive: str) -> dict[str, Any]:
        """``GET /drives/{id}/outcomes``: the drive's crash (if it crashed), and at each
        branched step what every action would have led to and the outcome Shapley values;
        empty for a drive that was not branched."""
        validate_id(drive, "drive")
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        return {
            "id": drive,
            "players": list(self.outcomes.players),
            "crash": self.outcomes.crash(drive),
            "steps": self.outcomes.drive(drive),
        }

    def step_outcomes(self, row: int) -> dict[str, Any] | None:
        """The branch outcomes of a recorded row, or None if its step was not branched."""
        col = self.steps.column
        return self.outcomes.step(col("drive")[row].as_py(), int(col("step")[row].as_py()))

    def timeline(self, drive: str) -> Path:
        """The drive's ``.rrd``, made from the Parquet if it is missing
        (:func:`analyzer.timeline.ensure_timeline`: cached, written atomically). The id is
        checked before any path is formed, and the path must stay inside the folder. This
        blocks for as long as the timeline takes to write: call it from a thread."""
        from analyzer.timeline import ensure_timeline

        validate_id(drive, "drive")
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")
        return ensure_timeline(self.store, drive)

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
            "env_id": m["env_id"],
            "env_config": m["env_config"],
            "feature_specs": m["feature_specs"],
            "groups": m.get("groups", {}),
            "shap": m["shap"],
            "ranges": {f: list(r) for f, r in self.ranges.items()},
            "recorded_ranges": {f: list(r) for f, r in self.recorded_ranges.items()},
            "constant_features": self.constant,
            "example_state": m["example_state"],
            "policy": self.store.manifest.policy_label,
            "score_kind": self.score_kind,
            "score_label": self.store.manifest.score_label,
            "outputs": self.store.manifest.outputs,
        }


def _finite(bound: tuple[float | None, float | None]) -> tuple[float, float]:
    lo, hi = bound
    return (-np.inf if lo is None else lo, np.inf if hi is None else hi)

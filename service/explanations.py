"""Why the policy chose its action at a state or a recorded step: the scores, SHAP values
(and the groups'), the surrogate forest's vote and rule, the VIPER tree's rule, a
contrast between two actions and single-feature counterfactuals.

Every number comes from the analyzer's own code: the same
:class:`analyzer.explainer.Explainer` with the analysis' settings (exact or sampled,
batch-invariant, so a state's values are the same bits alone, in a batch, or in
``steps.parquet``), the same :class:`analyzer.forest.FlatForest` and the same network.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from analyzer.artefacts import remake_command
from analyzer.explainer import Explainer
from analyzer.forest import RuleStep, rule_text
from analyzer.forest.counterfactuals import counterfactuals
from analyzer.rules import HIGH_INCLUSIVE, LOW_INCLUSIVE, intervals_text, merge_path
from infra.jsontypes import JsonObject
from service.artefacts import AnalysisError, Artefacts, class_positions
from service.catalogue import DriveCatalogue

DEFAULT_BASELINE = "analysis"
REFERENCES = 32
"""Reference-state explainers kept besides the analysis' own (least recently used go)."""

Baseline = tuple[float, ...]
"""A reference state in feature order [unit]: the explainer's one background row."""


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
    rounds: np.ndarray | None = None  # (n,) sampling rounds; None: exact or not recorded
    reached: np.ndarray | None = None  # (n,) largest SE <= target_se; None: exact
    target_se: float | None = None  # the SE sampling stopped at [score]; None: exact


def _finite(bound: tuple[float | None, float | None]) -> tuple[float, float]:
    lo, hi = bound
    return (-np.inf if lo is None else lo, np.inf if hi is None else hi)


class Explanations:
    """The explanations of one analysis, of any state or recorded step."""

    def __init__(self, artefacts: Artefacts, catalogue: DriveCatalogue) -> None:
        a = self.artefacts = artefacts
        self.catalogue = catalogue
        self._units, self._normalised = a.thresholds()
        self._classes = np.asarray(a.forest.classes)
        self._class_pos = class_positions(a.forest)
        self._bounds = {f: _finite(a.ranges[f]) for f in a.selected}
        states, weights = a.store.read_background()
        self._default = self._explainer_for(states, weights)
        self._default.warm_up()
        self._references: OrderedDict[Baseline, Explainer] = OrderedDict()

    def _explainer_for(self, states: np.ndarray, weights: np.ndarray) -> Explainer:
        """The analysis' own explainer (its method, groups and sampling settings)."""
        a = self.artefacts
        try:
            return Explainer.from_manifest(
                a.qnet.linears(), states, weights, a.manifest.model, a.qnet.activation
            )
        except ValueError as e:
            raise AnalysisError(
                f"{a.folder}: {e}; remake it with `{remake_command(a.folder)}`"
            ) from None

    def explainer(self, baseline: str | Sequence[float] | None) -> tuple[str, Explainer]:
        """The explainer for the analysis' baseline or for a reference state (LRU of 32)."""
        if baseline is None or (isinstance(baseline, str) and baseline == DEFAULT_BASELINE):
            return f"{DEFAULT_BASELINE} ({self.artefacts.baseline_spec})", self._default
        if isinstance(baseline, str):
            raise ValueError(
                f"unknown baseline {baseline!r}; use {DEFAULT_BASELINE!r} or "
                "{'reference': {feature: value, ...}}"
            )
        key = tuple(float(v) for v in baseline)
        ex = self._references.get(key)
        if ex is None:
            ex = self._explainer_for(np.asarray([key]), np.ones(1))
            self._references[key] = ex
            while len(self._references) > REFERENCES:  # the oldest reference goes
                self._references.popitem(last=False)
        else:
            self._references.move_to_end(key)
        values = zip(self.artefacts.features, key, strict=True)
        return "reference (" + ", ".join(f"{f} = {v:g}" for f, v in values) + ")", ex

    def compute(
        self, x: np.ndarray, explainer: Explainer, target_se: float | None = None
    ) -> Computed:
        """Q, SHAP (and the groups') and the forest's votes for states ``x (n, M)``;
        sampled values to ``target_se`` [score] if given, else to the analysis' tolerance."""
        e = explainer.explain(x, target_se=None if explainer.sampler is None else target_se)
        votes = self.artefacts.forest.proba(x[:, self.artefacts.sel_idx])
        surrogate = self._classes[np.argmax(votes, axis=1)]
        return Computed(
            x,
            e.output,
            e.values,
            e.base,
            votes,
            surrogate,
            e.se,
            e.group_values,
            e.rounds,
            e.reached,
            e.target_se,
        )

    def recorded_computed(self, rows: Sequence[int]) -> Computed:
        """The analyzer's own values for recorded rows (the default baseline)."""
        c, idx = self.catalogue, np.asarray(rows)
        x = c.x[idx]
        votes = self.artefacts.forest.proba(x[:, self.artefacts.sel_idx])
        se = None if c.se is None else c.se[idx]
        sampler = self._default.sampler
        tol = None if se is None or sampler is None else sampler.tolerance
        # the steps table keeps no rounds; whether a step reached the tolerance, its SEs say
        reached = None if se is None or tol is None else se.reshape(len(idx), -1).max(1) <= tol
        return Computed(
            x,
            c.q[idx],
            c.phi[idx],
            self.artefacts.base,
            votes,
            self._classes[np.argmax(votes, axis=1)],
            se,
            None if c.group_phi is None else c.group_phi[idx],
            None,
            reached,
            tol,
        )

    def rule(self, action: str, steps: Sequence[RuleStep]) -> JsonObject:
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

    def _viper_rule(self, xs: np.ndarray, dqn_action: int) -> JsonObject | None:
        """The VIPER tree's path for the selected features ``xs``: its decision."""
        viper = self.artefacts.viper
        if viper is None:
            return None
        steps = viper.path(xs, tree=0)
        action = int(np.asarray(viper.classes)[viper.leaf_class(xs, tree=0)])
        name = self.artefacts.actions[action]
        return {"action": name, "agrees": action == dqn_action, **self.rule(name, steps)}

    def _surrogate(self, c: Computed, i: int, xs: np.ndarray, act: int) -> JsonObject:
        """The forest's vote at row ``i``, tree 0's rule and the VIPER tree's."""
        forest, actions = self.artefacts.forest, self.artefacts.actions
        sur = int(c.surrogate[i])
        steps = forest.path(xs, tree=0)
        leaf_action = actions[int(self._classes[forest.leaf_class(xs, tree=0)])]
        return {
            "action": actions[sur],
            "votes": {
                actions[int(k)]: float(v) for k, v in zip(self._classes, c.votes[i], strict=True)
            },
            "agrees": sur == act,
            **self.rule(leaf_action, steps),
            "rule_tree": 0,
            "rule_action": leaf_action,
            "viper": self._viper_rule(xs, act),
        }

    def _per_action(self, values: np.ndarray, names: Sequence[str]) -> JsonObject:
        """``values (A, K)`` as {action: {name: value}}."""
        return {
            a: dict(zip(names, values[k].tolist(), strict=True))
            for k, a in enumerate(self.artefacts.actions)
        }

    def _contrast(self, c: Computed, i: int, act: int, contrast: str) -> JsonObject:
        """phi(act) - phi(other) at row ``i``: why ``act`` and not ``contrast`` [score]."""
        features, actions = self.artefacts.features, self.artefacts.actions
        other = actions.index(contrast)
        diff = c.phi[i][act] - c.phi[i][other]
        return {
            "action": actions[act],
            "other": contrast,
            "shap": dict(zip(features, diff.tolist(), strict=True)),
            "base": float(c.base[act] - c.base[other]),
            "q_difference": float(c.q[i][act] - c.q[i][other]),
        }

    def describe(
        self,
        c: Computed,
        i: int,
        *,
        contrast: str | None = None,
        counterfactual: bool = True,
        target_se: float | None = None,
    ) -> JsonObject:
        """The JSON-ready explanation of row ``i`` of a computation; ``target_se``: the SE
        the request asked for, if it did (an exact analysis' answer says it does not apply)."""
        a = self.artefacts
        x, q = c.states[i], c.q[i]
        act = int(np.argmax(q))
        xs = x[a.sel_idx]
        scores = dict(zip(a.actions, q.tolist(), strict=True))
        out: JsonObject = {
            "state": dict(zip(a.features, x.tolist(), strict=True)),
            "action": a.actions[act],
            "score_kind": a.score_kind,
            "scores": scores,
            "q_values": scores if a.score_kind == "q" else None,
            "logits": scores if a.score_kind == "logit" else None,
            "outputs": dict(self.other_outputs(x)),
            "shap": self._per_action(c.phi[i], a.features),
            "shap_se": None if c.se is None else self._per_action(c.se[i], a.features),
            **self._precision(c, i, target_se),
            "group_shap": None
            if c.group_phi is None
            else self._per_action(c.group_phi[i], list(a.groups)),
            "base_values": dict(zip(a.actions, c.base.tolist(), strict=True)),
            "surrogate": self._surrogate(c, i, xs, act),
            "contrast": None if contrast is None else self._contrast(c, i, act, contrast),
            "counterfactual": None,
        }
        if counterfactual:
            out["counterfactual"] = self.counterfactuals(xs, int(c.surrogate[i]))
        return out

    def _precision(self, c: Computed, i: int, asked: float | None) -> JsonObject:
        """How precise row ``i``'s values are: the method, the SE target, the rounds,
        whether it was reached, and a warning if not (or if ``asked`` cannot apply)."""
        method = self.artefacts.manifest.model.shap.method
        if c.se is None or c.target_se is None:
            exact = method == "exact" and asked is not None
            return {
                "shap_method": method,
                "target_se": None,
                "rounds": None,
                "reached": None,
                "warning": "the values are exact: target_se does not apply" if exact else None,
            }
        reached = None if c.reached is None else bool(c.reached[i])
        rounds = None if c.rounds is None else int(c.rounds[i])
        out: JsonObject = {
            "shap_method": method,
            "target_se": c.target_se,
            "rounds": rounds,
            "reached": reached,
            "warning": None,
        }
        if reached is False:
            sampler = self._default.sampler
            cap = "" if sampler is None else f" ({sampler.max_rounds} rounds)"
            out["warning"] = (
                f"the standard error target {c.target_se:g} was not reached within the "
                f"round limit{cap}: the largest standard error is {float(c.se[i].max()):.3g}; "
                "these values are as precise as the limit allows (a larger target_se "
                "answers sooner)"
            )
        return out

    def other_outputs(self, x: np.ndarray) -> dict[str, float]:
        """The policy's outputs besides the scores at state ``x``, by their recorded names
        (in recorded order): what the recorder wrote for a recorded state, to the bit."""
        a = self.artefacts
        if not a.extra_outputs:
            return {}
        rest = a.policy.recorded(np.asarray(x, dtype=np.float32))[len(a.actions) :]
        return dict(zip(a.extra_outputs, rest.tolist(), strict=True))

    def counterfactuals(self, xs: np.ndarray, current: int) -> JsonObject:
        """For each other action: the smallest change of one selected feature after which
        the forest chooses it, within the physical ranges; None where no single change does."""
        pos: Mapping[int, int] = self._class_pos
        a = self.artefacts
        n = len(a.actions)
        targets = [pos[k] for k in range(n) if k != current and k in pos]
        found = counterfactuals(a.forest, xs, targets, features=a.selected, bounds=self._bounds)
        out: JsonObject = {}
        for k in range(n):
            if k == current:
                continue
            cf = found.get(pos[k]) if k in pos else None
            out[a.actions[k]] = (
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

    def provenance(self, row: int | None = None) -> JsonObject:
        """Which analysis (and model) an answer comes from; for a recorded row, which file,
        drive and step."""
        a = self.artefacts
        out: JsonObject = {
            "analysis_id": a.analysis_id,
            "model_sha256": a.model_sha256,
            "source": None,
            "drive": None,
            "step": None,
        }
        if row is not None:
            paths = a.input_paths
            drive, step = self.catalogue.drive_and_step(row)
            out.update(
                {
                    "source": paths[0] if len(paths) == 1 else list(paths),
                    "drive": drive,
                    "step": step,
                }
            )
        return out

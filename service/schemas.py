"""The API's request and response models.

The request models name the analysis' own features and actions, so they are built when
the app is created (:func:`build_models`), from the manifest: the OpenAPI schema names
exactly the fields the model reads, with their units and ranges. Each feature is a field
aliased to its name (``f0``, ``f1``, ... inside), so that no name can collide with
pydantic's own attributes. The response models are the same for every analysis.

No ``from __future__ import annotations`` here: the models built inside
:func:`build_models` annotate with local names, which pydantic must see as objects.
"""

from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol, cast

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from analyzer.artefacts import Manifest
from infra.ids import ID_PATTERN
from infra.jsontypes import JsonObject, JsonValue

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class ExplainBody(Protocol):
    """What the routes read of a ``POST /explain`` body (an analysis' ``ExplainRequest``,
    which :func:`build_models` makes and FastAPI validates)."""

    state: BaseModel | None
    drive: str | None
    step: int | None
    baseline: object
    """``"analysis"``, a ``Reference`` or None."""
    contrast: str | None
    counterfactual: bool
    target_se: float | None
    """The SE at which sampling stops [score units]; None: the analysis' own."""


class ReferenceBody(Protocol):
    """A ``Reference`` baseline: the reference state."""

    reference: BaseModel


class BatchBody(Protocol):
    """What the routes read of a ``POST /explain/batch`` body (a ``BatchRequest``)."""

    states: list[BaseModel]
    baseline: object
    contrast: str | None
    counterfactual: bool
    target_se: float | None


TargetSe = Annotated[
    float,
    Field(
        strict=True,
        gt=0,
        allow_inf_nan=False,
        description="sampled analyses: sample each state until its largest standard error "
        "is at most this [score units, as Q], in place of the analysis' own tolerance (at "
        "most the analysis' round limit: see `reached`); ignored where the values are exact",
    ),
]


@dataclass(frozen=True)
class ApiModels:
    """The request models of one analysis, and how to read a state out of them."""

    features: tuple[str, ...]
    actions: tuple[str, ...]
    State: type[BaseModel]
    Reference: type[BaseModel]
    ExplainRequest: type[BaseModel]
    BatchRequest: type[BaseModel]

    def values(self, state: BaseModel) -> list[float]:
        """A state's values in feature order."""
        values: list[float] = [getattr(state, f"f{i}") for i in range(len(self.features))]
        return values

    def reference(self, baseline: object) -> BaseModel | None:
        """The state of a ``{"reference": state}`` baseline; None for any other."""
        if not isinstance(baseline, self.Reference):
            return None
        return cast(ReferenceBody, baseline).reference


def build_models(manifest: Manifest, example_drive: str | None = None) -> ApiModels:
    """The request models for an analysis' :class:`analyzer.artefacts.Manifest`."""
    features, actions = manifest.features, manifest.actions
    fields: dict[str, Any] = {}  # Any: pydantic's create_model(**field_definitions)
    for i, spec in enumerate(manifest.feature_specs):
        bounds = ""
        if spec.low is not None or spec.high is not None:
            bounds = f", within [{spec.low}, {spec.high}]"
        fields[f"f{i}"] = (
            Finite,
            Field(alias=spec.name, description=f"{spec.label()}{bounds}: {spec.description}"),
        )
    state_model = create_model(
        "State",
        __config__=ConfigDict(extra="forbid", allow_inf_nan=False),
        __doc__=f"A state of {manifest.env_id}: every feature, by name, in its unit.",
        **fields,
    )
    action_name = Literal[actions]  # type: ignore[valid-type]

    class Reference(BaseModel):
        """A reference state as the baseline: phi then says why Q here differs from Q there."""

        model_config = ConfigDict(extra="forbid")
        reference: state_model  # type: ignore[valid-type]

    examples: list[JsonValue] = [{"state": {**manifest.example}}]
    if example_drive is not None:
        examples.append({"drive": example_drive, "step": 0, "contrast": actions[0]})

    class ExplainRequest(BaseModel):
        """Either ``state`` (a what-if) or ``drive`` and ``step`` (a recorded step)."""

        model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": examples})
        state: state_model | None = None  # type: ignore[valid-type]
        drive: Annotated[str, Field(pattern=ID_PATTERN, max_length=128)] | None = None
        step: Annotated[int, Field(ge=0, strict=True)] | None = None
        baseline: Literal["analysis"] | Reference | None = None
        contrast: action_name | None = None
        counterfactual: bool = True
        target_se: TargetSe | None = None

        @model_validator(mode="after")
        def one_form(self) -> "ExplainRequest":
            recorded = self.drive is not None or self.step is not None
            if self.state is not None and recorded:
                raise ValueError("give either 'state' or 'drive' and 'step', not both")
            if self.state is None and not recorded:
                raise ValueError("give 'state' (a what-if) or 'drive' and 'step' (a recorded step)")
            if recorded and (self.drive is None or self.step is None):
                raise ValueError("a recorded step needs both 'drive' and 'step'")
            return self

    class BatchRequest(BaseModel):
        model_config = ConfigDict(extra="forbid")
        states: list[state_model]  # type: ignore[valid-type]
        baseline: Literal["analysis"] | Reference | None = None
        contrast: action_name | None = None
        counterfactual: bool = False
        target_se: TargetSe | None = None

    return ApiModels(
        tuple(features), tuple(actions), state_model, Reference, ExplainRequest, BatchRequest
    )


class RuleStep(BaseModel):
    feature: str
    op: Literal["<=", ">"]
    threshold: float
    value: float


class RuleInterval(BaseModel):
    """The tests of one feature on a path, merged: ``low < feature <= high``."""

    feature: str
    low: float | None = Field(description="the largest '>' threshold; null: no lower bound")
    high: float | None = Field(description="the smallest '<=' threshold; null: no upper bound")
    low_inclusive: bool = Field(False, description="always false: the row's value is > low")
    high_inclusive: bool = Field(True, description="always true: the row's value is <= high")
    value: float = Field(description="the row's value, as the tree saw it (float32)")
    unit: str = Field(description="the thresholds' unit (the feature's; '1' for none)")
    normalised: bool = Field(description="the thresholds are in the feature's normalised scale")
    text: str = Field(description="e.g. '19.93 < ego_vx <= 22.50 m/s'")


class ViperRule(BaseModel):
    action: str = Field(description="the VIPER tree's action: the leaf its path reaches")
    agrees: bool = Field(description="the VIPER tree's action equals the DQN's")
    rule: list[RuleStep] = Field(
        description="the tree's path: the whole reason for its action (one tree decides)"
    )
    rule_intervals: list[RuleInterval] = Field(
        description="the same path, one interval per feature, in the order of its first test"
    )
    text: str = Field(description="the rule read from its intervals, with units")
    raw_text: str = Field(description="the rule read test by test, as the tree makes them")


class Surrogate(BaseModel):
    action: str = Field(description="the forest's action (soft vote of all trees)")
    votes: dict[str, float] = Field(description="mean class share over the trees")
    agrees: bool = Field(description="the forest's action equals the DQN's")
    rule: list[RuleStep] = Field(description="the path in tree `rule_tree` (Fig. 6)")
    rule_intervals: list[RuleInterval] = Field(
        description="the same path, one interval per feature, in the order of its first test"
    )
    rule_tree: int
    rule_action: str = Field(description="the class at the end of that path")
    text: str = Field(description="the rule read from its intervals, with units")
    raw_text: str = Field(description="the rule read test by test, as the tree makes them")
    viper: ViperRule | None = Field(
        None,
        description="the VIPER tree's decision and rule, where the analysis has one "
        "(surrogate_viper.skops): unlike the forest's tree 0, this rule is the decision",
    )


class Contrast(BaseModel):
    action: str
    other: str
    shap: dict[str, float] = Field(description="Shapley values of Q(action) - Q(other)")
    base: float
    q_difference: float


class Counterfactual(BaseModel):
    feature: str
    from_value: float
    to_value: float
    delta: float


class Provenance(BaseModel):
    analysis_id: str
    model_sha256: str
    source: str | list[str] | None
    drive: str | None
    step: int | None


class Recorded(BaseModel):
    t: float
    action: str
    greedy: bool
    reward: float
    collision: bool
    split: str


class BranchOutcome(BaseModel):
    """``B(t, a)``: take action ``a`` at step ``t``, then the greedy DQN to the end of the
    episode, from the replayed drive (``outcomes.parquet``)."""

    recorded: bool = Field(description="the action the recording took at this step")
    return_to_go: float = Field(description="undiscounted return from step t, its reward included")
    discounted_return: float = Field(description="the same, discounted with the model's gamma")
    crashed: bool
    crash_step: int | None = Field(description="the step whose action the crash followed")
    min_gap: float | None = Field(
        description="smallest bumper-to-bumper gap to the leader [m]; null without a leader"
    )
    min_thw: float | None = Field(
        description="smallest time headway, gap / speed [s]; null without a leader"
    )
    length: int = Field(description="steps from t to the end of the branch")


class OutcomeShapley(BaseModel):
    """Local outcome Shapley values of one step (``outcome_shap.parquet``): with
    ``pi_C`` the action that seeing only the players ``C`` leads to (the analysis'
    background for the rest), ``outcome_shap`` sums to the return-to-go of
    ``action_seeing_all`` minus that of ``action_seeing_none``, and ``crash_shap`` to the
    same of the crash indicator (positive: seeing it pushed towards the crash)."""

    outcome_shap: dict[str, float] = Field(description="by player, for the return-to-go")
    crash_shap: dict[str, float] = Field(description="by player, for crashed (1) or not (0)")
    outcome_shap_se: dict[str, float] | None = Field(
        description="standard errors where the values are sampled; null when exact"
    )
    crash_shap_se: dict[str, float] | None
    action_seeing_none: str | None = Field(
        description="pi_C for no player seen; null where the values are sampled"
    )
    action_seeing_all: str | None = Field(description="pi_C for every player seen")


class StepOutcomes(BaseModel):
    step: int
    branches: dict[str, BranchOutcome] = Field(description="what each action led to")
    shapley: OutcomeShapley | None


class Crash(BaseModel):
    """A crashed drive (``crashes.parquet``) and its critical decision."""

    drive: str
    crash_step: int = Field(description="the recorded step the crash followed")
    critical_step: int | None = Field(
        description="the last step at which another action avoids the crash; null if none does"
    )
    chosen_action: str | None = Field(description="the recorded action at the critical step")
    avoiding_actions: list[str] = Field(description="the actions that avoid it there")
    replay_status: str = Field(
        description="'exact', or why the drive has no outcomes (it diverged, no seed...)"
    )


class DriveOutcomes(BaseModel):
    id: str
    players: list[str] = Field(
        description="the outcome game's players (features, or groups); empty without outcomes"
    )
    crash: Crash | None = Field(description="the drive's crash; null if it did not crash")
    steps: list[StepOutcomes] = Field(description="the branched steps; empty if none was")


class Explanation(BaseModel):
    state: dict[str, float]
    action: str = Field(description="the policy's deterministic action: argmax of scores")
    score_kind: Literal["q", "logit"] = Field(
        "q", description="what scores are: Q-values (DQN, QR-DQN) or the actor's logits (PPO, A2C)"
    )
    scores: dict[str, float] = Field(
        description="each action's score (Q-value or logit), the explained outputs"
    )
    q_values: dict[str, float] | None = Field(description="scores, when they are Q-values")
    logits: dict[str, float] | None = Field(
        None, description="scores, when they are logits (null otherwise)"
    )
    outputs: dict[str, float] = Field(
        default_factory=dict,
        description="the policy's other outputs as recorded: value (V(s)) and p_<Action> "
        "(PPO, A2C), quantile_std_<Action> (QR-DQN); empty for a DQN",
    )
    shap: dict[str, dict[str, float]] = Field(description="phi of each action's score, by feature")
    shap_se: dict[str, dict[str, float]] | None = Field(
        description="standard errors of sampled phi (null when exact)"
    )
    shap_method: Literal["exact", "sampled", "groups"] = Field(
        "exact", description="how phi was computed: exact values have no standard errors"
    )
    target_se: float | None = Field(
        None,
        description="the SE sampling stopped at [score units]: the request's target_se, or "
        "the analysis' own tolerance; null when exact",
    )
    rounds: int | None = Field(
        None, description="sampling rounds this state took; null when exact or not recorded"
    )
    reached: bool | None = Field(
        None,
        description="whether the largest SE is at most target_se (false: sampling stopped "
        "at the round limit first); null when exact",
    )
    warning: str | None = Field(
        None, description="why the answer is not as precise as asked for, if it is not"
    )
    group_shap: dict[str, dict[str, float]] | None = Field(
        description="exact Shapley values of each action's Q with groups of features as "
        "players (null without groups)"
    )
    base_values: dict[str, float]
    baseline: str
    surrogate: Surrogate
    contrast: Contrast | None
    counterfactual: dict[str, Counterfactual | None] | None
    provenance: Provenance
    recorded: Recorded | None = None
    outcomes: StepOutcomes | None = Field(
        None,
        description="a recorded step only: what each action would have led to, and the "
        "outcome Shapley values (with the analysis' baseline, whatever `baseline` says); "
        "null where the step was not branched",
    )


class BatchResponse(BaseModel):
    explanations: list[Explanation]


class DriveSummary(BaseModel):
    id: str
    steps: int
    collision: bool
    return_: float = Field(alias="return")
    surrogate_agreement: float

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True)


class DriveStep(BaseModel):
    step: int
    t: float
    state: dict[str, float]
    action: str
    scores: dict[str, float]
    q_values: dict[str, float] | None
    shap: dict[str, dict[str, float]]
    surrogate_action: str
    reward: float
    collision: bool


class Drive(BaseModel):
    id: str
    base_values: dict[str, float]
    total_steps: int = Field(description="the drive's steps, in every page")
    steps: list[DriveStep] = Field(description="this page's steps, in order")
    next_cursor: int | None = Field(
        description="the step the next page starts at (pass it as cursor); null: the last page"
    )


class SceneVehicle(BaseModel):
    vehicle: str = Field(
        description="the vehicle's id for the whole drive (car_0 the ego; in recordings "
        "before schema version 4, its role at the step: ego, leader, other_k)"
    )
    role: str = Field(description="what it is to the ego at this step: ego, leader, other")
    x: float = Field(description="centre along the road [m]")
    y: float = Field(description="centre across the road [m]")
    heading: float = Field(description="[rad]")
    length: float = Field(description="[m]")
    width: float = Field(description="[m]")
    speed: float = Field(description="[m/s]")
    row: str | None = Field(
        default=None, description="the observation row (feature group) it fills; null: none"
    )
    values: dict[str, float] | None = Field(
        default=None,
        description="its row's exact group SHAP value for each action; null: it fills no row",
    )
    value: float | None = Field(
        default=None, description="its value for the action chosen at this step"
    )


class DriveScene(BaseModel):
    id: str
    first_step: int = Field(description="the page's first step")
    total_steps: int = Field(description="the drive's steps, in every page")
    next_cursor: int | None = Field(
        description="the step the next page starts at (pass it as cursor); null: the last page"
    )
    steps: list[list[SceneVehicle]] = Field(
        description="steps[k]: the vehicles at step first_step + k"
    )
    values: bool = Field(description="whether the vehicles carry values")
    scale: float | None = Field(
        description="the largest |value| of the drive's cars: the colour scale's end"
    )
    note: str | None = Field(default=None, description="why there are no values, if so")


class ComputeHealth(BaseModel):
    mode: Literal["hybrid", "process", "inline"]
    processes: int
    """Compute processes up now."""
    expected: int
    restarts: int
    """Compute processes lost (died or hung) and replaced since the start."""


class Health(BaseModel):
    status: Literal["ok", "degraded", "unavailable"]
    """``ok``: every compute process is up; ``degraded``: some are being replaced, and
    requests are still answered; ``unavailable`` (HTTP 503): none can compute."""
    analysis_id: str
    compute: ComputeHealth | None = None


ModelSummary = JsonObject

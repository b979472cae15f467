"""The API's request and response models. Feature and action names come from
:mod:`recorder.names`, so the OpenAPI schema names exactly the fields the model reads."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from recorder.ids import _ID
from recorder.names import ACTIONS, FEATURE_UNITS, FEATURES

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]

State = create_model(
    "State",
    __config__=ConfigDict(extra="forbid", allow_inf_nan=False),
    __doc__="A state of the paper's Sec. III-A: every feature, by name, in its unit.",
    **{f: (Finite, Field(description=f"[{FEATURE_UNITS[f]}]")) for f in FEATURES},
)
ActionName = Literal[ACTIONS]  # type: ignore[valid-type]


class Reference(BaseModel):
    """A reference state as the baseline: phi then says why Q here differs from Q there."""

    model_config = ConfigDict(extra="forbid")
    reference: State  # type: ignore[valid-type]


class ExplainRequest(BaseModel):
    """Either ``state`` (a what-if) or ``drive`` and ``step`` (a recorded step)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "state": {
                        "d": 11.56,
                        "ego_vx": 20.0,
                        "ego_vy": 0.0,
                        "front_vx": 21.17,
                        "front_vy": 0.0,
                    }
                },
                {"drive": "4e58ccbf-0-0000", "step": 12, "contrast": "Faster"},
            ]
        },
    )
    state: State | None = None  # type: ignore[valid-type]
    drive: Annotated[str, Field(pattern=_ID.pattern, max_length=128)] | None = None
    step: Annotated[int, Field(ge=0, strict=True)] | None = None
    baseline: Literal["analysis"] | Reference | None = None
    contrast: ActionName | None = None  # type: ignore[valid-type]
    counterfactual: bool = True

    @model_validator(mode="after")
    def one_form(self) -> ExplainRequest:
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
    states: list[State]  # type: ignore[valid-type]
    baseline: Literal["analysis"] | Reference | None = None
    contrast: ActionName | None = None  # type: ignore[valid-type]
    counterfactual: bool = False


class RuleStep(BaseModel):
    feature: str
    op: Literal["<=", ">"]
    threshold: float
    value: float


class Surrogate(BaseModel):
    action: str = Field(description="the forest's action (soft vote of all trees)")
    votes: dict[str, float] = Field(description="mean class share over the trees")
    agrees: bool = Field(description="the forest's action equals the DQN's")
    rule: list[RuleStep] = Field(description="the path in tree `rule_tree` (Fig. 6)")
    rule_tree: int
    rule_action: str = Field(description="the class at the end of that path")
    text: str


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


class Explanation(BaseModel):
    state: dict[str, float]
    action: str = Field(description="the DQN's action: argmax of q_values")
    q_values: dict[str, float]
    shap: dict[str, dict[str, float]] = Field(description="phi of each action's Q, by feature")
    base_values: dict[str, float]
    baseline: str
    surrogate: Surrogate
    contrast: Contrast | None
    counterfactual: dict[str, Counterfactual | None] | None
    provenance: Provenance
    recorded: Recorded | None = None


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
    q_values: dict[str, float]
    shap: dict[str, dict[str, float]]
    surrogate_action: str
    reward: float
    collision: bool


class Drive(BaseModel):
    id: str
    base_values: dict[str, float]
    steps: list[DriveStep]


class Health(BaseModel):
    status: Literal["ok"]
    analysis_id: str


ModelSummary = dict[str, Any]

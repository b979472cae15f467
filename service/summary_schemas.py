"""The response models of the analysis at a glance: ``GET /summary`` and ``GET
/dependence/{feature}`` (the answers :mod:`service.summary` makes). The same for every
analysis; the request models, built for each analysis, are in :mod:`service.schemas`."""

from typing import Literal

from pydantic import BaseModel, Field


class Importance(BaseModel):
    mean_abs_shap: dict[str, dict[str, float]] = Field(
        description="action -> feature -> mean |SHAP| over every step (importance.parquet)"
    )
    share_of_action: dict[str, dict[str, float]] = Field(
        description="the same as a share of the action's total"
    )


class Interactions(BaseModel):
    players: Literal["features", "groups"] = Field(
        description="between features (exact SHAP) or between groups of features"
    )
    names: list[str] = Field(description="the rows and columns of each matrix, in order")
    mean_abs: dict[str, list[list[float]]] = Field(
        description="action -> mean |Shapley interaction index| over the figure sample "
        "(interactions.parquet); the diagonal is each player's main effect"
    )
    steps: int = Field(description="steps averaged over: the figure sample")
    of: int = Field(description="steps in the analysis")


class DependenceInfo(BaseModel):
    steps: int = Field(description="steps in the figure sample the dependence plots draw")
    of: int
    default_points: int = Field(description="points GET /dependence answers by default")
    max_points: int = Field(description="the most points one answer holds")
    default_action: str = Field(description="the action Fig. 5 explains, GET /dependence's default")
    strongest: dict[str, dict[str, str | None]] = Field(
        description="action -> feature -> the feature that interacts with it most, which "
        "colours its dependence plot (as Fig. 5); null when none does or there are no "
        "feature interactions"
    )


class ClosedLoop(BaseModel):
    agreement: float | None = Field(
        description="share of visited states where it acts as the policy"
    )
    collision_rate: float | None
    collisions: int | None
    mean_return: float | None
    mean_speed: float | None = Field(description="[m/s]")
    episodes: int | None


class FidelityRow(BaseModel):
    policy: str = Field(description="the policy itself, or one of its surrogates")
    open_loop_accuracy: float | None = Field(
        description="held-out accuracy against the policy's actions (null for the policy)"
    )
    closed_loop: ClosedLoop | None = Field(
        description="driving with it in the policy's place; null where not driven"
    )


class FidelitySummary(BaseModel):
    rows: list[FidelityRow]
    test_drives: int | None
    train_drives: int | None
    closed_loop_episodes: int | None


class MeanSe(BaseModel):
    mean: float | None
    se: float | None
    n: int


class FaithfulnessSummary(BaseModel):
    steps_evaluated: int
    steps_total: int
    curves: dict[str, dict[str, list[float]]] = Field(
        description="order (shap, random, forest) -> deletion / insertion -> the mean "
        "curve over k = 0..M features removed or put back (Fig. 7)"
    )
    means: dict[str, MeanSe] = Field(description="AOPC, AIM, AUM, PGI, PGU: mean and SE")
    how_to_read: dict[str, str]


class OutcomeCounts(BaseModel):
    drives: int
    collisions: int = Field(description="drives that ended in a collision")
    collision_rate: float | None
    mean_return: float | None = Field(description="mean undiscounted return of a drive")


class Influence(BaseModel):
    steps: int = Field(description="steps with another car in some observation row")
    counts: dict[str, int] = Field(description="steps whose most influential car is of a class")
    shares: dict[str, float] = Field(description="counts / steps")


class VehicleInfluence(BaseModel):
    """Which car mattered most: per action, the class of the other car with the largest
    |value| at each step (``vehicles.parquet``; the manifest's ``vehicles``)."""

    rows: list[str] = Field(description="the observation rows whose cars carry values")
    classes: list[str] = Field(description="leader, adjacent, behind, ahead")
    description: str
    most_influential: dict[str, Influence] = Field(description="by action")


class AnalysisSummary(BaseModel):
    """The whole analysis in one answer, of a size that does not grow with the steps."""

    analysis_id: str
    policy: str
    score_label: str
    features: list[str]
    actions: list[str]
    units: dict[str, str]
    selected: list[str] = Field(description="the features the surrogate forest reads")
    steps: int
    importance: Importance
    interactions: Interactions | None = Field(
        description="null for sampled values without groups (no interactions)"
    )
    dependence: DependenceInfo
    fidelity: FidelitySummary
    faithfulness: FaithfulnessSummary | None
    vehicles: VehicleInfluence | None = Field(
        default=None, description="null for recordings without vehicle ids (schema < 4)"
    )
    outcomes: OutcomeCounts


class Dependence(BaseModel):
    """One feature's SHAP values for one action's score against its values, at the figure
    sample's steps (the first ``points`` of them in a seeded order), in the steps' order."""

    feature: str
    action: str
    unit: str
    colour_feature: str | None = Field(
        description="the feature that interacts with this one most (null: none does)"
    )
    points: int
    of: int = Field(description="steps in the figure sample")
    drive: list[str]
    step: list[int]
    value: list[float] = Field(description="the feature's value at each point")
    shap: list[float] = Field(description="its SHAP value for the action's score")
    colour_value: list[float] | None = Field(description="colour_feature's value at each point")

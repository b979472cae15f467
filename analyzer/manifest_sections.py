"""The manifest's sections, one model per stage's record (what ``<Stage>Section`` of
:mod:`analyzer.manifest_schema` holds): each field's meaning and unit in its description.
:mod:`analyzer.manifest_schema` assembles them into the whole file and reads it."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema

Num = Annotated[int | float, WithJsonSchema({"type": "number"})]
"""A number written as the stage computed it: an integer stays an integer (``1``, not
``1.0``), so that a manifest read and written again has the same bytes."""

ShapMethod = Literal["exact", "sampled", "groups"]
"""What ``--shap`` resolves to (:func:`analyzer.pipeline.shap.choose_method`)."""
SHAP_METHODS: tuple[ShapMethod, ...] = ("exact", "sampled", "groups")

JsonDict = dict[str, Any]  # Any: the published schema's free-form object (pydantic)
"""A JSON object whose keys are data (feature, action or package names) or whose layout
belongs to another module (named in the field's description)."""


class Section(BaseModel):
    """A manifest section: no key outside its fields."""

    model_config = ConfigDict(
        extra="forbid",
        protected_namespaces=(),
        ser_json_inf_nan="constants",
        validate_assignment=True,
    )

    def dump(self) -> JsonDict:
        """The section as JSON-ready data: the fields a writer set (an optional key a stage
        leaves out stays out)."""
        return self.model_dump(mode="json", exclude_unset=True)


class OpenSection(Section):
    """A section whose keys are partly another module's (kept as they come)."""

    model_config = ConfigDict(
        extra="allow",
        protected_namespaces=(),
        ser_json_inf_nan="constants",
        validate_assignment=True,
    )


def _f(description: str, **kw: Any) -> Any:  # Any: as pydantic's Field, for any field
    return Field(description=description, **kw)


# -- ingest: the inputs, the model and the scenario --------------------------------------


class InputFile(Section):
    """One MCAP file read (``inputs``)."""

    path: str = _f("The MCAP file as given to analyze (a path or a URI).")
    sha256: str = _f("sha256 of the file's bytes (enters the analysis id).")
    steps: int = _f("Steps read from the file.")
    drives: int = _f("Drives read from the file.")
    status: str = _f("How the file ended: complete, or what was recovered from it.")
    recovered: bool = _f("Whether the file was a killed recording's recovered part.")


class Network(Section):
    """The policy's network as loaded from ``model.zip`` (:mod:`recorder.qnet`)."""

    algo: str = _f("The policy's algorithm: dqn, qrdqn, ppo or a2c.")
    sizes: list[int] = _f("Units of each layer, input first, scores last.")
    activation: str = _f("The hidden layers' activation (relu, tanh, ...).")


class Output(Section):
    """One recorded output of the policy (:func:`recorder.schema.policy_outputs`)."""

    name: str = _f("The step field and Parquet column (q_<Action>, logit_<Action>, value).")
    kind: str = _f("q, logit, value, probability or quantile spread (recorder.schema).")
    action: str | None = _f("The action it scores; null for a state's value.")
    explained: bool = _f("Whether the SHAP stages explain this output.")
    description: str = _f("What the output is, in words.")


class FeatureSpecModel(Section):
    """One feature as the recording names it (:class:`recorder.features.FeatureSpec`)."""

    name: str = _f("The feature's name (a Parquet column of steps.parquet).")
    unit: str = _f("Its unit ('1' for a dimensionless or normalised value).", default="1")
    low: Num | None = _f("Smallest value a state may take [unit]; absent: unbounded.", default=None)
    high: Num | None = _f("Largest value a state may take [unit]; absent: unbounded.", default=None)
    description: str = _f("What the feature measures.", default="")
    group: str | None = _f("The group (observation row) it belongs to.", default=None)
    physical: JsonDict | None = _f(
        "For a normalised feature: the physical range -1..1 stands for (unit, low, high).",
        default=None,
    )


# -- shap: the baseline, the values, the figures' sample, the executor ---------------------


class Baseline(Section):
    """The SHAP background z_b with weights w_b, and v_a(empty) per action (Eq. 8)."""

    kind: str = _f("How the background was chosen: sample, kmeans or reference.")
    spec: str = _f("--background as given (N, kmeans:K, reference:...).")
    rows: int = _f("Rows of background.parquet (the value function's z_b).")
    file: str = _f("The background table's file name.")
    base_values: dict[str, Num] = _f(
        "v_a(empty) = sum_b w_b Q_a(z_b) per action [the action score's unit]."
    )
    requested: str | None = _f(
        "--background as asked for (sample:100) where the drives held fewer distinct "
        "states (else absent).",
        default=None,
    )


class Calibration(OpenSection):
    """:func:`analyzer.calibration.calibrate`'s record."""

    checked: bool = _f("Whether sampled values were checked against exact ones.")


class Sampling(Section):
    """Sampled SHAP: the estimator, its stopping rule and what it reached
    (:mod:`analyzer.sampling`)."""

    tolerance: Num = _f("--shap-tolerance: the stopping SE as a share of q_range [1].")
    tolerance_of: str = _f("What the tolerance is a share of.")
    q_range: Num = _f("max - min of the recorded Q-values over steps and actions [Q].")
    tolerance_abs: Num = _f("The SE a state stops at: target_se, else tolerance x q_range [Q].")
    target_se: Num | None = _f("--shap-target-se [Q]; absent: tolerance x q_range.", default=None)
    estimator: str | None = _f(
        "The sampling estimator (row-permutation/1: analyzer.row_sampling; rounds-t/1: "
        "analyzer.sampling); absent: the pooled-rows estimator of 2026-12-15, whose "
        "analyses the explainer refuses.",
        default=None,
    )
    estimator_flag: str | None = _f(
        "--shap-estimator (absent before 2026-12-22: permutation).", default=None
    )
    evaluations: int | None = _f(
        "Network evaluations (rows through the network) of the sampled per-feature values, "
        "groups excluded (absent before 2026-12-22).",
        default=None,
    )
    seconds: Num | None = _f(
        "Wall time of the sampled per-feature values, summed over batches [s].", default=None
    )
    states_not_reached: int | None = _f(
        "States that stopped at max_rounds with an SE above tolerance_abs.", default=None
    )
    standard_error: str | None = _f("How a value's standard error is computed.", default=None)
    stopping_rule: str | None = _f("When a state's sampling stops.", default=None)
    resolution: Num | None = _f(
        "float32's relative resolution in the SE floor (eps) [1].", default=None
    )
    min_rounds: int = _f("Rounds every state takes at least.")
    max_rounds: int = _f("--shap-rounds: rounds a state takes at most.")
    evaluations_per_round: int = _f("Network evaluations one round costs a state.")
    cap_evaluations_per_state: int = _f("max_rounds x evaluations_per_round.")
    largest_se: Num = _f("The largest standard error over every value [Q].")
    mean_se: Num = _f("The mean standard error [Q].")
    rounds_mean: Num = _f("Rounds a state took, on average.")
    rounds_max: int = _f("Rounds the slowest state took.")
    share_at_cap: Num = _f("Share of states that stopped at max_rounds [1].")
    seed: int = _f("The sampler's seed (the analysis seed).")
    calibration: Calibration | None = _f(
        "Coverage of exact values by the SEs on a seeded subset (absent before 2026-12-17).",
        default=None,
    )


class Shap(Section):
    """The Shapley values of every action's score at every step (Eq. 8-11)."""

    method: ShapMethod = _f("The method --shap resolved to.")
    requested: str = _f("--shap as given (auto, exact, sampled, groups).")
    exact_budget: int = _f("2^M x background rows up to which auto enumerates exactly.")
    max_efficiency_residual: Num = _f("max |base + sum(phi) - Q| over steps and actions [Q].")
    recorded_q_max_abs_diff: Num = _f("max |Q recomputed - Q recorded| [Q].")
    network_evaluations: int = _f("Network evaluations the values cost.")
    groups: dict[str, list[str]] = _f("The groups of features explained as players.")
    description: str = _f("The method in words.")
    evaluations_without_dummies: int | None = _f(
        "Exact only: n (2^M - 1) B, the cost had no feature been a dummy.", default=None
    )
    dummy_share: dict[str, Num] | None = _f(
        "Exact only: share of coalitions skipped because the feature was a dummy [1].",
        default=None,
    )
    sampling: Sampling | None = _f("Sampled and groups only: the sampling record.", default=None)
    group_description: str | None = _f("Where groups were explained: how.", default=None)
    max_group_efficiency_residual: Num | None = _f(
        "Where groups were explained: max |base + sum(phi_G) - Q| [Q].", default=None
    )
    interactions: str = _f("What the interactions table holds, in words.")
    interaction_players: str | None = _f("features, groups, or null: no interactions.")
    interactions_table: str | None = _f(
        "The interactions table's file (null: none; absent before 2026-12-16: "
        "interactions.parquet where interaction_players is set).",
        default=None,
    )


class FigureSample(Section):
    """The steps Fig. 4 and 5 draw (all up to 20,000, else a seeded sample)."""

    steps: int = _f("Steps the figures draw.")
    of: int = _f("Steps in the analysis.")
    seed: str = _f("The sample's seed.")
    description: str = _f("How the steps were chosen.")


class Executor(OpenSection):
    """Where the SHAP values were computed (:mod:`analyzer.cluster` for Ray)."""

    kind: str = _f("local (threads and processes) or ray.")
    shap_batches: int = _f("SHAP batches of analyzer.pipeline.shap.BATCH_STEPS states.")
    threads: int | None = _f("local: --workers threads.", default=None)


# -- value_shap, outcomes, outcome importance -----------------------------------------------


class ValueShap(Section):
    """Shapley values of the critic's V(s) (PPO, A2C; :mod:`analyzer.pipeline.value_shap`)."""

    description: str = _f("What the table holds.")
    table: str = _f("value_shap.parquet (or its folder of parts).")
    method: str = _f("The SHAP stage's method, used again.")
    tolerance_abs: Num = _f("The stopping SE, a share of value_range [V].")
    value_range: Num = _f("max - min of V(s) over the steps [V].")
    max_efficiency_residual: Num = _f("max |base + sum(phi) - V| [V].")
    mean_abs_shap: dict[str, Num] = _f("Mean |phi| of V(s) per feature [V].")


class Outcomes(Section):
    """Replays and branches: what each action would have led to (:mod:`analyzer.replay`)."""

    policy: str = _f("--outcomes: crashes, all, or N.")
    gamma: Num = _f("The discount of discounted_return.")
    drives: int = _f("Drives in the analysis.")
    replayed: int = _f("Drives replayed (those with branched steps).")
    exact: int = _f("Drives whose replay matched the recording (they get outcomes).")
    statuses: dict[str, int] = _f("Drives by replay status.")
    not_exact: dict[str, str] = _f("Each drive that did not replay, with why.")
    crashed_drives: int = _f("Drives that ended in a crash.")
    crashes_explained: int = _f("Crashed drives with a critical decision found.")
    crashes_avoidable: int = _f("Crashes some other action at some step avoids.")
    branched_steps: int = _f("Steps branched over every action.")
    branch_env_steps: int = _f("Env steps the branches simulated.")
    tables: list[str] = _f("The tables written.")
    players: str = _f("The outcome game's players: features or groups.")
    definitions: dict[str, str] = _f("Replay, branch, critical step, outcome SHAP, in words.")
    outcome_shap: JsonDict | None = _f(
        "The local outcome Shapley values' record (method, residuals, ...).", default=None
    )


class OutcomeImportance(Section):
    """Global outcome Shapley values: SVERL's performance game (:mod:`analyzer.sverl`)."""

    episodes: int = _f("--outcome-importance K: held-out episodes a coalition.")
    seeds: list[int] = _f("Their seeds.")
    seed_stream: int = _f("The seed stream of these episodes.")
    players: list[str] = _f("The players, in column order.")
    kind: str = _f("features or groups.")
    method: str = _f("exact or sampled (antithetic permutations).")
    coalitions: int = _f("Coalitions the game needs.")
    coalitions_driven: int = _f("Coalitions whose episodes were driven.")
    episodes_driven: int = _f("Episodes driven.")
    steps_driven: int = _f("Env steps driven.")
    constant_players: list[str] = _f("Players constant over the background (they share).")
    coalitions_sharing_episodes: int = _f("Coalitions that share another's episodes.")
    values: dict[str, dict[str, Num]] = _f(
        "Per game (return, collision), each player's Shapley value [return; rate]."
    )
    v_all: dict[str, Num] = _f("v(all players) per game.")
    v_empty: dict[str, Num] = _f("v(no player) per game.")
    max_efficiency_residual: Num = _f("max |sum(values) - (v_all - v_empty)|.")
    tables: list[str] = _f("The tables written.")
    definitions: dict[str, str] = _f("The coalition policy and the games, in words.")


# -- selection, forest, faithfulness, fidelity ---------------------------------------------


class Selection(Section):
    """The features D* kept for the forest (Sec. IV-B, :mod:`analyzer.selection`)."""

    rule: JsonDict = _f("The selection rule's settings and its text (analyzer.selection).")
    share: dict[str, Num] = _f("Each feature's share of the total mean |SHAP| [1].")
    selected: list[str] = _f("The features kept (D*), in feature order.")
    dropped: list[str] = _f("The features left out.")


class Forest(Section):
    """The surrogate random forest on D* (Sec. IV-C, :mod:`analyzer.distill`)."""

    type: str = _f("The surrogate's class.")
    params: JsonDict = _f("Its scikit-learn parameters.")
    config: JsonDict = _f("--trees, --max-depth and the rest (analyzer.distill).")
    features: list[str] = _f("The features it reads (the selected ones).")
    classes: list[str] = _f("The actions it chooses among, in class order.")


class Faithfulness(Section):
    """Deletion and insertion AOPC, AIM, AUM, PGI, PGU (:mod:`analyzer.faithfulness`)."""

    steps_evaluated: int = _f("Steps evaluated.")
    steps_total: int = _f("Steps in the analysis.")
    sampled: bool = _f("Whether a seeded sample was evaluated.")
    selection: str = _f("Which steps, in words.")
    settings: JsonDict = _f("The faithfulness settings, k and the step cap.")
    value_function: str = _f("The value function the metrics use.")
    action: str = _f("The action explained at each step.")
    forest_order: list[str] = _f("Features by the forest's impurity importance.")
    means: dict[str, JsonDict] = _f(
        "Per metric (deletion/insertion AOPC per order, aim, aum, pgi, pgu): mean and SE [Q]."
    )
    how_to_read: JsonDict = _f("Each metric's meaning (analyzer.faithfulness.HOW_TO_READ).")


class Fidelity(Section):
    """How well the surrogates imitate the policy (``fidelity.json``)."""

    open_loop: JsonDict = _f(
        "The forest's held-out accuracy (accuracy, accuracy_all_features, per-class and "
        "confusion, train and test drives)."
    )
    closed_loop: JsonDict | None = _f(
        "The DQN's and the forest's driving on the same seeded episodes (episodes, seed, "
        "dqn, surrogate, agreement, config); absent with --episodes 0.",
        default=None,
    )
    viper: JsonDict | None = _f(
        "The VIPER tree's depth, leaves, open and closed loop, goal and depth sweep; "
        "absent without the closed loop or with --no-viper.",
        default=None,
    )


# -- tables, vehicles, timelines -----------------------------------------------------------


class Tables(Section):
    """What each table is called in the folder (a file, or a folder of parts)."""

    steps: str = _f("steps.parquet, or its folder of parts.")
    interactions: str | None = _f("The interactions table (null: none).")
    scene: str | None = _f("scene.parquet (null: the recording has no scene).")
    row_group_rows: int = _f("Rows a Parquet row group.")
    part_rows: int = _f("Rows a part, where a table is a folder of parts.")


class Vehicles(Section):
    """SHAP per vehicle: each observation row's value put on its car (:mod:`analyzer.vehicles`)."""

    table: str | None = _f("vehicles.parquet (or its folder of parts); null: skipped.")
    skipped: str | None = _f("Why the stage wrote no table (else absent).", default=None)
    rows: list[str] | None = _f("The observation rows whose vehicle is named.", default=None)
    description: str | None = _f("What the table holds.", default=None)
    max_efficiency_residual: Num | None = _f(
        "max |sum of the rows' values - (output - base)| [the score's unit].", default=None
    )
    most_influential: JsonDict | None = _f(
        "Per action, how often the most influential other car was each class.", default=None
    )
    classes: list[str] | None = _f("The classes (leader, adjacent, behind, ahead).", default=None)
    most_influential_description: str | None = _f("The classes in words.", default=None)


class SceneShap(Section):
    """The world-level vehicle game (:mod:`analyzer.scene_game`, ``--scene-shap``)."""

    policy: str = _f("--scene-shap: crashes, all, or N.")
    players: int = _f("--scene-players K: the other cars nearest the ego, enumerated.")
    table: str | None = _f("scene_shap.parquet; null: skipped.")
    skipped: str | None = _f("Why the game was not played (else absent).", default=None)
    observation: str | None = _f("The observation type, and how it is re-made.", default=None)
    outputs: list[str] = _f("The explained outputs (the table's output).", default=[])
    replays: dict[str, str] = _f("Each replayed drive's status (exact: values).", default={})
    covered: dict[str, list[int]] = _f("The steps with values, by drive.", default={})
    fewer_players: int = _f("Steps with fewer than K other cars (K: those there).", default=0)
    max_efficiency_residual: Num | None = _f("max |sum phi - (v(all) - v(none))|.", default=None)
    definitions: dict[str, str] = _f("Players, v(C), values, tau, in words.", default={})
    kendall_tau: dict[str, dict[str, Num | None]] | None = _f(
        "Per drive, per step: tau against vehicles.parquet (null: not comparable).", default=None
    )
    mean_kendall_tau: Num | None = _f("Mean of the non-null taus.", default=None)


class Timelines(Section):
    """The Rerun timelines: a cache outside the hashes."""

    written: int = _f("Timelines written by analyze (the rest are made on demand).")
    policy: str = _f("--timelines: all, none or N.")
    on_demand: bool = _f("Whether the others are made when asked for.")
    description: str = _f("Where they are and why they are not hashed.")

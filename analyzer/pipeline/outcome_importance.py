"""The outcome-importance stage: global outcome Shapley values, SVERL's performance game
(:mod:`analyzer.sverl`): how much seeing each player (a feature, or a group where the
analysis uses groups, as the outcomes stage) adds to the policy's mean return and takes
from its collision rate, over K seeded held-out episodes a coalition.

Opt-in, ``--outcome-importance K`` (0, the default, skips it): it drives ``2^P x K``
episodes (P players, up to :data:`analyzer.sverl.EXACT_PLAYERS`; beyond, the coalitions
that :data:`ROUNDS` antithetic permutations visit). A player whose features are constant
on the background (on one lane, ``ego_vy`` and ``front_vy``) is driven only where it
matters: ``C + i`` shares ``C``'s episodes, to the bit, when they
kept its constant throughout (:func:`analyzer.sverl.constant_players`); on the paper's
scenario that is 8 of the 32 coalitions driven. The K seeds are
``episode_seeds(seed, K, stream=STREAM)``: another stream than the closed loop's, so the
episodes are held out from it and from the recorded drives. One coalition's episodes are
one job, on ``--workers`` processes or as Ray tasks; a job's result depends only on its
coalition and seeds, so the split does not change a bit.

Writes ``outcome_importance.parquet`` (player, kind, value, se, episode_se), and
``outcome_coalitions.parquet`` (each coalition: who it sees, its v(C) for both games, its
per-episode returns and collisions, and whose episodes it shares), and the manifest's
``outcome_importance``. Fig. 8 is drawn by the figures stage.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from analyzer import artefacts as art
from analyzer import sverl
from analyzer.manifest_schema import OutcomeImportance as OutcomeImportanceModel
from analyzer.manifest_schema import OutcomeImportanceSection
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.outcomes import outcome_players
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject
from infra.seeding import episode_seeds

STREAM = 23
"""The seed stream of the held-out episodes (issue 23); the closed loop's is stream 0."""

ROUNDS = 16
"""Antithetic permutations when the game is sampled (more than 6 players): each visits
about ``2 (P - 1)`` new coalitions, so 16 of them drive a few hundred coalitions' K
episodes."""

KINDS = ("return", "collision")
"""The two games: ``v(C)`` is the mean return, or the collision rate."""


@dataclass(frozen=True)
class OutcomeImportance:
    players: list[str]
    kind: str
    """``features`` or ``groups``."""
    games: dict[str, sverl.PerformanceValues]
    """By :data:`KINDS`."""
    episodes: int
    section: JsonObject


@stage("outcome_importance")
def run(run: Run, data: Ingested, values: Shap) -> OutcomeImportance | None:
    cfg = run.cfg
    k = cfg.outcome_importance
    if k <= 0:
        return None
    players, kind = outcome_players(data, values)
    features = list(data.features)
    members = (
        [[features.index(f) for f in values.groups[g]] for g in players]
        if kind == "groups"
        else [[j] for j in range(len(features))]
    )
    p = len(players)
    needed = sverl.coalitions_needed(p, ROUNDS, cfg.seed)
    seeds = tuple(episode_seeds(cfg.seed, k, stream=STREAM))
    bg = values.background
    done, planned = [0], [0]

    def drive(coalitions: list[sverl.Coalition]) -> list[sverl.CoalitionEpisodes]:
        planned[0] += k * len(coalitions)
        jobs = [
            sverl.CoalitionJob(
                c,
                seeds,
                data.spec.env_id,
                dict(data.ds.env_config),
                str(data.model_path),
                np.asarray(bg.states, dtype=np.float64),
                np.asarray(bg.weights, dtype=np.float64),
                cfg.allow_class,
            )
            for c in coalitions
        ]
        return run.map(sverl.run_job, jobs, on_job)

    def on_job(_: object) -> None:
        done[0] += k
        run.report("outcome importance", done[0], planned[0])

    results, shared = sverl.drive_game(needed, members, bg.states, drive)
    driven = len(results) - len(shared)
    const = sverl.constant_players(bg.states, members)
    games = {
        "return": sverl.performance_values(
            {c: r.returns for c, r in results.items()}, p, ROUNDS, cfg.seed
        ),
        "collision": sverl.performance_values(
            {c: r.crashed.astype(np.float64) for c, r in results.items()}, p, ROUNDS, cfg.seed
        ),
    }
    _write_values(run, players, games)
    _write_coalitions(run, players, sorted(results), results, shared)
    section = OutcomeImportanceSection(
        outcome_importance=OutcomeImportanceModel(
            episodes=k,
            seeds=list(seeds),
            seed_stream=STREAM,
            players=players,
            kind=kind,
            method=games["return"].method,
            coalitions=len(needed),
            coalitions_driven=driven,
            episodes_driven=driven * k,
            steps_driven=int(sum(results[c].lengths.sum() for c in results if c not in shared)),
            constant_players=[players[i] for i in const],
            coalitions_sharing_episodes=len(shared),
            values={
                g: {pl: float(v) for pl, v in zip(players, pv.values, strict=True)}
                for g, pv in games.items()
            },
            v_all={g: pv.v_all for g, pv in games.items()},
            v_empty={g: pv.v_empty for g, pv in games.items()},
            max_efficiency_residual=max(
                abs(float(pv.values.sum()) - (pv.v_all - pv.v_empty)) for pv in games.values()
            ),
            tables=[art.OUTCOME_IMPORTANCE, art.OUTCOME_COALITIONS],
            definitions=DEFINITIONS,
        )
    )
    return OutcomeImportance(players, kind, games, k, section.dump())


DEFINITIONS = {
    "coalition_policy": "pi_C(s) = argmax_a v_a(C; s): the action with the highest "
    "interventional value of the players C seen, over the analysis' weighted background (the "
    "SHAP values' value function); pi_all is the DQN, pi_empty the action best on the "
    "background",
    "v": "v(C): over the K held-out seeded episodes in which pi_C acts at every step, the "
    "mean return (kind return) or the collision rate (kind collision)",
    "value": "the Shapley value of a player in that game (SVERL's performance game, Beechey, "
    "Smith and Simsek, ICML 2023); the values sum to v(all) - v(empty)",
    "se": "the permutation-sampling error given the K episodes (0 when exact)",
    "episode_se": "the standard error over the K episodes (the values are a mean of "
    "per-episode values); NaN for K = 1",
}


def _write_values(run: Run, players: list[str], games: dict[str, sverl.PerformanceValues]) -> None:
    rows: dict[str, list[object]] = {k: [] for k in ("player", "kind", "value", "se", "episode_se")}
    for g in KINDS:
        pv = games[g]
        for j, pl in enumerate(players):
            rows["player"].append(pl)
            rows["kind"].append(g)
            rows["value"].append(float(pv.values[j]))
            rows["se"].append(float(pv.se[j]))
            rows["episode_se"].append(float(pv.episode_se[j]))
    schema = pa.schema(
        [
            ("player", pa.string()),
            ("kind", pa.string()),
            ("value", pa.float64()),
            ("se", pa.float64()),
            ("episode_se", pa.float64()),
        ]
    )
    art.write_parquet(pa.table(rows, schema=schema), run.folder / art.OUTCOME_IMPORTANCE)


def _write_coalitions(
    run: Run,
    players: list[str],
    coalitions: Sequence[int],
    results: dict[int, sverl.CoalitionEpisodes],
    shared: dict[int, int],
) -> None:
    rs = [results[c] for c in coalitions]
    seen = [[pl for i, pl in enumerate(players) if c >> i & 1] for c in coalitions]
    table = pa.table(
        {
            "coalition": pa.array(list(coalitions), pa.int64()),
            "seen": pa.array(seen, pa.list_(pa.string())),
            "size": pa.array([len(s) for s in seen], pa.int64()),
            "mean_return": pa.array([float(r.returns.mean()) for r in rs], pa.float64()),
            "collision_rate": pa.array([float(r.crashed.mean()) for r in rs], pa.float64()),
            "agreement": pa.array([r.agreement for r in rs], pa.float64()),
            "returns": pa.array([r.returns.tolist() for r in rs], pa.list_(pa.float64())),
            "crashed": pa.array([r.crashed.tolist() for r in rs], pa.list_(pa.bool_())),
            "lengths": pa.array([r.lengths.tolist() for r in rs], pa.list_(pa.int64())),
            "episodes_of": pa.array([shared.get(c) for c in coalitions], pa.int64()),
        }
    )
    art.write_parquet(table, run.folder / art.OUTCOME_COALITIONS)

"""The SHAP stage's writer: takes each batch's values as they arrive, writes their columns
to scratch parts (joined into ``steps.parquet`` by the tables stage) and the interactions
straight into their table, and keeps what later stages need (sums, maxima, the figures'
sample), so that memory does not grow with the steps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analyzer import artefacts as art
from analyzer import columns
from analyzer.explainer import Explained, Explainer
from infra.seeding import FIGURE_STREAM, sample_rows

if TYPE_CHECKING:
    from analyzer.pipeline.ingest import Ingested

FIGURE_STEPS = 20_000
"""The figures draw at most this many steps (a seeded sample beyond): a scatter of a
million points says no more than one of 20,000, and takes minutes to draw."""


def figure_sample(n: int, seed: int) -> np.ndarray:
    """The sorted step indexes the figures draw: all of them up to :data:`FIGURE_STEPS`."""
    return sample_rows(n, FIGURE_STEPS, seed, FIGURE_STREAM)


@dataclass(frozen=True)
class SinkTotals:
    """What the batches add up to (see :class:`analyzer.pipeline.shap.Shap`)."""

    base: np.ndarray
    importance: np.ndarray
    residual: float
    group_residual: float | None
    evaluations: int
    dummy_share: np.ndarray | None
    players: tuple[str, list[str]] | None
    values: np.ndarray
    interactions: np.ndarray | None
    group_values: np.ndarray | None
    interactions_table: str | None
    largest_se: float
    mean_se: float
    rounds_mean: float
    rounds_max: int
    share_at_cap: float
    states_not_reached: int
    sampled_evaluations: int
    sampled_seconds: float


class ShapSink:
    """Takes each batch's :class:`analyzer.explainer.Explained`, in order: writes its
    per-step columns to a scratch part (joined into the steps table by
    the tables stage) and its interactions straight into their table, and keeps the
    sums, maxima and figure sample that later stages need."""

    def __init__(
        self,
        tmp: Path,
        data: Ingested,
        explainer: Explainer,
        batches: list[tuple[int, int]],
        groups: dict[str, list[str]],
        seed: int,
    ) -> None:
        n, m = data.x.shape
        a = len(data.actions)
        self.data, self.batches, self.groups, self.explainer = data, batches, groups, explainer
        self.parts = tmp / ".shap-parts"
        self.parts.mkdir()
        self.abs_sum = np.zeros((a, m))
        self.dummy_sum = np.zeros(m) if explainer.method == "exact" else None
        self.residual = 0.0
        self.group_residual: float | None = 0.0 if explainer.groups else None
        self.evaluations = 0
        self.se_max = self.se_sum = 0.0
        self.rounds_sum, self.rounds_max, self.at_cap = 0.0, 0, 0
        self.not_reached, self.sampled_evaluations, self.sampled_seconds = 0, 0, 0.0
        self.sample = figure_sample(n, seed)
        self.sampled: dict[str, list[np.ndarray]] = {"values": [], "inter": [], "groups": []}
        self.players: tuple[str, list[str]] | None = None
        if explainer.method == "exact":
            self.players = ("features", [])
        elif explainer.groups:
            self.players = ("groups", list(groups))
        self.inter_sink: art.TableSink | None = None
        if self.players is not None:
            self.inter_sink = art.TableSink(tmp, art.INTERACTIONS, n * a)
        self.base: np.ndarray | None = None
        self.index = 0

    def add(self, start: int, end: int, e: Explained) -> None:
        data = self.data
        q = data.q[start:end]
        self.base = e.base
        self.residual = max(self.residual, _max_residual(e.base, e.values, q))
        if e.group_values is not None:
            self.group_residual = max(
                self.group_residual or 0.0, _max_residual(e.base, e.group_values, q)
            )
        if self.dummy_sum is not None and e.dummies is not None:
            self.dummy_sum += e.dummies.sum(axis=0)
        self.evaluations += int(e.evaluations)
        if e.se is not None and e.rounds is not None and len(e.se):
            self.se_max = max(self.se_max, float(e.se.max()))
            self.rounds_sum += float(e.rounds.sum())
            self.rounds_max = max(self.rounds_max, int(e.rounds.max()))
            assert self.explainer.sampler is not None
            self.at_cap += int(np.sum(e.rounds >= self.explainer.sampler.max_rounds))
        if e.reached is not None:
            self.not_reached += int(np.sum(~e.reached))
        self.sampled_evaluations += e.sampled_evaluations
        self.sampled_seconds += e.sampled_seconds
        lo, hi = np.searchsorted(self.sample, [start, end])
        take = self.sample[lo:hi] - start
        self.sampled["values"].append(e.values[take])
        if e.interactions is not None:
            self.sampled["inter"].append(e.interactions[take])
        if e.group_values is not None:
            self.sampled["groups"].append(e.group_values[take])
        self._write_columns(e)
        if self.inter_sink is not None:
            self.inter_sink.write(self._interactions(start, end, e))
        self.index += 1

    def _write_columns(self, e: Explained) -> None:
        features, actions = self.data.features, self.data.actions
        cols: dict[str, np.ndarray] = {}
        for k, a in enumerate(actions):
            for j, f in enumerate(features):
                cols[columns.shap_column(a, f)] = e.values[:, k, j]
        if e.se is not None:
            for k, a in enumerate(actions):
                for j, f in enumerate(features):
                    cols[columns.shap_se_column(a, f)] = e.se[:, k, j]
        if e.rounds is not None and e.reached is not None:
            cols[columns.SHAP_ROUNDS] = e.rounds.astype(np.int32)
            cols[columns.SHAP_SE_REACHED] = e.reached
        if e.group_values is not None:
            for k, a in enumerate(actions):
                for j, g in enumerate(self.groups):
                    cols[columns.group_shap_column(a, g)] = e.group_values[:, k, j]
        pq.write_table(pa.table(cols), self.parts / art.part_name(self.index), compression="none")

    def _interactions(self, start: int, end: int, e: Explained) -> pa.Table:
        """One row per (step, action): the players' pairwise interaction matrix as columns
        ``pi__pj``; the players are the features (exact SHAP) or the groups (beyond)."""
        assert self.players is not None
        kind, names = self.players
        names = list(self.data.features) if kind == "features" else names
        inter = e.interactions if kind == "features" else e.group_interactions
        assert inter is not None
        n, a = inter.shape[:2]
        steps = self.data.ds.steps.slice(start, end - start)
        cols: dict[str, pa.Array] = {
            "drive": pa.array(np.repeat(np.asarray(steps.column("drive").to_pylist()), a)),
            "step": pa.array(np.repeat(steps.column("step").to_numpy(), a)),
            art.EXPLAINED_ACTION: pa.array(np.tile(np.asarray(self.data.actions), n)),
        }
        flat = inter.reshape(n * a, len(names), len(names))
        for i, pi in enumerate(names):
            for j, pj in enumerate(names):
                cols[columns.interaction_column(pi, pj)] = pa.array(flat[:, i, j])
        return pa.table(cols)

    def _column_means(self) -> None:
        """Mean |phi| and mean SE over all steps, one column at a time from the parts: a
        sum over the whole column, so the bits do not depend on the batches."""
        if not self.index:
            return
        features, actions = self.data.features, self.data.actions
        for k, a in enumerate(actions):
            for j, f in enumerate(features):
                col = pq.read_table(self.parts, columns=[columns.shap_column(a, f)]).column(0)
                self.abs_sum[k, j] = np.abs(col.to_numpy()).sum()
                if self.explainer.sampler is not None:
                    se = pq.read_table(self.parts, columns=[columns.shap_se_column(a, f)])
                    self.se_sum += float(se.column(0).to_numpy().sum())

    def finish(self) -> SinkTotals:
        """What the batches add up to, once every batch is in."""
        n = len(self.data.x)
        self._column_means()
        inter_table = None
        if self.inter_sink is not None:
            self.inter_sink.close()
            inter_table = self.inter_sink.relative

        def joined(key: str) -> np.ndarray | None:
            parts = self.sampled[key]
            return np.concatenate(parts) if parts else None

        values = joined("values")
        cells = n * len(self.data.actions) * len(self.data.features)
        return SinkTotals(
            base=self.base if self.base is not None else self.explainer.base,
            importance=self.abs_sum / max(n, 1),
            residual=self.residual,
            group_residual=self.group_residual,
            evaluations=self.evaluations,
            dummy_share=self.dummy_sum / max(n, 1) if self.dummy_sum is not None else None,
            players=self.players,
            values=values if values is not None else np.zeros((0, *self.abs_sum.shape)),
            interactions=joined("inter"),
            group_values=joined("groups"),
            interactions_table=inter_table,
            largest_se=self.se_max,
            mean_se=self.se_sum / cells if cells else 0.0,
            rounds_mean=self.rounds_sum / n if n else 0.0,
            rounds_max=self.rounds_max,
            share_at_cap=self.at_cap / n if n else 0.0,
            states_not_reached=self.not_reached,
            sampled_evaluations=self.sampled_evaluations,
            sampled_seconds=self.sampled_seconds,
        )


def _max_residual(base: np.ndarray, values: np.ndarray, q: np.ndarray) -> float:
    """max |base + sum(phi) - Q| over a batch (efficiency, Eq. 9)."""
    if not len(values):
        return 0.0
    return float(np.max(np.abs(base[None] + values.sum(2) - q)))

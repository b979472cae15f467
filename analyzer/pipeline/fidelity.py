"""The fidelity stage: how well the surrogates imitate the DQN, gathered once from the
stages that measured it (open loop: distill; closed loop; VIPER) into ``fidelity.json``
and the manifest's ``fidelity``."""

from __future__ import annotations

from dataclasses import dataclass

from analyzer import artefacts as art
from analyzer.manifest_schema import Fidelity as FidelityModel
from analyzer.manifest_schema import FidelitySection
from analyzer.pipeline.closed_loop import ClosedLoop
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.stage import Run, stage
from analyzer.pipeline.viper import Viper
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class Fidelity:
    section: JsonObject


@stage("fidelity")
def run(run: Run, forest: Distilled, closed: ClosedLoop | None, viper: Viper | None) -> Fidelity:
    fidelity: JsonObject = {"open_loop": forest.open_loop}
    if closed is not None:
        fidelity["closed_loop"] = closed.summary
    if viper is not None:
        fidelity["viper"] = viper.summary
    art.write_json(fidelity, run.folder / art.FIDELITY)
    return Fidelity(FidelitySection(fidelity=FidelityModel.model_validate(fidelity)).dump())

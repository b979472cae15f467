"""One served analysis, put together from its parts: the folder's files and names
(:mod:`service.artefacts`), the recorded drives and steps (:mod:`service.catalogue`), the
explanations of a state or a step (:mod:`service.explanations`) and the overview the
page shows (:mod:`service.summary`).

Its names (features, actions, groups), units and ranges are the manifest's, and every
file is checked against the manifest before anything is served.
"""

from __future__ import annotations

from pathlib import Path

from service import summary
from service.artefacts import AnalysisError, Artefacts, load_artefacts
from service.catalogue import DriveCatalogue, NotFound, load_catalogue
from service.explanations import DEFAULT_BASELINE, Computed, Explanations

__all__ = [
    "DEFAULT_BASELINE",
    "Analysis",
    "AnalysisError",
    "Computed",
    "NotFound",
]


class Analysis:
    """The four parts of one analysis folder, loaded in order: each reads only the ones
    before it."""

    def __init__(self, folder: str | Path, *, verify: bool = True) -> None:
        """Load ``folder`` (its hashes checked unless ``verify`` is False: a compute
        process whose parent checked them); :class:`AnalysisError` says what is wrong."""
        self.artefacts: Artefacts = load_artefacts(folder, verify=verify)
        self.catalogue: DriveCatalogue = load_catalogue(self.artefacts)
        self.explanations = Explanations(self.artefacts, self.catalogue)
        self.overview: summary.Overview = summary.load(self.artefacts, self.catalogue)

    @property
    def analysis_id(self) -> str:
        return self.artefacts.analysis_id

    @property
    def folder(self) -> Path:
        return self.artefacts.folder

    def trim(self) -> bool:
        """Give back this process' mapped pages of the step store past the budget
        (:meth:`service.catalogue.DriveCatalogue.trim`)."""
        return self.catalogue.trim()

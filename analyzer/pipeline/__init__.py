"""``shapdrive analyze`` as a pipeline: a config (:mod:`.config`), a runner that alone knows
the order of the stages (:mod:`.runner`), one module per stage, each writing its own
artefacts and returning its manifest section, and the manifest that merges them
(:mod:`.manifest`)."""

from analyzer.pipeline.config import AnalyzeConfig
from analyzer.pipeline.runner import analyze

__all__ = ["AnalyzeConfig", "analyze"]

"""``shapdrive analyze`` as a pipeline: a config (:mod:`.config`), a runner that alone knows
the order of the stages (:mod:`.runner`), one module per stage, and the manifest that
merges their sections (:mod:`.manifest`)."""

from analyzer.analyze import analyze
from analyzer.pipeline.config import AnalyzeConfig

__all__ = ["AnalyzeConfig", "analyze"]

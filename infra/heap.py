"""The long-lived heap of a serving process, kept out of Python's garbage collector.

A loaded analysis sits on about 300,000 objects, most of them torch's modules and
functions. A full (generation 2) collection walks all of them: 157 ms on this machine,
and it comes every few thousand requests. Under load that pause was the p99 of
``/explain`` (150 to 300 ms against a 20 ms median, in runs of any size). Frozen objects
are never walked, so after :func:`freeze_loaded` a full collection walks only what the
requests made since. Imports nothing of the project."""

from __future__ import annotations

import gc


def freeze_loaded() -> int:
    """Collect once, then move every surviving object into the permanent generation
    (:func:`gc.freeze`); call it when a process has loaded what it serves from. Returns
    how many objects were frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()

"""Helpers of the bench scripts: what they share, and the parts of the load test.

This folder is a package, not a bench: ``bench/report.py`` runs every ``bench/*.py``, and
a module here is not one of those, so it is never run as a benchmark. The scripts import
it as ``common`` because Python puts a script's own folder (``bench/``) first on
``sys.path``; uvicorn finds it through ``--app-dir bench``.
"""

from __future__ import annotations

from pathlib import Path

BENCH = Path(__file__).resolve().parents[1]
ROOT = BENCH.parent

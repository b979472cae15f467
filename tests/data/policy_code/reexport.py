"""Imports the extractor rather than defining it: a lookup here must not find it."""

from myext import Ext  # noqa: F401

"""mkdocs hooks for the manual (``mkdocs.yml``'s ``hooks``).

The docstrings cross-reference in Sphinx's roles (``:class:`Channel```), which Markdown
renders as the role's name followed by a code span; the API pages show the code span alone.
"""

from __future__ import annotations

import re
from typing import Any

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|exc|obj):(<code>)")


def on_page_content(html: str, **kwargs: Any) -> str:
    """Drop the Sphinx role before each code span."""
    return ROLE.sub(r"\1", html)

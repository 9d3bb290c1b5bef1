"""MkDocs hook: the docstrings' Sphinx roles (``:class:`Estimator```) without the role.

The docstrings are written for Sphinx-style tools (``:param:`` lists, which mkdocstrings
parses, and ``:class:``/``:func:``/``:mod:`` roles, which it leaves as text in front of the
code span). This drops the role name from the rendered API pages, leaving the code span.
"""

from __future__ import annotations

import re

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import Files
from mkdocs.structure.pages import Page

ROLE = re.compile(r":(?:class|func|mod|data|meth|attr|exc|obj):(?=<code>)")


def on_page_content(html: str, page: Page, config: MkDocsConfig, files: Files) -> str:
    """``html`` without role names before code spans."""
    return ROLE.sub("", html)

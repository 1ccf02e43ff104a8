"""A griffe extension for the API reference: the docstrings' Sphinx roles as inline code.

The docstrings cite objects as Sphinx does (``:class:`~drift_policy.dagger.DaggerRunner```);
Markdown has no such roles, so each becomes inline code of what Sphinx would display (the last
component after ``~``). No links are made: a renamed internal then cannot break the build.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:mod|class|func|meth|attr|data|exc|obj|const|py:\w+):`(~?)([^`]+)`")


def _display(match: re.Match[str]) -> str:
    shorten, target = match.groups()
    if shorten:
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


def plain_roles(text: str) -> str:
    """``text`` with every Sphinx cross-reference role replaced by inline code."""
    return ROLE.sub(_display, text)


class SphinxRoles(griffe.Extension):
    """Rewrite the roles in every docstring as griffe loads it."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain_roles(obj.docstring.value)

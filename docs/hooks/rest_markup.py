"""Griffe extension: the reStructuredText markup of jaxftc's docstrings, as Markdown.

The docstrings are Google style (sections ``Args:``, ``Returns:``, ``Raises:``) with inline
reStructuredText: roles such as ``:func:`~jaxftc.rollout.build``` and double-backquoted
literals. mkdocstrings reads docstrings as Markdown, where those would show as written; this
turns them into inline code (``build``, the target's last part where the role has ``~``), and a
paragraph ending in ``::`` (reStructuredText's literal block) into one ending in ``:``.
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?[a-z]+:`(~?)([^`<]+?)(?:\s*<([^`>]+)>)?`")
_LITERAL = re.compile(r"``([^`]+?)``")
_LITERAL_BLOCK = re.compile(r"(\S)::[ \t]*$", re.M)


def markdown(text: str) -> str:
    """``text`` with its reStructuredText roles and literals as Markdown inline code."""

    def role(match: re.Match) -> str:
        tilde, title, target = match.groups()
        shown = title.strip() if target else title
        if tilde:
            shown = shown.rsplit(".", 1)[-1]
        return f"`{shown}`"

    text = _ROLE.sub(role, text)
    text = _LITERAL.sub(r"`\1`", text)
    return _LITERAL_BLOCK.sub(r"\1:", text)


class RestMarkup(griffe.Extension):
    """Rewrite every docstring griffe loads (modules, classes, functions, attributes)."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)

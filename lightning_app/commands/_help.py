"""The help of ``oasis-dc fit | validate | test | predict`` as plain text: docstrings shown without reST markup."""

from __future__ import annotations

import re

from jsonargparse import DefaultHelpFormatter

__all__ = ["PlainHelpFormatter", "plain_text"]

_ROLE = re.compile(r":(?:[a-z]+:)?[a-z]+:`(?P<tilde>~?)(?P<body>[^`]*)`")  # :class:`~a.b.C`, :py:func:`f`
_LINK = re.compile(r"`(?P<text>[^`<]+?)\s*<(?P<target>[^>`]+)>`__?")  # `text <https://...>`_
_REFERENCE = re.compile(r"`(?P<text>[^`]+)`__?")  # `text`_
_LITERAL = re.compile(r"``(?P<body>.+?)``", re.DOTALL)  # ``None``


def _role_text(match: re.Match) -> str:
    body = match["body"]
    titled = re.fullmatch(r"(?s)(.+?)\s*<[^>]*>", body)  # :ref:`the CLI docs <lightning-cli>` -> the CLI docs
    if titled:
        return titled[1]
    return body.rsplit(".", 1)[-1] if match["tilde"] else body


def plain_text(text: str) -> str:
    """``text`` without reST markup, as the help of the commands shows docstrings.

    A role keeps its text (the last name of a ``~``-path, the title of a titled reference), a literal loses its double
    backquotes, and a link keeps its text and its address.

    Args:
        text: a docstring or a part of one.

    Returns:
        The text as a terminal shows it.

    Examples:
        >>> plain_text(":class:`~oasis_modules.TrustedAnchors` and ``None``; see :data:`MAX_SKIPPED_IN_A_ROW`")
        'TrustedAnchors and None; see MAX_SKIPPED_IN_A_ROW'
        >>> plain_text("`Semantics <https://docs.pytorch.org/x.html>`_")
        'Semantics (https://docs.pytorch.org/x.html)'

    """
    text = _ROLE.sub(_role_text, text)
    text = _LINK.sub(lambda m: f"{m['text']} ({m['target']})", text)
    text = _REFERENCE.sub(lambda m: m["text"], text)
    return _LITERAL.sub(lambda m: m["body"], text)


class PlainHelpFormatter(DefaultHelpFormatter):
    """jsonargparse's help formatter, with the reST markup of docstrings (the project's and Lightning's) removed.

    The help of ``fit``, ``validate``, ``test`` and ``predict`` is built from docstrings; this shows them as text
    (:func:`plain_text`), before they are wrapped.
    """

    def _get_help_string(self, action) -> str:
        return plain_text(super()._get_help_string(action))

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain_text(text))

    def start_section(self, heading: str | None) -> None:
        super().start_section(plain_text(heading) if heading else heading)

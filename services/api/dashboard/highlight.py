"""RAPID syntax highlighting on the server: module text in, escaped HTML lines out.

A lenient tokenizer (unlike the engine's checker it never refuses a text: whatever a module
holds, it is shown): every piece of text is HTML-escaped before it is wrapped in a ``<span>``,
so a module cannot inject markup into the page. Keywords are RAPID's reserved words (the
engine's list); data types and the instructions this project writes get their own classes.
"""

from __future__ import annotations

import functools
import re

from markupsafe import Markup, escape

from aligner_engine.rapid.names import RESERVED_WORDS

DATA_TYPES = frozenset(
    """bool num dnum string robtarget jointtarget tooldata wobjdata speeddata zonedata loaddata
    pose pos orient confdata extjoint signaldo signaldi""".split()  # noqa: SIM905
)
INSTRUCTIONS = frozenset(
    """MoveL MoveJ MoveC MoveAbsJ SetDO WaitTime ConfL ConfJ Load UnLoad TPWrite Stop
    WaitDI StartLoad WaitLoad""".split()  # noqa: SIM905
)
_TOKEN = re.compile(
    r"""
    (?P<comment>![^\n]*)
  | (?P<string>"[^"\n]*"?)
  | (?P<number>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
  | (?P<option>\\[A-Za-z_][A-Za-z0-9_]*)
  | (?P<word>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<other>[^!"\dA-Za-z_\\]+|.)
    """,
    re.VERBOSE,
)


def _classify(kind: str, text: str) -> str | None:
    if kind == "word":
        if text.upper() in RESERVED_WORDS:
            return "kw"
        if text in DATA_TYPES:
            return "ty"
        if text in INSTRUCTIONS:
            return "fn"
        return None
    return {"comment": "cm", "string": "st", "number": "nu", "option": "op"}.get(kind)


def highlight_line(line: str) -> Markup:
    parts: list[str] = []
    for match in _TOKEN.finditer(line):
        kind = match.lastgroup or "other"
        text = str(escape(match.group()))
        css = _classify(kind, match.group())
        parts.append(f'<span class="r-{css}">{text}</span>' if css else text)
    # Every piece above was escaped, so the joined text is safe markup.
    return Markup("".join(parts))


@functools.lru_cache(maxsize=64)
def highlight(text: str) -> tuple[Markup, ...]:
    """One highlighted HTML line per line of ``text`` (cached: modules are immutable)."""
    return tuple(highlight_line(line) for line in text.replace("\r\n", "\n").split("\n"))

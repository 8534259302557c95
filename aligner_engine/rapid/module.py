"""Writing RAPID module text: deterministic, lines within the limit, split when too long.

The writer knows nothing about tool paths: it takes header comments, data declarations and
instructions (``aligner_engine.rapid.types``) and lays them out. One call gives one module, or,
when the program would exceed ``max_lines_per_module``, a main module plus numbered part
modules. Parts hold consecutive runs of the cutting moves, each in its own procedure; the main
module loads every part first (``Load \\Dynamic``), then calls them one after the other with
late binding (``%"<routine>"%;``) and unloads them at the end. Loading up front keeps the
motion continuous between parts (a ``Load`` between moves would stop the robot on the loop).
"""

from __future__ import annotations

import bisect
import re
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass

from aligner_engine.rapid.names import is_identifier
from aligner_engine.rapid.types import (
    Comment,
    Declaration,
    Instruction,
    LateCall,
    Load,
    UnLoad,
)

INDENT = "  "
_COMMA = re.compile(",")


@dataclass(frozen=True)
class RapidLimits:
    """Controller limits the writer respects (UNVERIFIED on real controllers: configurable)."""

    max_lines_per_module: int = 5000
    max_line_length: int = 80
    max_identifier_length: int = 32
    module_dir: str = "HOME:/trim"  # where the main module loads part modules from


@dataclass(frozen=True)
class RapidFile:
    """One module: ``name`` is the RAPID module name, the file is ``<name>.mod``."""

    name: str
    text: str

    @property
    def filename(self) -> str:
        return f"{self.name}.mod"


def wrap_statement(statement: str, indent: str, width: int) -> list[str]:
    """Break one statement after commas (never inside a string) so each line fits ``width``.

    Continuation lines are indented two more spaces; RAPID is free-format, a statement may run
    over several lines. Each line takes as much as fits (up to its last comma that does).
    """
    first = indent + statement
    if len(first) <= width or statement.startswith("!"):
        return [first]
    if '"' not in statement:  # no string: after every comma (found at C speed)
        breaks = [m.end() for m in _COMMA.finditer(statement)]
    else:
        breaks, in_string = [], False
        for i, ch in enumerate(statement):
            if ch == '"':
                in_string = not in_string
            elif ch == "," and not in_string:
                breaks.append(i + 1)
    lines: list[str] = []
    start, lead = 0, indent
    while len(lead) + len(statement) - start > width:
        k = bisect.bisect_right(breaks, start + width - len(lead)) - 1
        if k < 0 or breaks[k] <= start:  # not even the next piece fits
            k = bisect.bisect_right(breaks, start)
            end = breaks[k] if k < len(breaks) else len(statement)
            line = lead + statement[start:end]
            raise ValueError(f"cannot wrap RAPID statement to {width} chars: {line!r}")
        lines.append(lead + statement[start : breaks[k]])
        start, lead = breaks[k], indent + INDENT
    lines.append(lead + statement[start:])
    return lines


def _comment_lines(texts: Sequence[str], indent: str, width: int) -> list[str]:
    """``! text`` lines, word-wrapped to ``width`` (long words are broken)."""
    out: list[str] = []
    room = width - len(indent) - 2
    for text in texts:
        pieces = textwrap.wrap(text.replace("\n", " "), room, break_on_hyphens=False)
        out += [f"{indent}! {piece}".rstrip() for piece in pieces] or [indent + "!"]
    return out


def _body_lines(instructions: Sequence[Instruction], indent: str, width: int) -> list[list[str]]:
    out: list[list[str]] = []
    for ins in instructions:
        if isinstance(ins, Comment):
            out.append(_comment_lines([ins.text], indent, width))
        else:
            out.append(wrap_statement(ins.render(), indent, width))
    return out


def _module_text(
    name: str,
    header: Sequence[str],
    declarations: Sequence[Declaration],
    routines: Sequence[tuple[str, list[list[str]]]],
    width: int,
) -> str:
    lines = [f"MODULE {name}"]
    lines += _comment_lines(header, INDENT, width)
    for decl in declarations:
        lines += wrap_statement(decl.render(), INDENT, width)
    for routine, body in routines:
        lines.append(f"{INDENT}PROC {routine}()")
        for block in body:
            lines += block
        lines.append(f"{INDENT}ENDPROC")
    lines.append("ENDMODULE")
    return "\n".join(lines) + "\n"


def write_modules(
    name: str,
    header: Sequence[str],
    declarations: Sequence[Declaration],
    setup: Sequence[Instruction],
    body: Sequence[Instruction],
    teardown: Sequence[Instruction],
    limits: RapidLimits = RapidLimits(),
) -> tuple[RapidFile, ...]:
    """Lay out a program as one module (``PROC main()``), or main + parts when too long.

    name : module name (a valid identifier, at most max_identifier_length - 4 chars so the
        part names ``<name>_P01`` fit). setup / body / teardown : instructions; only ``body``
        (the cutting moves) is split across parts. Returns the main module first.
    """
    if not is_identifier(name, limits.max_identifier_length - 4):
        raise ValueError(f"module name {name!r} is not a RAPID identifier short enough")
    width = limits.max_line_length
    body_indent = INDENT * 2
    setup_lines = _body_lines(setup, body_indent, width)
    body_blocks = _body_lines(body, body_indent, width)
    teardown_lines = _body_lines(teardown, body_indent, width)
    single = _module_text(
        name, header, declarations, [("main", setup_lines + body_blocks + teardown_lines)], width
    )
    if single.count("\n") <= limits.max_lines_per_module:
        return (RapidFile(name, single),)

    # Each part repeats the declarations (PERS are shared by name across modules; CONST are
    # LOCAL so the copies do not clash) and holds as many body blocks as fit.
    part_header_template = "part 99 of 99 of {name}; loaded and called by {name}"
    overhead = _module_text(
        name + "_P00", [part_header_template.format(name=name)], declarations, [("r", [])], width
    ).count("\n")
    room = limits.max_lines_per_module - overhead
    chunks: list[list[list[str]]] = [[]]
    used = 0
    for block in body_blocks:
        if used + len(block) > room and chunks[-1]:
            chunks.append([])
            used = 0
        chunks[-1].append(block)
        used += len(block)
    if len(chunks) > 99:
        raise ValueError("program needs more than 99 part modules")
    parts: list[RapidFile] = []
    main_calls: list[Instruction] = []
    loads: list[Instruction] = []
    unloads: list[Instruction] = []
    for k, chunk in enumerate(chunks, start=1):
        part_name = f"{name}_P{k:02d}"
        routine = f"{name}_R{k:02d}"
        part_header = [
            part_header_template.replace("99 of 99", f"{k} of {len(chunks)}").format(name=name)
        ]
        parts.append(
            RapidFile(
                part_name,
                _module_text(part_name, part_header, declarations, [(routine, chunk)], width),
            )
        )
        path = f"{limits.module_dir.rstrip('/')}/{part_name}.mod"
        loads.append(Load(path))
        unloads.append(UnLoad(path))
        main_calls.append(LateCall(routine))
    main_body = (
        _body_lines(loads, body_indent, width)
        + setup_lines
        + _body_lines(main_calls, body_indent, width)
        + teardown_lines
        + _body_lines(unloads, body_indent, width)
    )
    main = RapidFile(name, _module_text(name, header, declarations, [("main", main_body)], width))
    too_long = [f.name for f in (main, *parts) if f.text.count("\n") > limits.max_lines_per_module]
    if too_long:
        raise ValueError(f"module {too_long[0]} exceeds {limits.max_lines_per_module} lines")
    return (main, *parts)

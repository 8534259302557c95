"""A RAPID checker for the subset of the language this project writes.

Tokenizer plus recursive-descent parser: one ``MODULE`` per text; module-level ``PERS`` /
``CONST`` / ``VAR`` declarations (optionally ``LOCAL`` or ``TASK``); ``PROC name()`` routines
whose statements are instruction calls with positional and ``\\Optional[:=value]`` arguments,
or late-bound calls ``%"name"%;``. Literals: numbers, strings, TRUE/FALSE, aggregates
``[...]``. Checked beyond syntax: the arity (shape) of robtarget / tooldata / wobjdata /
speeddata / zonedata / loaddata / pose / confdata literals, unit quaternions, identifiers
(letter first, letters/digits/_, length limit, not reserved), the line-length limit, the
arguments of the instructions we emit (MoveL/MoveJ/MoveAbsJ, SetDO, WaitTime, ConfL/ConfJ,
Load, UnLoad, TPWrite, Stop) and that the data they name is declared with the right type.

It is not ABB's parser: a real controller or RobotStudio remains the final check (see
abb_controller_interface.md §6). The mock controller uses ``check_module`` to accept or
reject ``loadmod``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from aligner_engine.rapid.names import RESERVED_WORDS

SINGLE_MAX = 3.4028235e38  # RAPID num is single precision (RREF p.80)


class RapidSyntaxError(ValueError):
    """A module text the checker rejects; ``line`` and ``column`` are 1-based."""

    def __init__(self, line: int, column: int, message: str) -> None:
        self.line = line
        self.column = column
        self.message = message
        super().__init__(f"line {line}, column {column}: {message}")


@dataclass(frozen=True)
class DataDeclaration:
    storage: str  # "PERS" | "CONST" | "VAR"
    scope: str  # "" | "LOCAL" | "TASK"
    type_name: str
    name: str
    line: int


@dataclass(frozen=True)
class MoveTarget:
    """A motion instruction with an inline robtarget, read back from the text."""

    instruction: str
    line: int
    position_mm: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    speed: str
    zone: str
    tool: str
    wobj: str | None
    robconf: tuple[int, int, int, int] = (0, 0, 0, 0)


@dataclass(frozen=True)
class CheckedModule:
    """What a module that passed the checker contains."""

    name: str
    routines: tuple[str, ...]
    declarations: tuple[DataDeclaration, ...]
    moves: tuple[MoveTarget, ...]
    late_calls: tuple[str, ...]
    loads: tuple[str, ...]
    n_lines: int
    joint_moves: tuple[tuple[float, ...], ...] = ()  # MoveAbsJ targets [j1..j6], in order


# ----------------------------------------------------------------------------------------------
# Tokens

# Building NamedTuples through tuple.__new__ skips their Python-level __new__ wrapper, which
# dominated the checker's time on 1,000-move modules.
_new = tuple.__new__


class _Tok(NamedTuple):
    kind: str  # "id" | "num" | "str" | "op" | "eof"
    text: str
    line: int
    col: int


# Whitespace is a token of its own, so m.start() and m.group() are the token's own (cheaper
# than by group name); the commonest kinds come first. A number directly followed by a
# letter or _ is a bad identifier: the atomic group keeps the number as long as it can be.
_NUMBER = r"(?>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
_TOKEN_RE = re.compile(
    rf"""(?P<ws>[ \t\r]+)
  | (?P<num>{_NUMBER})(?![A-Za-z_])
  | (?P<op>:=|[\[\](),;\\%+\-])
  | (?P<id>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<nl>\n)
  | (?P<comment>![^\n]*)
  | (?P<badnum>{_NUMBER}[A-Za-z_])
  | (?P<str>"[^"\n]*")
  | (?P<bad>.)
    """,
    re.VERBOSE,
)


def _tokenize(text: str, max_identifier_length: int) -> list[_Tok]:
    toks: list[_Tok] = []
    line = 1
    line_start = 0
    append = toks.append
    for m in _TOKEN_RE.finditer(text):
        kind = m.lastgroup
        if kind == "num" or kind == "op":
            append(_new(_Tok, (kind, m.group(), line, m.start() - line_start + 1)))
        elif kind == "ws" or kind == "comment":
            continue
        elif kind == "nl":
            line += 1
            line_start = m.end()
        elif kind == "id":
            value = m.group()
            col = m.start() - line_start + 1
            if value[0] == "_":
                raise RapidSyntaxError(line, col, f"bad identifier {value!r}: starts with _")
            if len(value) > max_identifier_length:
                raise RapidSyntaxError(
                    line, col, f"identifier {value!r} longer than {max_identifier_length} chars"
                )
            append(_new(_Tok, ("id", value, line, col)))
        elif kind == "str":
            value = m.group()
            col = m.start() - line_start + 1
            if len(value) - 2 > 80:
                raise RapidSyntaxError(line, col, "string longer than 80 characters")
            append(_new(_Tok, ("str", value[1:-1], line, col)))
        elif kind == "badnum":
            raise RapidSyntaxError(
                line, m.start() - line_start + 1, "bad identifier: must start with a letter"
            )
        else:
            ch = m.group()
            col = m.start() - line_start + 1
            if ch == '"':
                raise RapidSyntaxError(line, col, "string not closed on its line")
            raise RapidSyntaxError(line, col, f"unexpected character {ch!r}")
    toks.append(_new(_Tok, ("eof", "", line, len(text) - line_start + 1)))
    return toks


# ----------------------------------------------------------------------------------------------
# Values


class _Ident(NamedTuple):
    name: str
    line: int
    col: int


class _Agg(NamedTuple):
    items: tuple[Any, ...]
    line: int
    col: int


class _Num(NamedTuple):
    value: float
    line: int
    col: int


class _Str(NamedTuple):
    value: str
    line: int
    col: int


class _Bool(NamedTuple):
    value: bool
    line: int
    col: int


_Value = _Ident | _Agg | _Num | _Str | _Bool

# Shapes of the record types we write: a tuple of field kinds; a kind is "num", "bool",
# "string" or another record type name.
_SHAPES: dict[str, tuple[str, ...]] = {
    "pos": ("num",) * 3,
    "orient": ("num",) * 4,
    "pose": ("pos", "orient"),
    "confdata": ("num",) * 4,
    "extjoint": ("num",) * 6,
    "robtarget": ("pos", "orient", "confdata", "extjoint"),
    "robjoint": ("num",) * 6,
    "jointtarget": ("robjoint", "extjoint"),
    "loaddata": ("num", "pos", "orient", "num", "num", "num"),
    "tooldata": ("bool", "pose", "loaddata"),
    "wobjdata": ("bool", "bool", "string", "pose", "pose"),
    "speeddata": ("num",) * 4,
    "zonedata": ("bool",) + ("num",) * 6,
    "num": ("num",),
    "bool": ("bool",),
    "string": ("string",),
}
_BUILTIN_SPEED = re.compile(r"^(v\d+|vmax)$")
_BUILTIN_ZONE = re.compile(r"^(fine|z\d+)$")
_BUILTINS = {
    "speeddata": _BUILTIN_SPEED,
    "zonedata": _BUILTIN_ZONE,
    "tooldata": re.compile(r"^tool0$"),
    "wobjdata": re.compile(r"^wobj0$"),
}


def _pos(v: _Value) -> tuple[int, int]:
    return v.line, v.col


def _check_shape(value: _Value, type_name: str, what: str, quat_tol: float) -> None:
    shape = _SHAPES[type_name]
    if type_name == "num":
        if not isinstance(value, _Num):
            raise RapidSyntaxError(*_pos(value), f"{what}: expected a number")
        return
    if type_name == "bool":
        if not isinstance(value, _Bool):
            raise RapidSyntaxError(*_pos(value), f"{what}: expected TRUE or FALSE")
        return
    if type_name == "string":
        if not isinstance(value, _Str):
            raise RapidSyntaxError(*_pos(value), f"{what}: expected a string")
        return
    if not isinstance(value, _Agg):
        raise RapidSyntaxError(*_pos(value), f"{what}: expected a {type_name} aggregate")
    if len(value.items) != len(shape):
        raise RapidSyntaxError(
            *_pos(value),
            f"{what}: {type_name} needs {len(shape)} components, got {len(value.items)}",
        )
    for k, (item, kind) in enumerate(zip(value.items, shape, strict=True)):
        if kind == "num" and type(item) is _Num:
            continue  # the commonest leaf, settled without the call
        _check_shape(item, kind, f"{what}[{k + 1}]", quat_tol)
    if type_name == "orient":
        norm = math.sqrt(sum(item.value**2 for item in value.items))
        if abs(norm - 1.0) > quat_tol:
            raise RapidSyntaxError(
                *_pos(value), f"{what}: quaternion is not normalised (norm {norm:.7f})"
            )


# ----------------------------------------------------------------------------------------------
# Parser


class _Parser:
    def __init__(self, toks: list[_Tok], quat_tol: float) -> None:
        self.toks = toks
        self.i = 0
        self.quat_tol = quat_tol

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def error(self, message: str, tok: _Tok | None = None) -> RapidSyntaxError:
        t = tok or self.tok
        return RapidSyntaxError(t.line, t.col, message)

    def describe(self, tok: _Tok) -> str:
        return "end of text" if tok.kind == "eof" else repr(tok.text)

    # is_op, is_word and advance run a few hundred thousand times per module: no property.
    def is_word(self, word: str) -> bool:
        tok = self.toks[self.i]
        return tok.kind == "id" and tok.text.upper() == word

    def is_op(self, op: str) -> bool:
        tok = self.toks[self.i]
        return tok.kind == "op" and tok.text == op

    def expect_word(self, word: str) -> _Tok:
        if not self.is_word(word):
            raise self.error(f"expected {word}, found {self.describe(self.tok)}")
        return self.advance()

    def expect_op(self, op: str, context: str = "") -> _Tok:
        if self.is_op(op):
            return self.advance()
        where = f" {context}" if context else ""
        if op == ";" and self.i:
            # A missing ';' is reported where the statement it should close ends.
            prev = self.toks[self.i - 1]
            raise RapidSyntaxError(
                prev.line,
                prev.col + len(prev.text),
                f"missing ';'{where} (found {self.describe(self.tok)})",
            )
        raise self.error(f"expected {op!r}{where}, found {self.describe(self.tok)}")

    def advance(self) -> _Tok:
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def identifier(self, what: str) -> _Tok:
        tok = self.tok
        if tok.kind != "id":
            raise self.error(f"expected {what} (an identifier), found {self.describe(tok)}")
        if tok.text.upper() in RESERVED_WORDS:
            raise self.error(f"{tok.text!r} is a reserved word, not a valid {what}")
        return self.advance()

    # values
    def value(self) -> _Value:
        tok = self.toks[self.i]
        if tok.kind == "num":
            self.i += 1
            v = float(tok.text)
            if v <= SINGLE_MAX:  # unsigned: finite and in range (else _num raises)
                return _new(_Num, (v, tok.line, tok.col))
            return self._num(v, tok)
        if tok.kind == "op" and tok.text in ("-", "+"):
            self.advance()
            num = self.tok
            if num.kind != "num":
                raise self.error("expected a number after sign")
            self.advance()
            v = float(num.text) * (-1 if tok.text == "-" else 1)
            return self._num(v, tok)
        if tok.kind == "str":
            self.advance()
            return _new(_Str, (tok.text, tok.line, tok.col))
        if tok.kind == "id":
            up = tok.text.upper()
            if up in ("TRUE", "FALSE"):
                self.advance()
                return _new(_Bool, (up == "TRUE", tok.line, tok.col))
            if up in RESERVED_WORDS:
                raise self.error(f"unexpected reserved word {tok.text!r}")
            self.advance()
            return _new(_Ident, (tok.text, tok.line, tok.col))
        if tok.kind == "op" and tok.text == "[":
            self.i += 1
            items = [self.value()]
            # Aggregates are mostly numbers: those are read here, the rest by value().
            toks = self.toks
            append = items.append
            i = self.i
            while True:
                sep = toks[i]
                if sep.kind != "op" or sep.text != ",":
                    break
                item = toks[i + 1]
                if item.kind == "num":
                    v = float(item.text)
                    if v <= SINGLE_MAX:
                        i += 2
                        append(_new(_Num, (v, item.line, item.col)))
                        continue
                self.i = i + 1
                append(self.value())
                i = self.i
            self.i = i
            if not (sep.kind == "op" and sep.text == "]"):
                raise self.error(f"expected ',' or ']' in aggregate, found {self.describe(tok)}")
            self.i += 1
            return _new(_Agg, (tuple(items), tok.line, tok.col))
        raise self.error(f"expected a value, found {self.describe(tok)}")

    def _num(self, v: float, tok: _Tok) -> _Num:
        if not math.isfinite(v) or abs(v) > SINGLE_MAX:
            raise self.error("number out of the single-precision range", tok)
        return _new(_Num, (v, tok.line, tok.col))


@dataclass
class _Call:
    name: str
    line: int
    col: int
    args: list[_Value]
    optional: dict[str, _Value | None]
    late: bool = False


def _parse_statement(p: _Parser) -> _Call:
    if p.is_op("%"):
        start = p.advance()
        if p.tok.kind != "str":
            raise p.error("expected a routine name string after '%'")
        name = p.advance().text
        p.expect_op("%", "to close the late-bound call")
        p.expect_op(";")
        return _Call(name, start.line, start.col, [], {}, late=True)
    name_tok = p.identifier("instruction")
    call = _Call(name_tok.text, name_tok.line, name_tok.col, [], {})
    expect_item = True  # at the start or after a comma
    while not p.is_op(";"):
        if p.tok.kind == "eof" or (p.tok.kind == "id" and p.tok.text.upper() == "ENDPROC"):
            p.expect_op(";")
        if p.is_op("\\"):
            p.advance()
            opt = p.identifier("optional argument")
            val: _Value | None = None
            if p.is_op(":="):
                p.advance()
                val = p.value()
            if opt.text in call.optional:
                raise p.error(f"optional argument \\{opt.text} given twice", opt)
            call.optional[opt.text] = val
            expect_item = False
        elif expect_item:
            call.args.append(p.value())
            expect_item = False
        elif p.is_op(","):
            p.advance()
            expect_item = True
            if p.is_op(";"):
                raise p.error("argument missing after ','")
        else:
            p.expect_op(";")
    if expect_item and (call.args or call.optional):
        raise p.error("argument missing after ','")
    p.advance()
    return call


def check_module(
    text: str,
    max_line_length: int = 80,
    max_identifier_length: int = 32,
    quaternion_tolerance: float = 1e-5,
) -> CheckedModule:
    """Check one module text; return what it holds or raise RapidSyntaxError(line, column, msg).

    text : the whole ``.mod`` file. The limits are the controller's (configurable because the
    real ones are UNVERIFIED); the quaternion tolerance allows for 6-decimal rounding.
    """
    for number, line in enumerate(text.split("\n"), start=1):
        if len(line.rstrip("\r")) > max_line_length:
            raise RapidSyntaxError(
                number, max_line_length + 1, f"line longer than {max_line_length} characters"
            )
    p = _Parser(_tokenize(text, max_identifier_length), quaternion_tolerance)
    if p.tok.kind == "eof":
        raise p.error("empty module: expected MODULE")
    p.expect_word("MODULE")
    name = p.identifier("module name").text
    if p.is_op("("):
        p.advance()
        while True:
            # SYSMODULE, NOVIEW, ... are reserved words, so read the word token as it is.
            attr = p.tok
            if attr.kind != "id":
                raise p.error(f"expected a module attribute, found {p.describe(attr)}")
            p.advance()
            if attr.text.upper() not in ("SYSMODULE", "NOVIEW", "NOSTEPIN", "VIEWONLY", "READONLY"):
                raise p.error(f"unknown module attribute {attr.text!r}", attr)
            if p.is_op(","):
                p.advance()
                continue
            p.expect_op(")", "after module attributes")
            break

    declarations: list[DataDeclaration] = []
    values: dict[str, tuple[str, _Value | None]] = {}
    routines: list[tuple[str, list[_Call]]] = []
    seen: dict[str, int] = {}

    def define(tok: _Tok, kind: str) -> None:
        key = tok.text.upper()
        if key in seen:
            raise p.error(f"{tok.text!r} is declared twice (first on line {seen[key]})", tok)
        seen[key] = tok.line

    while True:
        if p.is_word("ENDMODULE"):
            break
        if p.tok.kind == "eof":
            raise p.error("missing ENDMODULE")
        scope = ""
        start = p.tok
        if p.is_word("LOCAL") or p.is_word("TASK"):
            scope = p.advance().text.upper()
        if p.is_word("PERS") or p.is_word("CONST") or p.is_word("VAR"):
            if routines:
                raise p.error("data declaration after a routine (declare data first)")
            storage = p.advance().text.upper()
            type_tok = p.identifier("data type")
            type_name = type_tok.text.lower()
            if type_name not in _SHAPES:
                raise p.error(f"unsupported data type {type_tok.text!r}", type_tok)
            name_tok = p.identifier("data name")
            define(name_tok, "data")
            init: _Value | None = None
            if p.is_op(":="):
                p.advance()
                init = p.value()
                _check_shape(init, type_name, f"{name_tok.text}", p.quat_tol)
            elif storage == "CONST":
                raise p.error(f"CONST {name_tok.text} needs a value ':='")
            p.expect_op(";", f"after the declaration of {name_tok.text}")
            declarations.append(
                DataDeclaration(storage, scope, type_name, name_tok.text, start.line)
            )
            values[name_tok.text.upper()] = (type_name, init)
            continue
        if p.is_word("PROC"):
            if scope == "TASK":
                raise p.error("TASK is not allowed on a routine")
            p.advance()
            rname = p.identifier("routine name")
            define(rname, "routine")
            p.expect_op("(", f"after PROC {rname.text}")
            p.expect_op(")", f"PROC {rname.text} takes no parameters here")
            calls: list[_Call] = []
            while not p.is_word("ENDPROC"):
                if p.tok.kind == "eof" or p.is_word("ENDMODULE") or p.is_word("PROC"):
                    raise p.error(f"PROC {rname.text} (line {rname.line}) has no ENDPROC")
                calls.append(_parse_statement(p))
            p.advance()
            routines.append((rname.text, calls))
            continue
        if p.is_word("ENDPROC"):
            raise p.error("ENDPROC without PROC")
        raise p.error(f"expected a declaration, PROC or ENDMODULE, found {p.describe(p.tok)}")
    p.advance()
    if p.tok.kind != "eof":
        raise p.error(f"text after ENDMODULE: {p.describe(p.tok)}")

    routine_names = {r.upper() for r, _ in routines}
    moves: list[MoveTarget] = []
    joint_moves: list[tuple[float, ...]] = []
    late_calls: list[str] = []
    loads: list[str] = []
    for _, calls in routines:
        for call in calls:
            if call.late:
                late_calls.append(call.name)
                continue
            _check_call(call, values, routine_names, moves, loads, p.quat_tol, joint_moves)
    return CheckedModule(
        name=name,
        routines=tuple(r for r, _ in routines),
        declarations=tuple(declarations),
        moves=tuple(moves),
        late_calls=tuple(late_calls),
        loads=tuple(loads),
        n_lines=text.count("\n"),
        joint_moves=tuple(joint_moves),
    )


def _fail(v: _Value | _Call, message: str) -> RapidSyntaxError:
    return RapidSyntaxError(v.line, v.col, message)


def _ref(v: _Value, type_name: str, values: dict[str, tuple[str, _Value | None]], what: str) -> str:
    if not isinstance(v, _Ident):
        raise _fail(v, f"{what}: expected the name of a {type_name}")
    builtin = _BUILTINS.get(type_name)
    if builtin is not None and builtin.match(v.name):
        return v.name
    declared = values.get(v.name.upper())
    if declared is None:
        raise _fail(v, f"{what}: {v.name!r} is not declared in this module")
    if declared[0] != type_name:
        raise _fail(v, f"{what}: {v.name!r} is a {declared[0]}, expected {type_name}")
    return v.name


def _arity(call: _Call, n: int, allowed: Sequence[str]) -> None:
    if len(call.args) != n:
        raise _fail(call, f"{call.name} takes {n} arguments, got {len(call.args)}")
    for opt in call.optional:
        if opt not in allowed:
            raise _fail(call, f"{call.name} has no optional argument \\{opt}")


def _check_call(
    call: _Call,
    values: dict[str, tuple[str, _Value | None]],
    routines: set[str],
    moves: list[MoveTarget],
    loads: list[str],
    quat_tol: float,
    joint_moves: list[tuple[float, ...]] | None = None,
) -> None:
    name = call.name
    if name in ("MoveL", "MoveJ", "MoveAbsJ"):
        absolute = name == "MoveAbsJ"
        optional = ("WObj", "TLoad", "Inpos", "V", "T", "Z", "Conc")
        _arity(call, 4, optional + (("ID", "NoEOffs") if absolute else ()))
        target = call.args[0]
        kind = "jointtarget" if absolute else "robtarget"
        what = f"{name} {'ToJointPos' if absolute else 'ToPoint'}"
        if isinstance(target, _Agg):
            _check_shape(target, kind, what, quat_tol)
        else:
            _ref(target, kind, values, what)
        speed = _ref(call.args[1], "speeddata", values, f"{name} Speed")
        zone = _ref(call.args[2], "zonedata", values, f"{name} Zone")
        tool = _ref(call.args[3], "tooldata", values, f"{name} Tool")
        wobj_v = call.optional.get("WObj")
        wobj = None
        if "WObj" in call.optional:
            if wobj_v is None:
                raise _fail(call, f"{name} \\WObj needs a value (\\WObj:=name)")
            wobj = _ref(wobj_v, "wobjdata", values, f"{name} \\WObj")
        tool_init = values.get(tool.upper(), ("", None))[1]
        if (
            isinstance(tool_init, _Agg)
            and isinstance(tool_init.items[0], _Bool)
            and not tool_init.items[0].value
        ):
            # A stationary tool: the work object must be given and robot-held (RREF p.225).
            wobj_init = values.get((wobj or "").upper(), ("", None))[1]
            held = (
                isinstance(wobj_init, _Agg)
                and isinstance(wobj_init.items[0], _Bool)
                and wobj_init.items[0].value
            )
            if not held:
                raise _fail(call, f"{name} with stationary tool {tool} needs a robot-held \\WObj")
        if absolute:
            if isinstance(target, _Agg) and joint_moves is not None:
                joints = target.items[0]
                assert isinstance(joints, _Agg)
                joint_moves.append(tuple(float(x.value) for x in joints.items))
        elif isinstance(target, _Agg):
            t, q, c = target.items[0], target.items[1], target.items[2]
            assert isinstance(t, _Agg) and isinstance(q, _Agg) and isinstance(c, _Agg)
            px, py, pz = (float(x.value) for x in t.items)
            qw, qx, qy, qz = (float(x.value) for x in q.items)
            cf1, cf4, cf6, cfx = (int(float(x.value)) for x in c.items)
            moves.append(
                MoveTarget(
                    name,
                    call.line,
                    (px, py, pz),
                    (qw, qx, qy, qz),
                    speed,
                    zone,
                    tool,
                    wobj,
                    (cf1, cf4, cf6, cfx),
                )
            )
    elif name == "SetDO":
        _arity(call, 2, ("SDelay", "Sync"))
        if not isinstance(call.args[0], _Ident):
            raise _fail(call.args[0], "SetDO Signal: expected a signal name")
        v = call.args[1]
        if not isinstance(v, _Num) or v.value not in (0.0, 1.0):
            raise _fail(v, "SetDO Value: expected 0 or 1")
    elif name == "WaitTime":
        _arity(call, 1, ("InPos",))
        v = call.args[0]
        if not isinstance(v, _Num) or v.value < 0:
            raise _fail(v, "WaitTime: expected a time ≥ 0 s")
    elif name in ("ConfL", "ConfJ"):
        _arity(call, 0, ("On", "Off"))
        if len(call.optional) != 1 or any(v is not None for v in call.optional.values()):
            raise _fail(call, f"{name} takes exactly one of \\On or \\Off")
    elif name in ("Load", "UnLoad", "TPWrite"):
        _arity(call, 1, ("Dynamic", "File") if name == "Load" else ())
        if not isinstance(call.args[0], _Str):
            raise _fail(call.args[0], f"{name}: expected a string")
        if name == "Load":
            loads.append(call.args[0].value)
    elif name == "Stop" or name.upper() in routines:
        _arity(call, 0, ())
    else:
        raise _fail(call, f"unknown instruction {name!r} (not in the checked subset)")

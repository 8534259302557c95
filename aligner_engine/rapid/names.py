"""Turning job ids and other text into valid RAPID identifiers.

A RAPID identifier starts with a letter, then letters, digits and ``_``; the length limit
(commonly 32) is a controller setting (UNVERIFIED, abb_controller_interface.md §5), so it is a
parameter. Reserved words are avoided by a prefix.
"""

from __future__ import annotations

import hashlib
import re

IDENTIFIER_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*")  # use with fullmatch

# The reserved words of RAPID (RAPID overview, "Reserved words"), upper case.
RESERVED_WORDS = frozenset(
    """ALIAS AND BACKWARD CASE CONNECT CONST DEFAULT DIV DO ELSE ELSEIF ENDFOR ENDFUNC ENDIF
    ENDMODULE ENDPROC ENDRECORD ENDTEST ENDTRAP ENDWHILE ERROR EXIT FALSE FOR FROM FUNC GOTO IF
    INOUT LOCAL MOD MODULE NOSTEPIN NOT NOVIEW OR PERS PROC RAISE READONLY RECORD RETRY RETURN
    STEP SYSMODULE TEST THEN TO TRAP TRUE TRYNEXT UNDO VAR VIEWONLY WHILE WITH XOR TASK""".split()  # noqa: SIM905
)


def is_identifier(name: str, max_length: int = 32) -> bool:
    """True if ``name`` is a valid, non-reserved RAPID identifier of at most max_length chars."""
    return (
        bool(IDENTIFIER_RE.fullmatch(name))
        and len(name) <= max_length
        and name.upper() not in RESERVED_WORDS
    )


def sanitize_identifier(text: str, max_length: int = 32, prefix: str = "J") -> str:
    """A valid RAPID identifier derived from ``text``, deterministic.

    Characters outside [A-Za-z0-9_] become ``_`` (runs collapsed); a name not starting with a
    letter, or a reserved word, gets ``prefix`` + ``_``. When the result is too long it is cut
    and ends with 6 hex digits of the SHA-256 of ``text``, so two long ids differing only at the
    end still give different names.
    """
    if not IDENTIFIER_RE.fullmatch(prefix):
        raise ValueError(f"prefix {prefix!r} is not an identifier")
    name = re.sub(r"[^A-Za-z0-9_]+", "_", text.strip()).strip("_")
    name = re.sub(r"_+", "_", name)
    if not name or not name[0].isalpha() or name.upper() in RESERVED_WORDS:
        name = f"{prefix}_{name}" if name else prefix
    if len(name) > max_length:
        digest = hashlib.sha256(text.encode("utf-8")).hexdigest()[:6]
        name = name[: max_length - 7].rstrip("_") + "_" + digest
    return name

"""Remote paths built from job data, and the RAPID identifier check done before anything is sent.

The remote directory comes from the controller record (an admin setting); the file name comes
from the job (its module name). Neither may walk out of the configured directory: the file name
must be a RAPID identifier plus our fixed extension, so ``..``, ``/``, ``\\``, spaces, control
and non-ASCII characters never reach a controller.
"""

from __future__ import annotations

import re

from aligner_engine.rapid.names import RESERVED_WORDS, is_identifier

# The length limit (commonly 32) is UNVERIFIED, so it is a parameter with that default.
DEFAULT_MAX_IDENTIFIER_LENGTH = 32
# fullmatch, so a trailing newline (which "$" lets through) is refused too.
_IDENTIFIER = re.compile(r"[A-Za-z][A-Za-z0-9_]*")

MODULE_EXTENSION = ".mod"
TEMP_EXTENSION = ".tmp"

# A remote directory: optional leading "/" or "$home"-style variable, then plain segments.
_DIR_SEGMENT = re.compile(r"[A-Za-z0-9_.-]+\Z")
_DIR_ROOT = re.compile(r"\$[A-Za-z][A-Za-z0-9_]*\Z")
_MODULE_HEADER = re.compile(r"^\s*MODULE\s+(\S+)", re.MULTILINE)


class UnsafePathError(ValueError):
    """A remote path or RAPID name that must not be sent to a controller."""


def check_rapid_identifier(
    name: str, what: str = "module name", max_length: int = DEFAULT_MAX_IDENTIFIER_LENGTH
) -> str:
    """Return ``name`` if it is a valid RAPID identifier (the engine's rule: letter first, then
    letters, digits or _, not a reserved word), else raise UnsafePathError."""
    well_formed = isinstance(name, str) and _IDENTIFIER.fullmatch(name) is not None
    if well_formed and is_identifier(name, max_length):
        return name
    if not well_formed:
        raise UnsafePathError(
            f"{what} {name!r} is not a RAPID identifier (a letter, then letters, digits or _)"
        )
    if name.upper() in RESERVED_WORDS:
        raise UnsafePathError(f"{what} {name!r} is a RAPID reserved word")
    raise UnsafePathError(f"{what} {name!r} is longer than {max_length} characters")


def module_name_of(text: str) -> str:
    """The name after ``MODULE`` in a module's text (first one), unchecked."""
    match = _MODULE_HEADER.search(text)
    if match is None:
        raise UnsafePathError("the module text has no MODULE header")
    return match.group(1)


def check_remote_dir(remote_dir: str) -> str:
    """Normalise a configured remote directory; reject ``..``, empty segments and odd characters.

    Accepts ``/hd0a/SYS/HOME/trim``, ``HOME/trim``, ``$home/trim``, ``$home``.
    Returns it without a trailing slash.
    """
    if not remote_dir or remote_dir != remote_dir.strip():
        raise UnsafePathError(f"remote directory {remote_dir!r} is empty or has spaces")
    absolute = remote_dir.startswith("/")
    body = remote_dir[1:] if absolute else remote_dir
    body = body.rstrip("/")
    segments = body.split("/") if body else []
    for index, segment in enumerate(segments):
        if index == 0 and not absolute and _DIR_ROOT.match(segment):
            continue
        if segment in ("", ".", "..") or not _DIR_SEGMENT.match(segment):
            raise UnsafePathError(f"remote directory {remote_dir!r} has a bad segment {segment!r}")
    return ("/" if absolute else "") + "/".join(segments)


def join(remote_dir: str, file_name: str) -> str:
    """``remote_dir`` + ``/`` + ``file_name``; the name must be one plain segment."""
    if "/" in file_name or "\\" in file_name or file_name in ("", ".", ".."):
        raise UnsafePathError(f"file name {file_name!r} is not a single plain name")
    if not _DIR_SEGMENT.match(file_name):
        raise UnsafePathError(f"file name {file_name!r} has characters a controller may not take")
    remote_dir = check_remote_dir(remote_dir)
    return (
        f"{remote_dir}/{file_name}" if remote_dir not in ("", "/") else f"{remote_dir}{file_name}"
    )


def module_paths(
    remote_dir: str, module_name: str, max_length: int = DEFAULT_MAX_IDENTIFIER_LENGTH
) -> tuple[str, str]:
    """(final path, temporary path) of a module upload inside ``remote_dir``."""
    check_rapid_identifier(module_name, max_length=max_length)
    return (
        join(remote_dir, module_name + MODULE_EXTENSION),
        join(remote_dir, module_name + TEMP_EXTENSION),
    )

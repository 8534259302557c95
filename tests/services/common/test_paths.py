"""Remote paths built from job data cannot escape the configured directory; names that are
not RAPID identifiers never reach a controller."""

from __future__ import annotations

import pytest

from services.common import paths
from services.common.paths import UnsafePathError


@pytest.mark.parametrize(
    "name",
    ["..", "../JOB1", "JOB/1", "JOB\\1", "/etc/passwd", "JOB 1", "1JOB", "_JOB", "JOB-1",
     "JOB1\n", "JOB1\x00", "Jöb1", "JOB1;", "", "MODULE", "proc", "A" * 33, "$home"],
)  # fmt: skip
def test_bad_module_names_are_refused(name: str) -> None:
    with pytest.raises(UnsafePathError):
        paths.module_paths("$home/trim", name)


@pytest.mark.parametrize(
    "remote_dir",
    ["", " /trim", "/trim/../..", "$home/../x", "a//b", "./x", "x/./y", "$home/tr im",
     "$home/trim\n", "C:\\trim", "$1home", "/trim/$home", "~/trim"],
)  # fmt: skip
def test_bad_remote_dirs_are_refused(remote_dir: str) -> None:
    with pytest.raises(UnsafePathError):
        paths.check_remote_dir(remote_dir)


def test_good_paths_stay_inside_the_directory() -> None:
    assert paths.module_paths("$home/trim", "J0A1B2") == (
        "$home/trim/J0A1B2.mod",
        "$home/trim/J0A1B2.tmp",
    )
    assert paths.module_paths("/hd0a/SYS_1/HOME/trim/", "T1")[0] == "/hd0a/SYS_1/HOME/trim/T1.mod"
    assert paths.module_paths("$home", "T1")[0] == "$home/T1.mod"
    assert paths.module_paths("/", "T1")[0] == "/T1.mod"
    assert paths.check_remote_dir("HOME/trim") == "HOME/trim"
    assert paths.check_rapid_identifier("A" * 32) == "A" * 32
    assert paths.check_rapid_identifier("A" * 40, max_length=40) == "A" * 40


def test_file_names_must_be_one_plain_segment() -> None:
    for name in ("a/b", "..", "a b", "a\\b", ""):
        with pytest.raises(UnsafePathError):
            paths.join("$home/trim", name)


def test_module_name_is_read_from_the_text() -> None:
    assert paths.module_name_of("! header\nMODULE JOB7\nENDMODULE\n") == "JOB7"
    with pytest.raises(UnsafePathError, match="no MODULE"):
        paths.module_name_of("PROC main()\nENDPROC\n")

"""The mocked controller's state, shared by its FTP, SFTP and RWS servers.

One ``MockController`` is one robot controller: a HOME directory on disk (what FTP, SFTP and the
RWS file service see), RAPID tasks with their loaded modules, execution state, mastership, and
the scriptable faults.
"""

from __future__ import annotations

import functools
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path

# RWS error codes. Only MASTERSHIP_REQUIRED has a source (DOC-rwretcode_main_page: setting RAPID
# data without mastership). The others are UNVERIFIED: mock values, kept apart from real ones by
# their round numbers, and configurable through ``MockController.codes``.
DEFAULT_CODES = {
    "mastership_required": -1073414146,
    "mastership_held": -1073400001,
    "file_missing": -1073400002,
    "module_exists": -1073400003,
    "syntax_error": -1073400004,
    "program_running": -1073400005,
    "disk_full": -1073400006,
    "bad_request": -1073400007,
    "ambiguous_name": -1073400008,
}

_MODULE_HEADER = re.compile(r"^\s*MODULE\s+([A-Za-z][A-Za-z0-9_]*)", re.MULTILINE)
# The checker returns routine names without their scope; LOCAL ones are found here.
_LOCAL_PROC = re.compile(r"^\s*LOCAL\s+PROC\s+([A-Za-z][A-Za-z0-9_]*)", re.MULTILINE | re.I)


@functools.lru_cache(maxsize=64)
def global_symbols(text: str) -> frozenset[str]:
    """Upper-cased names a module declares task-wide: its global routines and global CONST/VAR
    data. Two such names in one task are ambiguous (RAPID names are case-insensitive); PERS
    data is shared by name across modules, so it does not clash. Raises RapidSyntaxError."""
    from aligner_engine.rapid.checker import check_module

    checked = check_module(text)
    local = {name.upper() for name in _LOCAL_PROC.findall(text)}
    routines = {name.upper() for name in checked.routines} - local
    data = {
        d.name.upper()
        for d in checked.declarations
        if d.scope == "" and d.storage in ("CONST", "VAR")
    }
    return frozenset(routines | data)


class MockRejection(Exception):  # noqa: N818 (a refusal, not a bug)
    """A refusal the servers turn into their protocol's error answer."""

    def __init__(self, http_status: int, code: int, message: str) -> None:
        super().__init__(message)
        self.http_status = http_status
        self.code = code
        self.message = message


@dataclass
class Faults:
    """Scriptable faults. Counters apply to the next N events, then clear themselves."""

    refuse_connections: int = 0  # next N connections closed before the greeting
    drop_mid_upload: int = 0  # next N uploads: connection dropped after the first bytes
    corrupt_readback: int = 0  # next N file reads return altered bytes
    disk_full: bool = False  # every write fails with "no space"
    auth_failure: bool = False  # every login fails
    mastership_held_elsewhere: bool = False  # another client holds mastership
    slow_response_s: float = 0.0  # delay before every answer


@dataclass
class MockController:
    """One mocked controller. ``home`` is its HOME directory on disk."""

    home: Path
    username: str = "Default User"
    password: str = field(default="robotics", repr=False)
    tasks: tuple[str, ...] = ("T_ROB1",)
    # UNVERIFIED (no source for the "70 sessions" figure): a parameter, small by default so
    # tests can reach it.
    session_limit: int = 8
    codes: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_CODES))

    def __post_init__(self) -> None:
        self.home = Path(self.home).resolve()
        self.home.mkdir(parents=True, exist_ok=True)
        self.faults = Faults()
        self.lock = threading.RLock()
        self.execution_state = "stopped"
        self.controller_state = "motoron"
        self.operation_mode = "AUTO"
        self.mastership_holder: str | None = None
        self.rmmp_granted: set[str] = set()  # sessions the pendant user granted RMMP
        self.modules: dict[str, dict[str, str]] = {task: {} for task in self.tasks}
        self.system_modules: set[tuple[str, str]] = set()  # (task, name) listed as SysMod
        self.events: list[tuple[str, ...]] = []  # what clients did, for tests

    # --- faults -----------------------------------------------------------------------------
    def take(self, counter: str) -> bool:
        """Consume one occurrence of a counted fault; True if it fires now."""
        with self.lock:
            left = getattr(self.faults, counter)
            if left > 0:
                setattr(self.faults, counter, left - 1)
                return True
            return False

    def record(self, *event: str) -> None:
        with self.lock:
            self.events.append(event)

    def check_credentials(self, username: str, password: str) -> bool:
        if self.faults.auth_failure:
            return False
        return username == self.username and password == self.password

    # --- files --------------------------------------------------------------------------------
    def resolve(self, remote: str) -> Path:
        """A controller path (``$home/x``, ``/x``, ``x``) -> a path under ``home``."""
        parts = [p for p in remote.replace("\\", "/").split("/") if p not in ("", ".")]
        if parts and parts[0].lower() in ("$home", "~home", "home:"):
            parts = parts[1:]
        if any(p == ".." for p in parts):
            raise MockRejection(400, self.codes["bad_request"], f"path {remote!r} escapes HOME")
        return self.home.joinpath(*parts)

    # --- RAPID --------------------------------------------------------------------------------
    def request_mastership(self, client: str) -> None:
        with self.lock:
            if self.faults.mastership_held_elsewhere or self.mastership_holder not in (
                None,
                client,
            ):
                raise MockRejection(
                    403, self.codes["mastership_held"], "mastership is held by another client"
                )
            if self.operation_mode != "AUTO" and client not in self.rmmp_granted:
                # "In manual mode, mastership can be gained after getting RMMP" [DOC]; the
                # code for this refusal is UNVERIFIED (DOC lists 400/403).
                raise MockRejection(
                    403, self.codes["mastership_held"],
                    f"controller in {self.operation_mode}: RMMP needed for mastership",
                )  # fmt: skip
            self.mastership_holder = client
            self.record("mastership_request", client)

    def release_mastership(self, client: str) -> None:
        with self.lock:
            if self.mastership_holder == client:
                self.mastership_holder = None
            self.record("mastership_release", client)

    def release_client(self, client: str) -> None:
        """A session ended (logout): it loses mastership."""
        with self.lock:
            if self.mastership_holder == client:
                self.mastership_holder = None

    def load_module(self, client: str, module_path: str, task: str, replace: bool) -> str:
        """``loadmod``: mastership held, program stopped, file there, RAPID checker passes, no
        global name that another module of the task declares."""
        # The engine's RAPID checker; no stand-in: without it loadmod cannot work.
        from aligner_engine.rapid.checker import RapidSyntaxError

        with self.lock:
            self._require_program_access(client, task)
            path = self.resolve(module_path)
            if not path.is_file():
                raise MockRejection(
                    400, self.codes["file_missing"], f"module file {module_path} not found"
                )
            text = path.read_text(encoding="utf-8", errors="replace")
            try:
                symbols = global_symbols(text)  # runs the checker
            except RapidSyntaxError as exc:
                self.record("loadmod_rejected", task, module_path)
                raise MockRejection(
                    400, self.codes["syntax_error"], f"syntax error in {module_path}: {exc}"
                ) from exc
            match = _MODULE_HEADER.search(text)
            if match is None:
                raise MockRejection(400, self.codes["syntax_error"], "no MODULE header")
            name = match.group(1)
            if name in self.modules[task] and not replace:
                raise MockRejection(
                    400, self.codes["module_exists"], f"module {name} is already loaded"
                )
            self._refuse_ambiguous_names(task, name, symbols, module_path)
            self.modules[task][name] = text
            self.record("loadmod", task, module_path, name)
            return name

    def _require_program_access(self, client: str, task: str) -> None:
        """What loadmod and unloadmod both need: the task, mastership held, program stopped."""
        if task not in self.modules:
            raise MockRejection(404, self.codes["bad_request"], f"no task {task}")
        if self.mastership_holder != client:
            raise MockRejection(400, self.codes["mastership_required"], "Rapid Mastership Required")
        if self.execution_state == "running":
            raise MockRejection(400, self.codes["program_running"], "RAPID execution is running")

    def _refuse_ambiguous_names(
        self, task: str, name: str, new: frozenset[str], module_path: str
    ) -> None:
        """A global name of the new module already declared by another module of the task:
        the controller cannot link the task, so loadmod is refused [DOC 1.4: 400 + code; the
        code and message are UNVERIFIED]. The module it replaces (same name) does not count.
        new : the new module's global names."""
        for other, other_text in sorted(self.modules[task].items()):
            if other.upper() == name.upper():
                continue
            clash = sorted(new & global_symbols(other_text))
            if clash:
                self.record("loadmod_rejected", task, module_path)
                raise MockRejection(
                    400,
                    self.codes["ambiguous_name"],
                    f"ambiguous name {clash[0]} in {module_path}: already declared global in "
                    f"module {other} of task {task}",
                )

    def unload_module(self, client: str, module: str, task: str) -> None:
        """``unloadmod``: mastership held, program stopped, module loaded in the task."""
        with self.lock:
            self._require_program_access(client, task)
            if self.modules[task].pop(module, None) is None:
                raise MockRejection(
                    404, self.codes["file_missing"], f"no module {module} in task {task}"
                )
            self.system_modules.discard((task, module))
            self.record("unloadmod", task, module)

    def preload(self, task: str, text: str, system: bool = False) -> str:
        """Put a module into a task as a person or the system would (pendant, RobotStudio,
        system modules at start-up): checked, without mastership. Returns its name.

        system : list it as ``SysMod`` (a flag here: the project's checker does not accept the
            ``(SYSMODULE, ...)`` attribute list of real system modules yet)."""
        global_symbols(text)  # must pass the checker like anything the task holds
        match = _MODULE_HEADER.search(text)
        if match is None:
            raise ValueError("no MODULE header")
        name = match.group(1)
        with self.lock:
            self.modules[task][name] = text
            if system:
                self.system_modules.add((task, name))
        return name

    def module_type(self, task: str, name: str) -> str:
        return "SysMod" if (task, name) in self.system_modules else "ProgMod"

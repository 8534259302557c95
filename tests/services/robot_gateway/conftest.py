"""One rig per protocol: a mocked controller, its real server on loopback, a transport factory.

The contract suite is parametrised over ``rig`` so every test runs against FTP, SFTP, RWS 1.0
and RWS 2.0 alike.
"""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from sqlalchemy.orm import Session, sessionmaker

from mock_controller import MockController
from mock_controller.ftp_server import MockFtpServer
from mock_controller.rws_server import MockRwsServer
from mock_controller.sftp_server import MockSftpServer
from services.common import controllers
from services.robot_gateway.ftp import FtpTransport
from services.robot_gateway.rws1 import Rws1Transport
from services.robot_gateway.rws2 import Rws2Transport
from services.robot_gateway.sftp import SftpTransport, host_key_fingerprint
from services.robot_gateway.transport import ControllerTransport, Endpoint, TlsPolicy
from services.robot_gateway.uploader import RetryPolicy, UploadTarget

PROTOCOLS = ("ftp", "sftp", "rws1", "rws2")
# The contract suite also runs over explicit FTPS (the FTP transport with ``Endpoint.ftps``).
CONTRACT_PROTOCOLS = (*PROTOCOLS, "ftps")
USERNAME, PASSWORD = "Default User", "s3cret-robotics"

VALID_MODULE = """MODULE JOB42
  ! trim path of job 42 (test module)
  PROC main()
    TPWrite "trim";
  ENDPROC
ENDMODULE
"""
BROKEN_MODULE = """MODULE JOB42
  PROC main()
    TPWrite "trim";
ENDMODULE
"""


def job_module(name: str, routine: str = "main") -> str:
    """VALID_MODULE as module ``name`` with one routine (``PROC main()`` like every job's)."""
    return VALID_MODULE.replace("JOB42", name).replace("PROC main()", f"PROC {routine}()")


# No real waiting in tests; the delays asked for are recorded instead.
FAST_RETRY = RetryPolicy(max_attempts=4, base_delay_s=0.5, max_delay_s=4.0)


@dataclass
class Rig:
    protocol: str
    controller: MockController
    endpoint: Endpoint
    transport_class: type[ControllerTransport]
    remote_dir: str
    home_subdir: Path  # where remote_dir lands on the controller's disk
    server: object

    def connect(self) -> ControllerTransport:
        return self.transport_class(self.endpoint)

    def connector(self, **endpoint_changes: object) -> Callable[[], ControllerTransport]:
        endpoint = replace(self.endpoint, **endpoint_changes)  # type: ignore[arg-type]
        return lambda: self.transport_class(endpoint)

    def target(self, load: bool | None = None) -> UploadTarget:
        can_load = self.transport_class.can_load
        return UploadTarget(
            controller=f"mock-{self.protocol}",
            protocol=self.protocol,
            remote_dir=self.remote_dir,
            rapid_task="T_ROB1",
            load=can_load if load is None else load,
        )


def start_rig(protocol: str, home: Path) -> Rig:
    controller = MockController(home, username=USERNAME, password=PASSWORD)
    tls = TlsPolicy()
    server: MockFtpServer | MockSftpServer | MockRwsServer
    ftps = protocol == "ftps"
    if protocol == "ftp":
        server, cls, remote_dir = MockFtpServer(controller), FtpTransport, "/trim"
    elif ftps:
        server, cls, remote_dir = MockFtpServer(controller, tls=True), FtpTransport, "/trim"
        tls = TlsPolicy(fingerprint_sha256=server.fingerprint)
    elif protocol == "sftp":
        server, cls, remote_dir = MockSftpServer(controller), SftpTransport, "/trim"
        tls = TlsPolicy(fingerprint_sha256=host_key_fingerprint(server.host_key))
    elif protocol == "rws1":
        server, cls, remote_dir = MockRwsServer(controller, 1), Rws1Transport, "$home/trim"
    else:
        server, cls, remote_dir = MockRwsServer(controller, 2), Rws2Transport, "$home/trim"
        tls = TlsPolicy(fingerprint_sha256=server.fingerprint)
    server.start()
    endpoint = Endpoint(
        host=server.host,
        port=server.port,
        username=USERNAME,
        password=PASSWORD,
        connect_timeout_s=3.0,
        io_timeout_s=5.0,
        tls=tls,
        ftps=ftps,
    )
    return Rig(protocol, controller, endpoint, cls, remote_dir, controller.home / "trim", server)


@pytest.fixture(params=CONTRACT_PROTOCOLS)
def rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Rig]:
    started = start_rig(request.param, tmp_path / "controller")
    try:
        yield started
    finally:
        started.server.stop()  # type: ignore[attr-defined]


@pytest.fixture(params=("rws1", "rws2"))
def rws_rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Rig]:
    started = start_rig(request.param, tmp_path / "controller")
    try:
        yield started
    finally:
        started.server.stop()  # type: ignore[attr-defined]


@pytest.fixture(params=("ftp", "sftp", "ftps"))
def file_rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Rig]:
    """Protocols that move files but cannot load modules."""
    started = start_rig(request.param, tmp_path / "controller")
    try:
        yield started
    finally:
        started.server.stop()  # type: ignore[attr-defined]


@pytest.fixture
def closed_port() -> int:
    """A loopback port nobody listens on (bound, then closed)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# The default rules: credential variables named ALIGNER_ROBOT_*, no secrets files.
RULES = controllers.CredentialRules("ALIGNER_ROBOT_", Path("/nonexistent/robot-credentials"))


def add_gateway_controller(sessions: sessionmaker[Session], **fields: object) -> None:
    """A controller record as an admin registers it (validated like the API's)."""
    with sessions() as session:
        controllers.add_controller(session, controllers.ControllerSpec(**fields), RULES)  # type: ignore[arg-type]

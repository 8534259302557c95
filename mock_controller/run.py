"""Start the mocked controller's servers together (``aligner mock-controller``, benchmarks)."""

from __future__ import annotations

from dataclasses import dataclass, field

from mock_controller.state import MockController

PORT_OFFSETS = {"ftp": 0, "sftp": 1, "rws1": 2, "rws2": 3}


@dataclass
class RunningServers:
    controller: MockController
    servers: dict[str, object] = field(default_factory=dict)

    def port(self, protocol: str) -> int:
        return int(self.servers[protocol].port)  # type: ignore[attr-defined]

    def describe(self) -> list[str]:
        lines = []
        for protocol, server in self.servers.items():
            host, port = server.host, server.port  # type: ignore[attr-defined]
            extra = ""
            if protocol == "rws2":
                extra = f"  certificate SHA-256 {server.fingerprint}"  # type: ignore[attr-defined]
            elif protocol == "sftp":
                extra = f"  host key SHA-256 {server.fingerprint}"  # type: ignore[attr-defined]
            scheme = {"rws1": "http", "rws2": "https"}.get(protocol, protocol)
            lines.append(f"{protocol:<5} {scheme}://{host}:{port}{extra}")
        return lines

    def stop(self) -> None:
        for server in self.servers.values():
            server.stop()  # type: ignore[attr-defined]


def start_servers(
    controller: MockController, protocols: list[str], host: str = "127.0.0.1", base_port: int = 0
) -> RunningServers:
    from mock_controller.ftp_server import MockFtpServer
    from mock_controller.rws_server import MockRwsServer
    from mock_controller.sftp_server import MockSftpServer

    running = RunningServers(controller)
    for protocol in protocols:
        port = base_port + PORT_OFFSETS[protocol] if base_port else 0
        if protocol == "ftp":
            server: object = MockFtpServer(controller, host, port)
        elif protocol == "sftp":
            server = MockSftpServer(controller, host, port)
        else:
            server = MockRwsServer(controller, 1 if protocol == "rws1" else 2, host, port)
        running.servers[protocol] = server.start()  # type: ignore[attr-defined]
    return running

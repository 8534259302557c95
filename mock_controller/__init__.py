"""A mocked ABB controller: real FTP, SFTP, RWS 1.0 and RWS 2.0 servers over one shared state.

A package of its own, outside the production services, with its own optional dependencies
(``pip install -e '.[mock-controller]'``: pyftpdlib, pyOpenSSL); it imports nothing of the
services, so the gateway is tested against it as against a real controller. Only the
controller is mocked; the protocols are real servers on loopback. Behaviour follows
``../shared/docs/abb_controller_interface.md``; values the reference marks UNVERIFIED (error codes,
session limit) are parameters here, see ``docs/robot_gateway.md``.
"""

from mock_controller.state import Faults, MockController, MockRejection

__all__ = ["Faults", "MockController", "MockRejection"]

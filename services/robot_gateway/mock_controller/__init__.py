"""A mocked ABB controller: real FTP, SFTP, RWS 1.0 and RWS 2.0 servers over one shared state.

Only the controller is mocked; the protocols are real servers on loopback. Behaviour follows
``../shared/docs/abb_controller_interface.md``; values the reference marks UNVERIFIED (error codes,
session limit) are parameters here, see ``docs/robot_gateway.md``.
"""

from services.robot_gateway.mock_controller.state import Faults, MockController, MockRejection

__all__ = ["Faults", "MockController", "MockRejection"]

"""ABB RAPID: data types that render themselves, the module writer and a syntax checker.

Generation only; putting a module on a controller is the robot gateway's job.
"""

from aligner_engine.rapid.checker import CheckedModule, RapidSyntaxError, check_module
from aligner_engine.rapid.module import RapidFile, RapidLimits, write_modules

__all__ = [
    "CheckedModule",
    "RapidFile",
    "RapidLimits",
    "RapidSyntaxError",
    "check_module",
    "write_modules",
]

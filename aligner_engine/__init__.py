"""aligner_engine: the pure geometry library of the aligner CAM service.

Arrays and frozen dataclasses in and out; no database, broker, web framework or environment
variables. File I/O lives in :mod:`aligner_engine.io` only.
"""

__version__ = "0.1.0"

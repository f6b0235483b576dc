"""pyserial protocol handler for ``fault://INNER#SPEC`` URLs (see :mod:`.faults`).

pyserial finds it because :mod:`reflectlab.core.digitizer` adds its package
to ``serial.protocol_handler_packages``.
"""
from .faults import FaultSerial as Serial  # noqa: F401  (the name pyserial looks up)

"""Everything that touches CAN: the frame database, typed codecs, bus opening, bus-load arithmetic.

Both sides of the HIL (``virtual_robot`` and ``gateway``) depend on this package and never on
each other: the bus contract defined here is the only thing between them.
"""

from drivers.errors import (
    BusBudgetError,
    BusConfigError,
    CounterError,
    CrcError,
    FrameError,
    FrameLengthError,
    UnknownFrameError,
)

__all__ = [
    "BusBudgetError",
    "BusConfigError",
    "CounterError",
    "CrcError",
    "FrameError",
    "FrameLengthError",
    "UnknownFrameError",
]

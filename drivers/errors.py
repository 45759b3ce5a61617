"""Typed errors of the bus contract: decoding never raises anything but a ``FrameError``."""

from __future__ import annotations


class FrameError(ValueError):
    """A received frame that does not satisfy the bus contract."""

    def __init__(self, message: str, can_id: int | None = None) -> None:
        super().__init__(message)
        self.can_id = can_id


class UnknownFrameError(FrameError):
    """The CAN ID is not in the database (or not in the active layout)."""


class FrameLengthError(FrameError):
    """The data length differs from the database's length for that ID."""


class CrcError(FrameError):
    """The CRC-8 in byte 0 does not match the frame's ID and data."""


class CounterError(FrameError):
    """The alive counter repeated or jumped (only raised by strict counter checks)."""


class BusConfigError(ValueError):
    """A bus configuration that python-can or the bus contract cannot honour."""


class BusBudgetError(BusConfigError):
    """The frames of one cycle do not fit the bus at the configured rate and bitrates."""


class SignalRangeError(ValueError):
    """A value to encode is outside its signal's range (only with ``saturate=False``) or NaN."""

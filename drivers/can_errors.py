"""SocketCAN error frames: what a CAN controller reports about the bus (linux/can/error.h).

A controller that sees errors on the wire moves from error-active through error-warning and
error-passive to bus-off (ISO 11898-1 fault confinement, by its transmit and receive error
counters); SocketCAN reports each step as an error frame whose ID carries the error classes and
whose data byte 1 the controller state. python-can delivers them as ``Message(is_error_frame=True)``
with the classes in ``arbitration_id``; the kernel passes them whatever the ID filters are.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

# error classes (the ID of an error frame)
ERROR_CLASSES = {
    0x001: "tx_timeout", 0x002: "lost_arbitration", 0x004: "controller", 0x008: "protocol",
    0x010: "transceiver", 0x020: "no_ack", 0x040: "bus_off", 0x080: "bus_error", 0x100: "restarted",
    0x200: "error_counters",
}
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
# controller status (data[1] of a CAN_ERR_CRTL frame)
CRTL_RX_OVERFLOW, CRTL_TX_OVERFLOW = 0x01, 0x02
CRTL_RX_WARNING, CRTL_TX_WARNING = 0x04, 0x08
CRTL_RX_PASSIVE, CRTL_TX_PASSIVE = 0x10, 0x20
CRTL_ACTIVE = 0x40


class ControllerState(enum.Enum):
    ERROR_ACTIVE = "error_active"
    ERROR_WARNING = "error_warning"
    ERROR_PASSIVE = "error_passive"
    BUS_OFF = "bus_off"


@dataclass(frozen=True)
class ErrorFrame:
    classes: tuple[str, ...]  # names from ERROR_CLASSES, lowest bit first
    state: ControllerState | None  # the controller state the frame reports, None where it reports none
    rx_overflow: bool  # the controller's receive FIFO overflowed: frames were lost before the socket


def decode_error_frame(classes_id: int, data: bytes) -> ErrorFrame:
    """The error classes and controller state of one SocketCAN error frame."""
    classes = tuple(name for bit, name in ERROR_CLASSES.items() if classes_id & bit)
    ctrl = data[1] if len(data) > 1 and classes_id & CAN_ERR_CRTL else 0
    state: ControllerState | None = None
    if classes_id & CAN_ERR_BUSOFF:
        state = ControllerState.BUS_OFF
    elif ctrl & (CRTL_RX_PASSIVE | CRTL_TX_PASSIVE):
        state = ControllerState.ERROR_PASSIVE
    elif ctrl & (CRTL_RX_WARNING | CRTL_TX_WARNING):
        state = ControllerState.ERROR_WARNING
    elif ctrl & CRTL_ACTIVE or classes_id & CAN_ERR_RESTARTED:
        state = ControllerState.ERROR_ACTIVE
    return ErrorFrame(classes, state, bool(ctrl & CRTL_RX_OVERFLOW))

"""A small slcan (Lawicel CAN232/CANUSB ASCII) device behind a pseudo-terminal, for tests: it speaks
the documented protocol to python-can's real ``slcan`` interface, can be unplugged (the pty closes
and its path disappears, as /dev/ttyACM0 does) and plugged back in (a new pty behind the same path).

Protocol (what python-can uses): commands ``S0``..``S8`` (bitrate), ``O`` open, ``L`` listen-only,
``C`` close, ``V``/``v`` version, ``N`` serial number, ``F`` status, each answered by CR (BEL for
an error); ``tIIIL<data>`` / ``TIIIIIIIIL<data>`` (and FD ``d``/``b``) transmit a frame, answered by
``z``/``Z`` CR; the device sends received frames the same way (``tIIIL<data>`` CR).
"""

from __future__ import annotations

import os
import select
import threading
import tty
from pathlib import Path

import can


class SlcanDevice:
    def __init__(self, link: Path) -> None:
        self.link = Path(link)
        self.received: list[can.Message] = []  # frames the host transmitted while the channel was open
        self.commands: list[str] = []
        self.is_open = False
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self.plug_in()

    # ---- the device's life -------------------------------------------------------------------
    def plug_in(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._master, self._slave = master, slave
        if self.link.is_symlink() or self.link.exists():
            self.link.unlink()
        self.link.symlink_to(os.ttyname(slave))
        self.is_open = False
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="slcan-device", daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        """Gone at once, as a USB adapter pulled out: the host's reads fail, the path disappears."""
        self._running = False
        if self._thread is not None:
            self._thread.join(2)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        if self.link.is_symlink():
            self.link.unlink()

    # ---- frames to the host ------------------------------------------------------------------
    def inject(self, msg: can.Message) -> None:
        """A frame 'on the bus' that the device passes to the host (only while the channel is open)."""
        if not self.is_open or self._master is None:
            return
        if msg.is_extended_id:
            line = f"T{msg.arbitration_id:08X}{len(msg.data):d}{bytes(msg.data).hex().upper()}"
        else:
            line = f"t{msg.arbitration_id:03X}{len(msg.data):d}{bytes(msg.data).hex().upper()}"
        self._write(line)

    def _write(self, line: str) -> None:
        with self._lock:
            if self._master is not None:
                try:
                    os.write(self._master, line.encode() + b"\r")
                except OSError:
                    pass

    # ---- the host's commands -------------------------------------------------------------------
    def _serve(self) -> None:
        buf = b""
        while self._running:
            master = self._master
            if master is None:
                return
            try:
                ready, _, _ = select.select([master], [], [], 0.05)
                if not ready:
                    continue
                chunk = os.read(master, 4096)
            except OSError:  # the host closed its end (it re-opens later on a new device)
                continue
            buf += chunk
            while b"\r" in buf:
                line, buf = buf.split(b"\r", 1)
                self._command(line.decode(errors="replace"))

    def _command(self, line: str) -> None:
        if not line:
            return
        self.commands.append(line)
        c = line[0]
        if c in "tTdDbB":
            if not self.is_open:
                self._write("\a")
                return
            ext = c in "TDB"
            n_id = 8 if ext else 3
            cid = int(line[1:1 + n_id], 16)
            dlc = int(line[1 + n_id], 16)
            data = bytes.fromhex(line[2 + n_id:])
            self.received.append(can.Message(arbitration_id=cid, data=data, is_extended_id=ext,
                                             is_fd=c in "dDbB", dlc=dlc if c in "tT" else len(data)))
            self._write("Z" if ext else "z")
        elif c in "OL":
            self.is_open = True
            self._write("")
        elif c == "C":
            self.is_open = False
            self._write("")
        elif c == "V":
            self._write("V1013")
        elif c == "v":
            self._write("vSTM32")
        elif c == "N":
            self._write("NA123")
        elif c == "F":
            self._write("F00")
        elif c in "SsZM":
            self._write("")
        else:
            self._write("\a")

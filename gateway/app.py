"""The one place a gateway is wired: its bus, the MCAP log, Zenoh and Foxglove around the cycle.

Every entry point (``elastic-hil gateway``, the in-process run of ``elastic-hil run`` and the
tests through it) builds its gateway here; behaviour lives in ``gateway.runtime``, the sinks in
``gateway.sinks``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can

from drivers.frames import DEFAULT_DBC
from drivers.codec import FrameDatabase
from gateway.config import GatewayConfig
from gateway.runtime.gateway import Gateway, gateway_metadata
from gateway.sinks.foxglove_bridge import FoxgloveBridge, FoxgloveSettings
from gateway.sinks.base import fan_out
from gateway.sinks.mcap_client import run_files
from gateway.sinks.mcap_client import McapLog


@dataclass(frozen=True)
class SinkSettings:
    """Which sinks a gateway gets. ``mcap_path`` None: no log; ``foxglove``: the live server's
    settings (with a log, the Foxglove topics are recorded whether or not it serves them)."""

    mcap_path: Path | None = None
    mcap_flush_s: float = 0.5
    extra_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    zenoh: bool = True
    foxglove: FoxgloveSettings | None = None


@dataclass
class GatewayApp:
    """A gateway with its sinks; ``close`` ends the sinks in the order that loses nothing."""

    gateway: Gateway
    mcap: McapLog | None
    foxglove: FoxgloveBridge | None
    zenoh: Any | None  # gateway.sinks.zenoh_sink.GatewayZenoh (imported only where Zenoh is on)

    def truth(self, rec: dict[str, Any], t_ns: int) -> None:
        """A ground-truth record (the robot's Zenoh stream, or the in-process stand-in) into the sinks."""
        if self.mcap is not None:
            self.mcap.log("/truth", t_ns, rec)
        if self.foxglove is not None:
            self.foxglove.truth(rec)

    def close(self) -> None:
        if self.zenoh is not None:
            self.zenoh.close()
        if self.foxglove is not None:
            self.foxglove.close()  # before the log: its last records go into the file
        if self.mcap is not None:
            self.mcap.close()


def open_sinks(cfg: GatewayConfig, sinks: SinkSettings, lossless: bool) -> tuple[McapLog | None, FoxgloveBridge | None]:
    """The MCAP log (with the run's configuration files attached) and the Foxglove bridge."""
    mcap = None
    if sinks.mcap_path is not None:
        mcap = McapLog(sinks.mcap_path, sinks.mcap_flush_s, metadata={**gateway_metadata(cfg), **sinks.extra_metadata},
                       lossless=lossless, attachments=run_files(cfg.path, cfg.nominal, DEFAULT_DBC))
    fox = None
    if mcap is not None or (sinks.foxglove is not None and sinks.foxglove.live):
        try:
            fox = FoxgloveBridge(cfg.nominal, cfg.bus.cycle_hz, sinks.foxglove or FoxgloveSettings(), mcap)
        except BaseException:
            if mcap is not None:
                mcap.close()
            raise
    return mcap, fox


def build_gateway(cfg: GatewayConfig, bus: can.BusABC, db: FrameDatabase, sinks: SinkSettings, *,
                  lockstep: bool = False, listen_only: bool = False,
                  reopen_bus: Callable[[], can.BusABC] | None = None) -> GatewayApp:
    """The gateway on ``bus`` with the sinks ``sinks`` asks for (Zenoh only where the config enables it)."""
    mcap, fox = open_sinks(cfg, sinks, lossless=lockstep)
    app = GatewayApp(None, mcap, fox, None)  # type: ignore[arg-type]  # the gateway comes last
    try:
        if sinks.zenoh and cfg.zenoh.enabled:
            from gateway.sinks.zenoh_sink import GatewayZenoh
            app.zenoh = GatewayZenoh(cfg.zenoh, cfg.nominal.name, cfg.nominal.n)
        publish = fan_out(app.zenoh.publish if app.zenoh else None, fox.publish if fox else None)
        app.gateway = Gateway(cfg, bus, db, mcap, publish, lockstep=lockstep, listen_only=listen_only,
                              reopen_bus=reopen_bus)
        if app.zenoh is not None:
            app.zenoh.attach(app.gateway, mcap, fox.truth if fox else None)
    except BaseException:
        app.close()
        raise
    return app

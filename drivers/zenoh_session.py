"""Zenoh sessions as this project opens them, and a publisher that never blocks the control path.

Every session: peer mode, multicast scouting off, gossip off, explicit ``tcp/127.0.0.1:<port>``
endpoints (or whatever the config names). A multi-machine set-up uses a router
(``configs/zenoh-router.json5``) and ``connect`` endpoints pointing at it.
"""

from __future__ import annotations

import json
import queue
import threading
from dataclasses import dataclass, field
from typing import Any, Mapping

from drivers.config import ConfigError, check_keys

ZENOH_KEYS = frozenset({"enabled", "prefix", "mode", "listen", "connect", "queue_size"})


@dataclass(frozen=True)
class ZenohSettings:
    enabled: bool = True
    prefix: str = "elastic-hil"
    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    queue_size: int = 4096


def zenoh_settings_from_mapping(block: Mapping[str, Any] | None, where: str = "zenoh") -> ZenohSettings:
    block = dict(block or {})
    check_keys(block, ZENOH_KEYS, where)
    d = ZenohSettings()
    mode = block.get("mode", d.mode)
    if mode not in ("peer", "client"):
        raise ConfigError(f"{where}.mode: expected 'peer' or 'client', got {mode!r}")
    eps = {}
    for key in ("listen", "connect"):
        v = block.get(key, [])
        if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
            raise ConfigError(f"{where}.{key}: expected a list of endpoints like 'tcp/127.0.0.1:7447'")
        eps[key] = tuple(v)
    return ZenohSettings(bool(block.get("enabled", d.enabled)), str(block.get("prefix", d.prefix)), mode,
                         eps["listen"], eps["connect"], int(block.get("queue_size", d.queue_size)))


def zenoh_config(settings: ZenohSettings):  # -> zenoh.Config
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(settings.mode))
    c.insert_json5("scouting/multicast/enabled", "false")  # never scout by multicast (it leaves eth0)
    c.insert_json5("scouting/gossip/enabled", "false")
    try:  # no POSIX shared memory: not every host has /dev/shm (the QEMU guest has not), and JSON is small
        c.insert_json5("transport/shared_memory/enabled", "false")
    except Exception:  # a zenoh build without the shared-memory feature has no such key
        pass
    c.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    return c


def open_session(settings: ZenohSettings):
    import zenoh

    try:
        return zenoh.open(zenoh_config(settings))
    except Exception as exc:  # zenoh raises its own ZError
        raise ConfigError(f"zenoh: cannot open a session (listen={list(settings.listen)}, "
                          f"connect={list(settings.connect)}): {exc}") from None


@dataclass
class SinkStats:
    published: int = 0
    dropped: int = 0  # queue full: the oldest data is dropped, the cycle never waits
    errors: int = 0
    last_error: str = ""


class NonBlockingPublisher:
    """Puts (key, payload) on a bounded queue; a worker thread publishes. ``put`` never blocks."""

    def __init__(self, session: Any, queue_size: int = 4096) -> None:
        self.session = session
        self.stats = SinkStats()
        self._q: queue.Queue[tuple[str, Any] | None] = queue.Queue(maxsize=queue_size)
        self._pubs: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._run, name="zenoh-publisher", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: Any) -> None:
        """Queue bytes, or any JSON-able object (numpy arrays allowed): serialized in the worker."""
        try:
            self._q.put_nowait((key, payload))
        except queue.Full:
            try:
                self._q.get_nowait()
                self.stats.dropped += 1
            except queue.Empty:
                pass
            try:
                self._q.put_nowait((key, payload))
            except queue.Full:
                self.stats.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            key, payload = item
            try:
                if not isinstance(payload, (bytes, bytearray)):
                    payload = json.dumps(payload, default=_jsonable).encode()
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = self.session.declare_publisher(key)
                pub.put(payload)
                self.stats.published += 1
            except Exception as exc:  # a failing sink is reported, never fatal
                self.stats.errors += 1
                self.stats.last_error = str(exc)

    def close(self, timeout_s: float = 2.0) -> None:
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)


def _jsonable(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(type(obj).__name__)

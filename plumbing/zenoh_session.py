"""Zenoh sessions as this project opens them, and a publisher that never blocks the control path.

Every session: peer mode, multicast scouting off, gossip off, explicit ``tcp/127.0.0.1:<port>``
endpoints (or whatever the config names). A multi-machine set-up uses a router
(``configs/zenoh-router.json5``) and ``connect`` endpoints pointing at it.

Who may command is Zenoh's own business, configured in the same block and passed to Zenoh as they
are (its schema, checked by Zenoh when the config is loaded): ``access_control`` (Zenoh's ACL:
rules, subjects, policies), ``auth`` (``transport/auth``: ``usrpwd`` user/password, a
``dictionary_file`` on the listening side) and ``tls`` (``transport/link/tls``: certificates, mTLS)
for ``tls/`` endpoints. Nothing here is home-made crypto.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

from plumbing.validation import ConfigError, as_block, check_keys, get_bool, get_int, get_str
from plumbing.jsonenc import dumps
from plumbing.sink_worker import SinkWorker

ZENOH_KEYS = frozenset({"enabled", "prefix", "mode", "listen", "connect", "queue_size", "access_control", "auth",
                        "tls"})
# the project's key -> where Zenoh's own config has it (the value goes in unchanged)
ZENOH_PASSTHROUGH = {"access_control": "access_control", "auth": "transport/auth", "tls": "transport/link/tls"}


@dataclass(frozen=True)
class ZenohSettings:
    enabled: bool = True
    prefix: str = "elastic-hil"
    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    queue_size: int = 4096
    # Zenoh's own config sections, as Zenoh documents them (None: Zenoh's default, i.e. off)
    access_control: dict[str, Any] | None = field(default=None, compare=False)
    auth: dict[str, Any] | None = field(default=None, compare=False, repr=False)  # holds a password
    tls: dict[str, Any] | None = field(default=None, compare=False)


def zenoh_settings_from_mapping(block: Mapping[str, Any] | None, where: str = "zenoh") -> ZenohSettings:
    block = as_block(block, where)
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
    sections = {}
    for key in ZENOH_PASSTHROUGH:
        v = block.get(key)
        if v is not None and not isinstance(v, dict):
            raise ConfigError(f"{where}.{key}: expected a mapping in Zenoh's own schema, got {v!r}")
        sections[key] = v
    settings = ZenohSettings(get_bool(block, "enabled", where, d.enabled), get_str(block, "prefix", where, d.prefix),
                             mode, eps["listen"], eps["connect"],
                             get_int(block, "queue_size", where, d.queue_size, minimum=1, maximum=1 << 24),
                             **sections)
    if settings.enabled and any(sections.values()):
        zenoh_config(settings, where)  # Zenoh checks its sections now, not when the session opens
    return settings


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's own message out of its error (``Json5Err(Message { msg: "...", ...})``), or the error."""
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', str(exc))
    return m.group(1).replace('\\"', '"') if m else str(exc)


def zenoh_config(settings: ZenohSettings, where: str = "zenoh"):  # -> zenoh.Config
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
    for key, path in ZENOH_PASSTHROUGH.items():
        section = getattr(settings, key)
        if section is None:
            continue
        try:
            c.insert_json5(path, json.dumps(section))
        except Exception as exc:  # zenoh.ZError: an unknown field or a wrong value in Zenoh's schema
            raise ConfigError(f"{where}.{key}: {_zenoh_reason(exc)}") from None
    return c


def open_session(settings: ZenohSettings, max_message_bytes: int | None = None):
    """``max_message_bytes``: the largest message this session accepts (Zenoh's rx max_message_size)."""
    import zenoh

    try:
        config = zenoh_config(settings)
        if max_message_bytes is not None:
            config.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
        return zenoh.open(config)
    except Exception as exc:  # zenoh raises its own ZError
        raise ConfigError(f"zenoh: cannot open a session (listen={list(settings.listen)}, "
                          f"connect={list(settings.connect)}): {exc}") from None


@dataclass
class SinkStats:
    published: int = 0
    dropped: int = 0  # hand-offs (a cycle's four samples are one): the oldest is dropped, the cycle never waits
    errors: int = 0
    last_error: str = ""


class NonBlockingPublisher:
    """Hands (key, payload) to a worker thread that serializes and publishes; ``put`` never blocks,
    and a full hand-off drops the oldest sample (a live stream wants the latest)."""

    def __init__(self, session: Any, queue_size: int = 4096, poll_s: float = 0.001) -> None:
        self.session = session
        self._pubs: dict[str, Any] = {}
        self.published = 0  # samples put (a hand-off of put_expanded is several)
        self._worker = SinkWorker(self._publish, "zenoh-publisher", queue_size, poll_s, drop_oldest=True)

    @property
    def stats(self) -> SinkStats:
        w = self._worker
        return SinkStats(self.published, w.dropped, w.errors, w.last_error)

    def put(self, key: str, payload: Any) -> None:
        """Hand over bytes, or any JSON-able object (numpy arrays allowed): serialized in the worker."""
        self._worker.put((key, payload))

    def put_expanded(self, expand: Callable[[Any], Iterable[tuple[str, Any]]], obj: Any) -> None:
        """Hand over ``obj`` whole; the worker publishes each (key, payload) of ``expand(obj)``: the
        cycle thread hands one item where there are several samples (gateway.sinks.records)."""
        self._worker.put((expand, obj))

    def _publish(self, item: tuple[Any, Any]) -> None:
        key, payload = item
        if callable(key):
            for k, p in self._worker.paced(key(payload)):
                self._publish((k, p))
            return
        if not isinstance(payload, (bytes, bytearray)):
            payload = dumps(payload)
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
        pub.put(payload)
        self.published += 1

    def close(self, timeout_s: float = 2.0) -> None:
        self._worker.close(timeout_s)



"""The one interface every sink of the gateway offers (python-can's ``Listener`` for the cycle's
records): ``publish(name, rec)`` for a named record (an event, the truth), ``publish_cycle(c)`` for
one cycle's record (the sink makes its dicts in its own thread, gateway.sinks.records), ``close()``.

The MCAP log, the Zenoh publisher and the Foxglove bridge implement it; any plain
``publish(name, rec)`` callable (a replay's collector, a test's) is served the four dicts of a
cycle through ``cycle_publisher``.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

from gateway.sinks.records import CycleRecord, cycle_records


class Sink(Protocol):
    def publish(self, name: str, rec: dict[str, Any]) -> None: ...

    def publish_cycle(self, cycle: CycleRecord) -> None: ...

    def close(self) -> None: ...


def cycle_publisher(publish: Callable[[str, Any], None]) -> Callable[[CycleRecord], None]:
    """How to hand ``publish`` one cycle: its sink's own ``publish_cycle`` (the dicts are made in the
    sink's thread), else the four dicts made here and published one by one."""
    own = getattr(publish, "publish_cycle", None)
    if own is None:
        own = getattr(getattr(publish, "__self__", None), "publish_cycle", None)
    if own is not None:
        return own

    def expand(c: CycleRecord) -> None:
        for name, rec in cycle_records(c):
            publish(name, rec)
    return expand


def fan_out(*publishers: Callable[[str, Any], None] | None) -> Callable[[str, Any], None] | None:
    """One ``publish`` for the gateway that hands each record to every sink given."""
    sinks = [p for p in publishers if p is not None]
    if not sinks:
        return None
    if len(sinks) == 1:
        return sinks[0]

    def publish(name: str, rec: Any) -> None:
        for p in sinks:
            p(name, rec)
    cycle_sinks = [cycle_publisher(p) for p in sinks]

    def publish_cycle(cycle: CycleRecord) -> None:  # gateway.sinks.records: each sink makes its dicts itself
        for p in cycle_sinks:
            p(cycle)
    publish.publish_cycle = publish_cycle  # type: ignore[attr-defined]
    return publish

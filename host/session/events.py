"""The session's events (clutch engaged, operator frozen, feedback lost, ...): one log, told to
whoever listens (the recording, a caller's callback)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["EventLog", "EventSink"]

#: called with (session time [s], kind, details)
EventSink = Callable[[float, str, dict[str, Any]], None]


class EventLog:
    """Events in the order they happened, each passed on to the sinks at once."""

    def __init__(self, *sinks: EventSink | None) -> None:
        self.events: list[tuple[float, str, dict[str, Any]]] = []
        self._sinks = [s for s in sinks if s is not None]

    def add_sink(self, sink: EventSink) -> None:
        self._sinks.append(sink)

    def __call__(self, t: float, kind: str, **info: object) -> None:
        self.events.append((t, kind, info))
        for sink in self._sinks:
            sink(t, kind, info)

    def as_list(self, limit: int = 200) -> list[dict[str, Any]]:
        """The first ``limit`` events as JSON-ready dicts (the summary's ``events``)."""
        return [{"t": round(t, 4), "kind": k, **i} for t, k, i in self.events[:limit]]

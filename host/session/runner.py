"""One recorded session, as ``run``, ``demo`` and experiment (iv) run it.

:func:`run_recorded` records the session into an MCAP file encoded and written in a child
process (``host.recording.process``), with the team and the object on Foxglove's ``/tf`` and
``/scene`` (``host.recording.foxglove_scene``) and, if asked, the live view tapping the same
stream (``host.session.live_view``) and a ``tap`` (``--ros2``) beside it; Ctrl-C asks the
session to stop (it then closes the recording as usual); a ``during`` hook runs on a thread
meanwhile (fault injection in tests).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from host.bridge.client import ThimbleClient
from host.operators.base import OperatorSource
from host.recording.foxglove_scene import SceneRecorder
from host.recording.process import RecorderProcess
from host.recording.recorder import RecordingError
from host.session.config import SessionConfig
from host.session.live_view import LiveView, LiveViewRecorder
from host.session.loop import Progress, TeleopSession
from host.team.interface import RobotTeam

__all__ = ["SessionHooks", "run_recorded", "recording_failure"]


@dataclass(frozen=True)
class SessionHooks:
    """What a caller may add to a recorded session."""

    progress: Callable[[Progress], None] | None = None  # the live progress line
    view_factory: Callable[[RobotTeam], LiveView | None] | None = None  # --view
    during: Callable[[TeleopSession], None] | None = None  # on a thread while it runs
    sigint_stops: bool = False  # Ctrl-C asks the session to stop (the CLI)
    #: wraps the recorder (or None) to tap what is recorded (``--ros2``: host.ros2.tap); its
    #: ``close_tap()``, when it has one, runs after the session, into ``summary["ros2"]``
    tap: Callable[[Any, RobotTeam], Any] | None = None
    metadata: Mapping[str, Any] = field(default_factory=dict)  # the recording's metadata


@contextlib.contextmanager
def _sigint_stops(session: TeleopSession) -> Iterator[None]:
    old = signal.signal(signal.SIGINT, lambda *_: session.request_stop())
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def _recording_errors(summary: dict[str, Any]) -> Iterator[None]:
    """A recording that fails when it closes (messages dropped, the recorder process gone)
    does not undo the session: the error goes into the summary (``recording.error``,
    ``recording.complete``), which the commands report as a failure."""
    try:
        yield
    except RecordingError as exc:
        if not summary:  # the session never ran: nothing to report but the error
            raise
        rec = summary.setdefault("recording", {})
        rec["error"] = str(exc)
        rec["complete"] = False
    else:
        if "recording" in summary:
            summary["recording"].setdefault("complete",
                                            not summary["recording"].get("dropped_total"))


def recording_failure(summary: dict[str, Any]) -> str | None:
    """One sentence when the session's recording lost data or failed (None: it is whole)."""
    rec = summary.get("recording")
    if not isinstance(rec, dict) or rec.get("complete", True):
        return None
    n = rec.get("dropped_total") or 0
    why = rec.get("error") or ""
    return (f"the recording is incomplete: {n} message(s) dropped in the hand-over to the "
            f"recorder {rec.get('dropped') or {}}" + (f"; {why}" if why else ""))


def run_recorded(team: RobotTeam, operator: OperatorSource,
                 clients: Mapping[str, ThimbleClient], cfg: SessionConfig,
                 record: Path | None, hooks: SessionHooks | None = None) -> dict[str, Any]:
    """Run one session (recorded into ``record`` unless None); returns its summary."""
    hooks = hooks or SessionHooks()
    view = None
    tap = None
    summary: dict[str, Any] = {}
    rec_cm: contextlib.AbstractContextManager[Any] = (
        RecorderProcess(record, metadata=dict(hooks.metadata)) if record is not None
        else contextlib.nullcontext())
    try:
        with _recording_errors(summary), rec_cm as rec:
            if rec is not None:  # + the team and object on Foxglove's /tf and /scene
                rec = SceneRecorder(rec, team)
            if hooks.tap is not None:  # --ros2: a node in its own process, fed from here
                rec = tap = hooks.tap(rec, team)
            view = hooks.view_factory(team) if hooks.view_factory is not None else None
            if view is not None:  # --view: the live view taps what the session records
                rec = LiveViewRecorder(rec, view)
            sess = TeleopSession(team, operator, clients, cfg, recorder=rec,
                                 progress=hooks.progress)
            stops = _sigint_stops(sess) if hooks.sigint_stops else contextlib.nullcontext()
            with stops:
                th = None
                if hooks.during is not None:
                    th = threading.Thread(target=hooks.during, args=(sess,), daemon=True)
                    th.start()
                summary.update(sess.run())
                if th is not None:
                    th.join(5.0)
        return summary
    finally:
        if view is not None:
            view.close()
        close_tap = getattr(tap, "close_tap", None)
        if close_tap is not None:
            summary["ros2"] = close_tap()

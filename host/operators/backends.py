"""The operator sources a session can read: a table of back ends, each with its config.

A source is named on the command line by a spec, ``NAME`` or ``NAME:ARGUMENT``
(``scripted``, ``keyboard``, ``replay:PATH``, ``qualisys:HOST[:PORT]``, ``zenoh``,
``ros2:NAMESPACE``).
:func:`parse_operator` turns a spec into the back end's config dataclass, checking what can be
checked before anything starts (the file is an MCAP recording, the port is a port), and
:func:`open_operator` builds the source from a config. A back end's module is imported only
when it is used (qtm-rt, Zenoh and the terminal are not needed by the others), as python-can
does with its interfaces.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from host.operators.base import OperatorConfigError, OperatorSource
from host.recording.recorder import MCAP_MAGIC

__all__ = ["OperatorBackend", "OPERATORS", "OPERATOR_SPECS", "OperatorContext",
           "ScriptedSpec", "KeyboardSpec", "ReplaySpec", "QualisysSpec", "ZenohSpec", "Ros2Spec",
           "parse_operator", "open_operator"]

@dataclass(frozen=True)
class OperatorContext:
    """What a source may need from the command that opens it."""

    seed: int = 0  # the scripted operator's tremor seed
    zenoh_session: Any = None  # an open zenoh.Session (the ``zenoh`` source subscribes on it)
    prefix: str = "pt"  # Zenoh key prefix
    fingertip_names: tuple[str, ...] = ("thumb", "index")  # the thimbles' fingertips


@dataclass(frozen=True)
class ScriptedSpec:
    """The scripted pick and place (host.operators.scripted), stepped on the session clock,
    with the gains of a person adapted to the device (``PICK_AND_PLACE_GAINS``)."""

    overrides: dict[str, Any] = field(default_factory=dict)  # ScriptedParams fields


@dataclass(frozen=True)
class KeyboardSpec:
    """The keyboard operator (host.operators.keyboard) on this terminal."""


@dataclass(frozen=True)
class ReplaySpec:
    """The /operator channel of a recording (host.operators.replay)."""

    path: Path  # an MCAP recording of thimble-host

    def __post_init__(self) -> None:
        p = Path(self.path).expanduser()
        what = "replay:PATH with PATH an MCAP recording of thimble-host"
        if not p.exists():
            raise OperatorConfigError("replay:PATH", str(p), f"{what} that exists (no such "
                                      "file)")
        if p.is_dir():
            raise OperatorConfigError("replay:PATH", str(p), f"{what} (it is a folder)")
        with p.open("rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise OperatorConfigError("replay:PATH", str(p), f"{what} (this file is not "
                                          "MCAP)")


@dataclass(frozen=True)
class QualisysSpec:
    """Qualisys Track Manager (host.operators.qualisys) at ``host``:``port``."""

    host: str = "127.0.0.1"
    port: int | None = None  # None: the QTM default

    def __post_init__(self) -> None:
        if self.port is not None and not 1 <= self.port <= 65535:
            raise OperatorConfigError("qualisys:HOST:PORT", self.port,
                                      "qualisys:HOST[:PORT] with PORT 1..65535")


@dataclass(frozen=True)
class ZenohSpec:
    """Any tracker publishing on ``<prefix>/operator/fingertips`` (host.operators.zenoh_topic)."""


@dataclass(frozen=True)
class Ros2Spec:
    """Hand and finger poses on ROS 2 (host.ros2.operator): geometry_msgs/PoseStamped on
    ``<namespace>/<finger>/pose`` per fingertip and, if published, ``<namespace>/hand``."""

    namespace: str = "/operator"

    def __post_init__(self) -> None:
        body = self.namespace[1:] if self.namespace.startswith("/") else self.namespace
        if not body or body.endswith("/") or not all(
                tok and tok.isascii() and not tok[0].isdigit()
                and all(c.isalnum() or c == "_" for c in tok) for tok in body.split("/")):
            raise OperatorConfigError("ros2:NAMESPACE", self.namespace,
                                      "ros2:NAMESPACE with NAMESPACE a ROS 2 name such as "
                                      "/operator (tokens of letters, digits and _, none "
                                      "starting with a digit)")


@dataclass(frozen=True)
class OperatorBackend:
    """One kind of operator source: its spec's form, how to parse and open it."""

    form: str  # the spec as the help shows it
    summary: str
    spec: type  # its config dataclass
    parse: Callable[[str], Any]  # the spec's argument (after ``NAME:``) → its config
    module: str  # imported when the source is opened
    opener: str  # a function (config, OperatorContext) -> OperatorSource in ``module``


def _no_argument(name: str, cls: type) -> Callable[[str], Any]:
    def parse(arg: str) -> Any:
        if arg:
            raise OperatorConfigError("--operator", f"{name}:{arg}", f"{name} (no argument)")
        return cls()
    return parse


def _parse_qualisys(arg: str) -> QualisysSpec:
    host, _, port = arg.partition(":")
    if port and not port.isdigit():
        raise OperatorConfigError("qualisys:HOST:PORT", port,
                                  "qualisys:HOST[:PORT] with PORT 1..65535")
    return QualisysSpec(host=host or "127.0.0.1", port=int(port) if port else None)


OPERATORS: dict[str, OperatorBackend] = {
    "scripted": OperatorBackend(
        "scripted", "a scripted pick and place (tremor, force-regulated squeeze)",
        ScriptedSpec, _no_argument("scripted", ScriptedSpec), "host.operators.scripted",
        "open_scripted"),
    "keyboard": OperatorBackend(
        "keyboard", "drive the fingertips from this terminal",
        KeyboardSpec, _no_argument("keyboard", KeyboardSpec), "host.operators.keyboard",
        "open_keyboard"),
    "replay": OperatorBackend(
        "replay:PATH", "the operator channel of an MCAP recording",
        ReplaySpec, lambda arg: ReplaySpec(Path(arg)), "host.operators.replay", "open_replay"),
    "qualisys": OperatorBackend(
        "qualisys:HOST[:PORT]", "Qualisys Track Manager over qtm-rt",
        QualisysSpec, _parse_qualisys, "host.operators.qualisys", "open_qualisys"),
    "zenoh": OperatorBackend(
        "zenoh", "any tracker publishing on <prefix>/operator/fingertips",
        ZenohSpec, _no_argument("zenoh", ZenohSpec), "host.operators.zenoh_topic", "open_zenoh"),
    "ros2": OperatorBackend(
        "ros2[:NAMESPACE]", "PoseStamped fingertips on ROS 2 (NAMESPACE/<finger>/pose)",
        Ros2Spec, lambda arg: Ros2Spec(arg or "/operator"), "host.ros2.operator", "open_ros2"),
}

#: the specs, as the help and the errors list them
OPERATOR_SPECS = ", ".join(b.form for b in OPERATORS.values())


def parse_operator(spec: str) -> Any:
    """The config of the back end ``spec`` names; OperatorConfigError names what is allowed."""
    name, _, arg = spec.partition(":")
    backend = OPERATORS.get(name)
    if backend is None or (not arg and backend.form.endswith(("PATH", "PATH]"))):
        raise OperatorConfigError("--operator", spec, OPERATOR_SPECS)
    return backend.parse(arg)


def open_operator(config: Any, ctx: OperatorContext | None = None) -> OperatorSource:
    """The source of a parsed ``config`` (a ``*Spec`` of this module); only its back end's
    module is imported."""
    for backend in OPERATORS.values():
        if type(config) is backend.spec:
            opener = getattr(importlib.import_module(backend.module), backend.opener)
            source: OperatorSource = opener(config, ctx or OperatorContext())
            return source
    raise OperatorConfigError("operator config", type(config).__name__,
                              "one of " + ", ".join(b.spec.__name__ for b in OPERATORS.values()))

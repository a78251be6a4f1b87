"""The robot teams a session can drive: a table of back ends, each with its config dataclass.

Today there is one, ``mujoco`` (the simulated LWR 4+ team, ``sim.team.backend``); a lab's real
team registers here with its own config and an opener that returns a
``host.team.interface.RobotTeam``. A back end's module is imported only when it is used (MuJoCo
takes a while to import, and a real team's driver may not exist on every machine), as the
device's hardware back ends and python-can's interfaces do.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from pi_thimble.errors import ConfigError

from host.team.interface import RobotTeam

__all__ = ["TeamBackend", "TEAMS", "team_config", "open_team"]


@dataclass(frozen=True)
class TeamBackend:
    """One kind of robot team: where its config and opener live."""

    summary: str
    module: str  # imported when the back end is used
    config: str  # its config dataclass in ``module``
    opener: str  # a function (config) -> RobotTeam in ``module``
    #: the config's constructor for a pick-and-place session of N robots (a classmethod name)
    pick_and_place: str | None = None


TEAMS: dict[str, TeamBackend] = {
    "mujoco": TeamBackend("N simulated KUKA LWR 4+ arms around one object, in MuJoCo",
                          "sim.team.backend", "MujocoTeamConfig", "open_team",
                          "pick_and_place"),
}


def _backend(name: str) -> TeamBackend:
    try:
        return TEAMS[name]
    except KeyError:
        raise ConfigError("--team", name, " or ".join(TEAMS)) from None


def team_config(name: str, n_robots: int, **fields: object) -> object:
    """The config of back end ``name`` for a pick-and-place session of ``n_robots`` (its
    ``pick_and_place`` constructor, with ``fields`` such as ``seed`` and ``noise``)."""
    b = _backend(name)
    cls = getattr(importlib.import_module(b.module), b.config)
    if b.pick_and_place is None:
        return cls(n_robots=n_robots, **fields)
    return getattr(cls, b.pick_and_place)(n_robots, **fields)


def open_team(name: str, config: object) -> RobotTeam:
    """The team of back end ``name`` from its ``config``."""
    b = _backend(name)
    team: RobotTeam = getattr(importlib.import_module(b.module), b.opener)(config)
    return team

"""host.session.thimble_services with a keys directory: emulated thimbles (real processes)
listen on tls/ with their ACL, and host_zenoh_config connects as pt-host."""

from __future__ import annotations

import time

import pytest
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Command, CommandMode, Mode, State

from host.session.thimble_services import (
    ServiceError,
    ThimbleServices,
    ThimbleSpec,
    host_zenoh_config,
)


def test_emulated_thimble_over_mutual_tls(pki, tmp_path) -> None:
    states: list[State] = []
    with ThimbleServices([ThimbleSpec("dev3", 3)], workdir=tmp_path, calibrate=False,
                         keys_dir=pki.root) as services:
        assert services.endpoints[0].startswith("tls/127.0.0.1:")
        link = ZenohLink(host_zenoh_config(services.endpoints, pki.root), prefix="pt",
                         role="host", device_id=3,
                         on_message=lambda m: states.append(m) if isinstance(m, State) else None)
        try:
            deadline = time.monotonic() + 30.0
            seq = 0
            while not any(s.mode == Mode.ACTIVE for s in states):
                assert services.alive("dev3"), services.log_text("dev3")
                assert time.monotonic() < deadline, services.log_text("dev3")
                seq += 1
                link.send(Command(device_id=3, seq=seq, t_host=time.monotonic(), alpha=0.0,
                                  beta=0.0, d=0.001, ttl=1.0, mode=CommandMode.POSE))
                time.sleep(0.01)
        finally:
            link.close()
        assert "BEGIN" not in services.log_text("dev3")


def test_missing_credentials_are_named(pki, tmp_path) -> None:
    with pytest.raises(ServiceError, match="keys issue index"):
        ThimbleServices([ThimbleSpec("index", 2)], workdir=tmp_path, keys_dir=pki.root)

"""The fleet network (issue 10): real routers on loopback, mutual TLS and access control by certificate CN."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.launch import Launcher
from services.eval.fleet import FleetNet


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetNet]:
    out = tmp_path_factory.mktemp("fleet")
    with Launcher(out / "logs") as procs:
        f = FleetNet(out, procs, ["r1", "r2"]).make()
        f.start_fleet_router()
        f.start_robot_router("r1")
        f.start_robot_router("r2")
        time.sleep(1.5)  # robot routers connect to the fleet router over TLS
        yield f


def _collect(session: zenoh.Session, key: str) -> tuple[list[tuple[str, bytes]], zenoh.Subscriber]:
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(key, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    return got, sub


def _put_repeatedly(session: zenoh.Session, key: str, payload: bytes, n: int = 10) -> None:
    for _ in range(n):
        session.put(key, payload)
        time.sleep(0.05)


def test_generated_configs_are_real_zenoh_configs(fleet: FleetNet) -> None:
    for name in ("fleet-router.json5", "r1-router.json5", "laptop-client.json5"):
        conf = zenoh.Config.from_file(str(fleet.out / name))
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(zenoh.Config.from_file(str(fleet.out / "fleet-router.json5")).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


def test_robot_put_under_its_own_prefix_crosses_the_fleet_but_under_another_is_dropped(fleet: FleetNet) -> None:
    r1, r2 = fleet.robot_session("r1"), fleet.robot_session("r2")
    try:
        got, sub = _collect(r2, "artrack/**")
        time.sleep(1.0)
        _put_repeatedly(r1, "artrack/r1/classifier/model", b"own")
        _put_repeatedly(r1, "artrack/r2/classifier/model", b"forged")
        time.sleep(1.0)
        keys_seen = {k for k, _ in got}
        assert "artrack/r1/classifier/model" in keys_seen, "a legitimate put did not cross the fleet"
        assert (b"forged" not in {p for _, p in got}), "a robot published under another robot's prefix"
        sub.undeclare()
    finally:
        r1.close()
        r2.close()


def test_laptop_reads_the_fleet_but_cannot_publish_a_model(fleet: FleetNet) -> None:
    laptop, r1 = fleet.laptop_session(), fleet.robot_session("r1")
    try:
        seen_by_laptop, sub_l = _collect(laptop, "artrack/**")
        seen_by_r1, sub_r = _collect(r1, "artrack/**")
        time.sleep(1.0)
        _put_repeatedly(r1, "artrack/r1/classifier/model", b"r1-model")
        _put_repeatedly(laptop, "artrack/r1/classifier/model", b"laptop-model")
        _put_repeatedly(laptop, "artrack/laptop/classifier/model", b"laptop-own")
        time.sleep(1.0)
        assert b"r1-model" in {p for _, p in seen_by_laptop}, "the laptop cannot read the fleet"
        assert not ({b"laptop-model", b"laptop-own"} & {p for _, p in seen_by_r1}), "the laptop published"
        sub_l.undeclare()
        sub_r.undeclare()
    finally:
        laptop.close()
        r1.close()


def test_client_without_certificate_is_refused(fleet: FleetNet, tmp_path: Path) -> None:
    conf = {"mode": "client", "connect": {"endpoints": [f"tls/127.0.0.1:{fleet.fleet_port}"], "timeout_ms": 2000},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(fleet.out / "ca.pem")}}}}
    path = tmp_path / "nocert.json5"
    path.write_text(json.dumps(conf))
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh.Config.from_file(str(path)))

"""The fleet network (issue 10): real routers on loopback, mutual TLS and access control by certificate CN."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.launch import Launcher
from common.net import free_port
from common.zconfig import ZenohSettings, open_session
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


def _impostor_configs(fleet: FleetNet, tmp_path: Path, impostor_port: int,
                      robot_port: int) -> tuple[Path, Path, Path]:
    """A router that presents robot r1's certificate where r2's router expects the fleet router (as after a
    DNS or routing hijack by r1), with everything allowed; r2's router config pointed at it; and r1's own
    client of the impostor (which does not check names)."""
    conf = json.loads((fleet.out / "fleet-router.json5").read_text())
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{impostor_port}"]
    tls = conf["transport"]["link"]["tls"]
    tls["listen_private_key"], tls["listen_certificate"] = str(fleet.out / "r1.key"), str(fleet.out / "r1.pem")
    conf["access_control"] = {"enabled": False}
    impostor = tmp_path / "impostor-router.json5"
    impostor.write_text(json.dumps(conf))
    r2 = json.loads((fleet.out / "r2-router.json5").read_text())
    r2["listen"]["endpoints"] = [f"tcp/127.0.0.1:{robot_port}"]
    r2["connect"]["endpoints"] = [f"tls/127.0.0.1:{impostor_port}"]
    victim = tmp_path / "r2-to-impostor.json5"
    victim.write_text(json.dumps(r2))
    att = json.loads((fleet.out / "laptop-client.json5").read_text())
    att["connect"]["endpoints"] = [f"tls/127.0.0.1:{impostor_port}"]
    att["transport"]["link"]["tls"]["verify_name_on_connect"] = False
    attacker = tmp_path / "attacker-client.json5"
    attacker.write_text(json.dumps(att))
    return impostor, victim, attacker


def test_robot_router_refuses_a_fleet_router_with_a_robots_certificate(fleet: FleetNet, tmp_path: Path) -> None:
    """Robot routers verify the fleet router's name: r2's router, sent to a router that presents r1's (valid,
    CA-signed) certificate, does not link to it, so r1 can neither feed r2 forged fleet data nor read r2."""
    impostor_port, victim_port = free_port(), free_port()
    impostor, victim, attacker_conf = _impostor_configs(fleet, tmp_path, impostor_port, victim_port)
    with Launcher(tmp_path / "logs") as procs:
        procs.start_router("impostor", impostor_port, "--robot", "fleet", zenoh_config=impostor)
        procs.start_router("r2-misled", victim_port, "--robot", "r2", zenoh_config=victim)
        time.sleep(1.5)  # time for the TLS link, had it been accepted
        attacker = open_session(ZenohSettings(mode="client", connect=[], config_file=str(attacker_conf)))
        r2_local = open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{victim_port}"]))
        try:
            got, sub = _collect(r2_local, "artrack/**")
            time.sleep(0.5)
            _put_repeatedly(attacker, "artrack/r2/classifier/model", b"forged-through-impostor")
            time.sleep(1.0)
            assert b"forged-through-impostor" not in {p for _, p in got}, \
                "r2's router linked to a router that presented a robot's certificate"
            sub.undeclare()
        finally:
            attacker.close()
            r2_local.close()


def test_robot_router_still_links_to_the_real_fleet_router(fleet: FleetNet) -> None:
    """The same name check passes for the real fleet router (the fixture's routers link: a put of r1 reaches
    r2), and no robot or laptop certificate names the fleet router's host."""
    from cryptography import x509

    for name in ("r1", "r2", "laptop"):
        cert = x509.load_pem_x509_certificate((fleet.out / f"{name}.pem").read_bytes())
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert [str(v) for v in sans.get_values_for_type(x509.DNSName)] == [name]
        assert not sans.get_values_for_type(x509.IPAddress)
    conf = zenoh.Config.from_file(str(fleet.out / "r1-router.json5"))
    assert json.loads(conf.get_json("transport/link/tls/verify_name_on_connect")) is True
    r1, r2 = fleet.robot_session("r1"), fleet.robot_session("r2")
    try:
        got, sub = _collect(r2, "artrack/r1/**")
        time.sleep(1.0)
        _put_repeatedly(r1, "artrack/r1/classifier/model", b"genuine")
        time.sleep(1.0)
        assert b"genuine" in {p for _, p in got}
        sub.undeclare()
    finally:
        r1.close()
        r2.close()

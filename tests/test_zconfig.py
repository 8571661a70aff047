"""Zenoh configuration: the embedded default and its overrides (file, environment, flags)."""

from __future__ import annotations

import argparse
import json

import pytest

from common.runtime import add_common_arguments, settings_from_args
from common.zconfig import DEFAULT_ENDPOINT, ZenohConfigError, ZenohSettings, make_config


def _get(conf, key: str):  # type: ignore[no-untyped-def]
    return json.loads(conf.get_json(key))


def test_embedded_default_is_a_loopback_router_with_clients_and_no_scouting(monkeypatch) -> None:
    for var in ("ARTRACK_ZENOH_CONFIG", "ARTRACK_ZENOH_CONNECT", "ARTRACK_ZENOH_LISTEN"):
        monkeypatch.delenv(var, raising=False)
    router = make_config(ZenohSettings.from_env("router"))
    assert _get(router, "mode") == "router"
    assert _get(router, "listen/endpoints") == [DEFAULT_ENDPOINT] == ["tcp/127.0.0.1:7447"]
    assert _get(router, "scouting/multicast/enabled") is False
    assert _get(router, "scouting/gossip/enabled") is False
    client = make_config(ZenohSettings.from_env("client"))
    assert _get(client, "mode") == "client"
    assert _get(client, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert _get(client, "listen/endpoints") == []


def test_environment_then_flags_override(monkeypatch, tmp_path) -> None:
    cfg = tmp_path / "z.json5"
    cfg.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.9:7447"] }, '
                   'scouting: { multicast: { enabled: false } } }')
    monkeypatch.setenv("ARTRACK_ZENOH_CONFIG", str(cfg))
    s = ZenohSettings.from_env("client")
    assert s.config_file == str(cfg)
    monkeypatch.setenv("ARTRACK_ZENOH_CONNECT", "tcp/127.0.0.2:7000,tcp/127.0.0.3:7000")
    s = ZenohSettings.from_env("client")
    assert _get(make_config(s), "connect/endpoints") == ["tcp/127.0.0.2:7000", "tcp/127.0.0.3:7000"]
    p = argparse.ArgumentParser()
    add_common_arguments(p)
    args = p.parse_args(["--connect", "tcp/127.0.0.4:7447", "--robot", "r2d2"])
    s = settings_from_args(args)
    assert s.connect == ["tcp/127.0.0.4:7447"] and args.robot == "r2d2"


def test_bad_config_file_is_a_clear_error(tmp_path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(Exception, match="(?i)json|pars|expected|eof"):
        make_config(ZenohSettings(config_file=str(bad)))


def test_lowlatency_transport_is_opt_in_from_the_environment(monkeypatch) -> None:
    monkeypatch.delenv("ARTRACK_ZENOH_LOWLATENCY", raising=False)
    default = make_config(ZenohSettings.from_env("client"))
    assert _get(default, "transport/unicast/lowlatency") is False
    assert _get(default, "transport/unicast/qos/enabled") is True
    for value in ("1", "true"):
        monkeypatch.setenv("ARTRACK_ZENOH_LOWLATENCY", value)
        for s in (ZenohSettings.from_env("router"), ZenohSettings(mode="client", connect=[DEFAULT_ENDPOINT])):
            conf = make_config(s)  # a session built by hand follows the variable too (bench, eval)
            assert _get(conf, "transport/unicast/lowlatency") is True
            assert _get(conf, "transport/unicast/qos/enabled") is False  # Zenoh refuses lowlatency with QoS
    monkeypatch.setenv("ARTRACK_ZENOH_LOWLATENCY", "0")
    assert ZenohSettings.from_env("client").lowlatency is False
    monkeypatch.setenv("ARTRACK_ZENOH_LOWLATENCY", "fast")
    with pytest.raises(ZenohConfigError, match="ARTRACK_ZENOH_LOWLATENCY"):
        ZenohSettings.from_env("client")


def test_a_lowlatency_router_serves_lowlatency_and_ordinary_clients(tmp_path, monkeypatch) -> None:
    """The robot's router and services on the low-latency transport, a laptop's session without it: every
    message of up to one batch reaches both; a larger one does not cross a low-latency link (no
    fragmentation), which is why the transport is opt-in."""
    import threading
    import time

    import zenoh

    from common.zconfig import LOWLATENCY_MAX_MESSAGE_BYTES, open_session
    from tests.conftest import Router

    monkeypatch.setenv("ARTRACK_ZENOH_LOWLATENCY", "1")
    with Router(tmp_path / "processes") as router:  # the router process inherits the variable
        robot = open_session(ZenohSettings(mode="client", connect=[router.endpoint]))
        other = open_session(ZenohSettings(mode="client", connect=[router.endpoint]))  # another service
        monkeypatch.setenv("ARTRACK_ZENOH_LOWLATENCY", "0")
        laptop = open_session(ZenohSettings(mode="client", connect=[router.endpoint]))
        got: dict[str, list[int]] = {"robot": [], "laptop": []}
        done = threading.Event()

        def follower(who: str):  # type: ignore[no-untyped-def]
            def on(sample: zenoh.Sample) -> None:
                got[who].append(len(sample.payload.to_bytes()))
                if len(got["robot"]) + len(got["laptop"]) >= 4:
                    done.set()
            return on

        subs = [other.declare_subscriber("lt/test", follower("robot")),
                laptop.declare_subscriber("lt/test", follower("laptop"))]
        pub = robot.declare_publisher("lt/test")
        time.sleep(1.0)  # the subscriptions known to the router
        for n in (3000, 45_000, 200_000):
            pub.put(bytes(n))
        done.wait(5.0)
        time.sleep(0.5)
        for s in subs:
            s.undeclare()
        pub.undeclare()
        for session in (robot, other, laptop):
            session.close()
    # robot → router is low latency: the 200 kB message never leaves the publisher's link
    assert 45_000 <= LOWLATENCY_MAX_MESSAGE_BYTES < 200_000
    assert got["laptop"] == [3000, 45_000]
    assert got["robot"] == [3000, 45_000]

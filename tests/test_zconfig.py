"""Zenoh configuration: the embedded default and its overrides (file, environment, flags)."""

from __future__ import annotations

import argparse
import json

import pytest

from common.runtime import add_common_arguments, settings_from_args
from common.zconfig import DEFAULT_ENDPOINT, ZenohSettings, make_config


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

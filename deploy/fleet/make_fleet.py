#!/usr/bin/env python3
"""Make the certificates and Zenoh configurations of an artrack fleet.

    python deploy/fleet/make_fleet.py --out fleet/ --robots r1 r2 --laptops laptop \
        [--fleet artrack] [--fleet-host 127.0.0.1] [--fleet-port 7448] [--robot-ports 7447 7447] \
        [--fleet-routers fleet-router fleet-router-2 --fleet-ports 7448 7449 \
         --robot-fleet-routers fleet-router fleet-router-2]

writes, into ``--out``:

- ``ca.pem`` / ``ca.key``: the fleet's certificate authority (keep ``ca.key`` off the robots);
- ``<name>.pem`` / ``<name>.key`` for the fleet router, every robot and every laptop, with the name as the
  certificate's common name (CN), which is what the fleet router's access control matches on;
- ``fleet-router.json5``: the fleet router. It listens on TLS only, with mutual TLS (a peer without a
  certificate signed by the CA is refused) and access control:
  a robot may put, delete, reply, declare queryables and liveliness tokens only under
  ``<fleet>/<its robot>/**`` (and the advanced-publisher keys ``@adv/**/<fleet>/<robot>/**``) and may read
  everything; a laptop may only read (subscribe, query, liveliness);
- ``<robot>-router.json5``: a robot's router: listens on ``tcp/127.0.0.1:<port>`` for its own services
  and connects to the fleet router over mutual TLS with the robot's certificate;
- ``<laptop>-client.json5``: a laptop client connecting to the (first) fleet router with its certificate.

Several fleet routers, linked (``--fleet-routers``, one port each in ``--fleet-ports``): each gets its own
certificate (same hosts) and ``<name>.json5``; each router connects to every router listed before it over
mutual TLS with its own certificate (verifying the other's name), so they form a full mesh. Every router
applies the same access control to the robots and laptops that connect to it, so a robot's writes are
checked at the router it connects to; a linked fleet router may in addition write under every robot's prefix
(it relays the robots that connect to it, already checked there) and, like a laptop, nothing else.
``--robot-fleet-routers`` says which fleet router each robot connects to (default: the first).

Apply a router config with ``artrack router --zenoh-config FILE``, a client config with
``artrack watch --zenoh-config FILE``. The configs are plain Zenoh configuration (zenoh 1.x keys).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

READ_MESSAGES = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
WRITE_MESSAGES = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "artrack fleet")])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def make_ca(out: Path, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name("artrack-fleet-ca")).issuer_name(_name("artrack-fleet-ca"))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _write_key(out / "ca.key", key)
    (out / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return key, cert


def make_cert(out: Path, cn: str, ca_key: ec.EllipticCurvePrivateKey, ca: x509.Certificate,
              hosts: list[str], days: int) -> None:
    """A certificate named ``cn``; ``hosts`` (only the fleet router's) are the addresses it may be reached at:
    robot routers and laptops check them (``verify_name_on_connect``), so a robot's or a laptop's certificate,
    which names no host, cannot pass for the fleet router."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    sans: list[x509.GeneralName] = [x509.DNSName(cn)]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                  x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_key(out / f"{cn}.key", key)
    (out / f"{cn}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _tls(out: Path, cn: str, *, listen: bool, connect: bool) -> dict:
    # verify_name_on_connect: who connects (a robot router, a laptop) checks that the certificate presented
    # names the host it connected to, which only the fleet router's certificate does
    tls: dict = {"root_ca_certificate": str(out / "ca.pem"), "enable_mtls": True,
                 "verify_name_on_connect": connect}
    if listen:
        tls |= {"listen_private_key": str(out / f"{cn}.key"), "listen_certificate": str(out / f"{cn}.pem")}
    if connect:
        tls |= {"connect_private_key": str(out / f"{cn}.key"), "connect_certificate": str(out / f"{cn}.pem")}
    return {"link": {"tls": tls}}


def fleet_router_config(out: Path, fleet: str, robots: list[str], laptops: list[str], port: int, *,
                        name: str = "fleet-router", peers: list[str] | None = None,
                        connect: list[str] | None = None) -> dict:
    """The fleet router ``name``: mutual TLS and access control by certificate common name. ``peers``: the
    other fleet routers it is linked with (they may relay every robot's writes); ``connect``: the endpoints
    of those it connects to itself."""
    rules: list[dict] = [
        # Everyone authenticated may read the whole fleet (and the router forwards it to them).
        {"id": "read-fleet", "permission": "allow", "flows": ["ingress", "egress"], "messages": READ_MESSAGES,
         "key_exprs": [f"{fleet}/**", f"@adv/**/{fleet}/**"]},
        {"id": "deliver-fleet", "permission": "allow", "flows": ["egress"], "messages": WRITE_MESSAGES,
         "key_exprs": [f"{fleet}/**", f"@adv/**/{fleet}/**"]},
    ]
    subjects: list[dict] = []
    policies: list[dict] = []
    for r in robots:
        rules.append({"id": f"write-{r}", "permission": "allow", "flows": ["ingress"], "messages": WRITE_MESSAGES,
                      "key_exprs": [f"{fleet}/{r}/**", f"@adv/**/{fleet}/{r}/**"]})
        subjects.append({"id": f"robot-{r}", "cert_common_names": [r]})
        policies.append({"id": f"policy-{r}", "rules": ["read-fleet", "deliver-fleet", f"write-{r}"],
                         "subjects": [f"robot-{r}"]})
    for lap in laptops:
        subjects.append({"id": f"laptop-{lap}", "cert_common_names": [lap]})
        policies.append({"id": f"policy-{lap}", "rules": ["read-fleet", "deliver-fleet"],
                         "subjects": [f"laptop-{lap}"]})
    if peers:
        # a linked fleet router relays the robots connected to it, whose writes it checked itself
        rules.append({"id": "relay-robots", "permission": "allow", "flows": ["ingress"], "messages": WRITE_MESSAGES,
                      "key_exprs": [f"{fleet}/{r}/**" for r in robots] + [f"@adv/**/{fleet}/{r}/**" for r in robots]})
        for peer in peers:
            subjects.append({"id": f"router-{peer}", "cert_common_names": [peer]})
            policies.append({"id": f"policy-{peer}", "rules": ["read-fleet", "deliver-fleet", "relay-robots"],
                             "subjects": [f"router-{peer}"]})
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{port}"]},
        "connect": ({"endpoints": connect, "timeout_ms": -1, "exit_on_failure": False} if connect
                    else {"endpoints": []}),
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": _tls(out, name, listen=True, connect=bool(connect)),
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                           "policies": policies},
    }


def robot_router_config(out: Path, robot: str, fleet_host: str, fleet_port: int, local_port: int) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{local_port}"]},
        "connect": {"endpoints": [f"tls/{fleet_host}:{fleet_port}"], "timeout_ms": -1, "exit_on_failure": False},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": _tls(out, robot, listen=False, connect=True),
    }


def laptop_client_config(out: Path, laptop: str, fleet_host: str, fleet_port: int) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{fleet_host}:{fleet_port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": _tls(out, laptop, listen=False, connect=True),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--fleet", default="artrack")
    p.add_argument("--robots", nargs="+", required=True)
    p.add_argument("--laptops", nargs="*", default=["laptop"])
    p.add_argument("--fleet-host", default="127.0.0.1", help="address robots and laptops use for the fleet router")
    p.add_argument("--fleet-port", type=int, default=7448, help="port of the (first) fleet router")
    p.add_argument("--fleet-routers", nargs="+", default=["fleet-router"],
                   help="names of linked fleet routers (default: one, fleet-router)")
    p.add_argument("--fleet-ports", type=int, nargs="*", default=None,
                   help="port of each fleet router (default --fleet-port, then the next ones)")
    p.add_argument("--robot-fleet-routers", nargs="*", default=None,
                   help="the fleet router each robot connects to, one per robot (default: the first)")
    p.add_argument("--robot-ports", type=int, nargs="*", default=None,
                   help="local router port of each robot (default 7447 for all)")
    p.add_argument("--days", type=int, default=825)
    args = p.parse_args(argv)
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ports = args.robot_ports or [7447] * len(args.robots)
    if len(ports) != len(args.robots):
        p.error("--robot-ports needs one port per robot")
    routers: list[str] = args.fleet_routers
    fleet_ports = args.fleet_ports or [args.fleet_port + i for i in range(len(routers))]
    if len(fleet_ports) != len(routers) or len(set(routers)) != len(routers):
        p.error("--fleet-ports needs one port per fleet router, and fleet router names must differ")
    router_port = dict(zip(routers, fleet_ports, strict=True))
    attach = args.robot_fleet_routers or [routers[0]] * len(args.robots)
    if len(attach) != len(args.robots) or not set(attach) <= set(routers):
        p.error("--robot-fleet-routers needs one of the --fleet-routers per robot")
    ca_key, ca = make_ca(out, args.days)
    router_names = sorted({args.fleet_host, "127.0.0.1", "localhost"})
    clash = sorted({*args.robots, *args.laptops} & {*routers, *router_names})
    if clash:  # such a certificate would name the fleet router's host and could pass for it
        p.error(f"robot and laptop names must not be the fleet router's names: {', '.join(clash)}")
    for name in [*routers, *args.robots, *args.laptops]:
        make_cert(out, name, ca_key, ca, router_names if name in routers else [], args.days)
    configs: dict[str, dict] = {}
    for i, name in enumerate(routers):
        configs[f"{name}.json5"] = fleet_router_config(
            out, args.fleet, args.robots, args.laptops, router_port[name], name=name,
            peers=[r for r in routers if r != name],
            connect=[f"tls/{args.fleet_host}:{router_port[r]}" for r in routers[:i]])
    for robot, port, via in zip(args.robots, ports, attach, strict=True):
        configs[f"{robot}-router.json5"] = robot_router_config(out, robot, args.fleet_host, router_port[via], port)
    for lap in args.laptops:
        configs[f"{lap}-client.json5"] = laptop_client_config(out, lap, args.fleet_host, router_port[routers[0]])
    for name, conf in configs.items():
        (out / name).write_text(json.dumps(conf, indent=2) + "\n")
    print(json.dumps({"out": str(out), "files": sorted(configs)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

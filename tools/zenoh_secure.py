"""Credentials, certificates and Zenoh configs for flying on a real network (issue 8, docs/safety.md).

Two modes, both writing into OUT (created with mode 0700, files 0600) one ``<node>.json5`` per node: the stack's
peer config (``configs/zenoh/peer.json5``: peer mode, no multicast scouting, no gossip) plus its credentials.

``--tls`` (recommended): mutual TLS and role-based access control.

* ``ca.pem``: a fresh certificate authority (ECDSA P-256). Its private key is never written: to add a node or
  renew, run the script again and redistribute everything;
* ``<node>.pem``, ``<node>.key``: the node's certificate (common name = node name; subject alternative names
  ``localhost``, ``127.0.0.1`` and the ``--address`` given for it) and private key, signed by that CA;
* ``<node>.json5``: ``transport.link.tls`` with the CA, the node's certificate and key for both listening and
  connecting, ``enable_mtls`` (a peer must present a certificate of this CA) and ``verify_name_on_connect``;
  plus ``access_control`` (:func:`access_control`): deny by default; every node of the race may subscribe and
  send, but a node accepts a put or a liveliness token from a peer only where the peer's certificate common
  name has that role: only the groundstation puts ``race/<d>/command``, ``sim/<d>/fault``,
  ``race/<d>/clock/reply`` and ``race/referee/*``; only ``planner-<d>`` puts ``race/<d>/reference``; only drone
  ``<d>`` puts ``race/<d>/state`` and ``race/<d>/clock/request`` and holds ``race/<d>/alive``; only the
  emulator (or the mocap bridge) puts ``mocap/**`` and ``sim/<d>/truth|event``. Endpoints become
  ``tls/HOST:PORT``.

Without ``--tls``: user/password authentication (``transport.auth.usrpwd``), ``credentials.txt`` the
dictionary. A stranger gets no session; but Zenoh's usrpwd authenticates only the side that connects (the
listener learns the connector's user, not the reverse), so per-role access control cannot be built on it, and
the traffic is not encrypted.

A Zenoh node without valid credentials cannot establish a session: it can neither command a drone nor inject
references, nor read states (tests/test_auth.py). Copy to each drone computer, over a trusted channel, only
its own ``<drone>.json5``, ``<drone>.pem``, ``<drone>.key`` and ``ca.pem`` (or ``credentials.txt``), at the
same path (the configs name their files by absolute path); keep OUT out of version control.

    python -m tools.zenoh_secure --out ~/.config/racing-stack/zenoh --drones d0 d1 --tls \\
        --address d0=10.0.0.10 --address d1=10.0.0.11 --address groundstation=10.0.0.2
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from pathlib import Path

from onboard import protocol as P

PEER_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "zenoh" / "peer.json5"
CA_FILE = "ca.pem"

#: Every Zenoh message kind an access-control rule can name (zenoh 1.10).
_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
             "declare_liveliness_subscriber", "liveliness_query"]


def node_names(drones: list[str]) -> list[str]:
    """Every node of a race: the groundstation (and its referee), the emulator or mocap, drones, planners."""
    return ["groundstation", "emulator", *drones, *(f"planner-{d}" for d in drones)]


def is_tls_dir(secure_dir: str | Path) -> bool:
    """Whether ``secure_dir`` holds TLS configs (``--tls``): its nodes then use ``tls/...`` endpoints."""
    return (Path(secure_dir).expanduser() / CA_FILE).is_file()


def role_keys(drones: list[str]) -> dict[str, dict[str, list[str]]]:
    """What each node may put and which liveliness tokens it may hold, by node name."""
    drones = [P.check_name(d) for d in drones]
    roles = {
        "groundstation": {"put": [*(P.command_key(d) for d in drones), *(P.sim_fault_key(d) for d in drones),
                                  *(P.clock_reply_key(d) for d in drones), P.ROLES_KEY, P.EVENTS_KEY],
                          "liveliness_token": []},
        "emulator": {"put": ["mocap/**", *(P.sim_truth_key(d) for d in drones),
                             *(P.sim_event_key(d) for d in drones)], "liveliness_token": []},
    }
    for d in drones:
        roles[d] = {"put": [P.state_key(d), P.clock_request_key(d)], "liveliness_token": [P.alive_key(d)]}
        roles[f"planner-{d}"] = {"put": [P.reference_key(d)], "liveliness_token": [P.alive_key(f"{d}-planner")]}
    return roles


def access_control(drones: list[str]) -> dict:
    """Zenoh's ``access_control`` section, the same for every node: deny by default; the race's nodes
    (subjects by certificate common name) may declare subscribers and liveliness subscribers and query
    liveliness, and every node sends everything to them; on ingress, puts and liveliness tokens are accepted
    only on the keys of the sender's role (:func:`role_keys`). A node enforces it on what its peers send it
    (its own session's traffic is not filtered); an unknown certificate gets no link at all (mTLS)."""
    roles = role_keys(drones)
    nodes = node_names(drones)
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"], "key_exprs": ["**"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]},
        {"id": "send", "permission": "allow", "flows": ["egress"], "key_exprs": ["**"], "messages": _MESSAGES},
    ]
    subjects = [{"id": "race", "cert_common_names": nodes}]
    policies = [{"id": "race", "rules": ["read", "send"], "subjects": ["race"]}]
    for node in nodes:
        mine = []
        for message, keys in roles[node].items():
            if keys:
                rules.append({"id": f"{node}-{message}", "permission": "allow", "flows": ["ingress"],
                              "messages": [message], "key_exprs": keys})
                mine.append(f"{node}-{message}")
        subjects.append({"id": node, "cert_common_names": [node]})
        policies.append({"id": node, "rules": mine, "subjects": [node]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _peer_config() -> dict:
    """``configs/zenoh/peer.json5`` as a dict. The file is JSON5 of a simple form (``//`` comment lines, bare
    identifier keys, trailing commas), which is made JSON here rather than adding a JSON5 parser."""
    text = "\n".join(line for line in PEER_CONFIG.read_text().splitlines() if not line.lstrip().startswith("//"))
    text = re.sub(r'(?<=[{,\s])([A-Za-z_]\w*)\s*:', r'"\1":', text)
    text = re.sub(r",(\s*[}\]])", r"\1", text)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{PEER_CONFIG}: not of the simple JSON5 form this tool reads ({exc})") from exc


def _merged(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _config_text(header: str, sections: dict) -> str:
    """The peer config with ``sections`` merged in (key by key: the peer config's ``transport`` options stay
    beside the credentials' ``transport.auth`` or ``transport.link``; Zenoh refuses a key given twice)."""
    config = _merged(_peer_config(), sections)
    return f"// {header} (tools/zenoh_secure.py)\n" + _json5(config, "") + "\n"


def _json5(value, indent: str) -> str:
    """JSON for a config file: objects one key a line, lists of objects one item a line, the rest inline."""
    inner = indent + "  "
    if isinstance(value, dict):
        return "{\n" + "".join(f"{inner}{k}: {_json5(v, inner)},\n" for k, v in value.items()) + indent + "}"
    if isinstance(value, list) and any(isinstance(v, dict) for v in value):
        return "[\n" + "".join(f"{inner}{json.dumps(v)},\n" for v in value) + indent + "]"
    return json.dumps(value)


def write_secure_configs(out: str | Path, drones: list[str], password_bytes: int = 24, tls: bool = False,
                         addresses: dict[str, list[str]] | None = None, days: int = 365) -> dict[str, Path]:
    """Generate credentials (or, ``tls``, a CA and one certificate per node) and one config file per node;
    returns node -> config path. ``addresses``: extra host names or IPs per node for its certificate."""
    out = Path(out).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    users = node_names(drones)
    for stale in (out / CA_FILE, out / "credentials.txt"):   # one mode per folder: Mesh tells them apart by ca.pem
        stale.unlink(missing_ok=True)
    paths = {}
    if tls:
        certs = write_certificates(out, users, addresses or {}, days)
        acl = access_control(drones)
        for user in users:
            link = {"tls": {"root_ca_certificate": str(out / CA_FILE), "enable_mtls": True,
                            "verify_name_on_connect": True,
                            "listen_certificate": str(certs[user][0]), "listen_private_key": str(certs[user][1]),
                            "connect_certificate": str(certs[user][0]), "connect_private_key": str(certs[user][1])}}
            paths[user] = out / f"{user}.json5"
            _write_private(paths[user], _config_text(f"{user}: the stack's peer config with mutual TLS and access "
                                                     "control", {"transport": {"link": link},
                                                                 "access_control": acl}))
        return paths
    passwords = {u: secrets.token_urlsafe(password_bytes) for u in users}
    dictionary = out / "credentials.txt"
    _write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for user in users:
        auth = {"usrpwd": {"user": user, "password": passwords[user], "dictionary_file": str(dictionary)}}
        paths[user] = out / f"{user}.json5"
        _write_private(paths[user], _config_text(f"{user}: the stack's peer config with user/password "
                                                 "authentication", {"transport": {"auth": auth}}))
    return paths


def write_certificates(out: Path, names: list[str], addresses: dict[str, list[str]], days: int = 365,
                       ca_name: str = "racing-stack CA") -> dict[str, tuple[Path, Path]]:
    """A fresh CA (``ca.pem``; its key is dropped) and, per node, ``<node>.pem`` and ``<node>.key``: ECDSA P-256,
    common name the node's name, for TLS server and client authentication; returns node -> (cert, key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    def usage(ca: bool):
        return x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                             data_encipherment=False, key_agreement=False, key_cert_sign=ca, crl_sign=ca,
                             encipher_only=False, decipher_only=False)

    now = datetime.datetime.now(datetime.UTC)
    start = now - datetime.timedelta(minutes=5)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca = (x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start)
          .not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(usage(True), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write_private(out / CA_FILE, ca.public_bytes(serialization.Encoding.PEM).decode())
    paths = {}
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        sans: list[x509.GeneralName] = []
        for host in ["localhost", "127.0.0.1", *addresses.get(name, [])]:
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                sans.append(x509.DNSName(host))
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(usage(False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        paths[name] = (out / f"{name}.pem", out / f"{name}.key")
        _write_private(paths[name][0], cert.public_bytes(serialization.Encoding.PEM).decode())
        _write_private(paths[name][1], key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                         serialization.NoEncryption()).decode())
    return paths


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(path, 0o600)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zenoh_secure", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for the credentials or certificates and one "
                                                     "<node>.json5 per node")
    parser.add_argument("--drones", nargs="+", default=["d0", "d1"])
    parser.add_argument("--tls", action="store_true", help="mutual TLS with a fresh CA and role-based access "
                                                           "control (default: user/password authentication)")
    parser.add_argument("--address", action="append", default=[], metavar="NODE=HOST",
                        help="--tls: a host name or IP the node is reached at, added to its certificate")
    parser.add_argument("--days", type=int, default=365, help="--tls: certificate validity")
    args = parser.parse_args(argv)
    addresses: dict[str, list[str]] = {}
    for item in args.address:
        node, sep, host = item.partition("=")
        if not sep or node not in node_names(args.drones):
            parser.error(f"--address {item!r}: want NODE=HOST, NODE one of {' '.join(node_names(args.drones))}")
        addresses.setdefault(node, []).append(host)
    paths = write_secure_configs(args.out, args.drones, tls=args.tls, addresses=addresses, days=args.days)
    what = "ca.pem, <node>.pem/.key and" if args.tls else "credentials.txt and"
    print(f"Wrote into {Path(args.out).expanduser()}: {what} " + ", ".join(p.name for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Credentials and Zenoh configs for flying on a real network (issue 8, docs/safety.md).

Writes into OUT (created with mode 0700, files 0600):

* ``credentials.txt``: Zenoh's user/password dictionary, one ``user:password`` a line, random passwords;
* ``<user>.json5`` per node: the stack's peer config (``configs/zenoh/peer.json5``: peer mode, no multicast
  scouting, no gossip) plus ``transport.auth.usrpwd`` with that node's user, password and the dictionary.

Every node of a race then opens its session with its own file (``--zenoh-config`` of ``onboard run`` and
``sim_hil run``, ``groundstation race --zenoh-secure OUT``). A Zenoh node without valid credentials cannot
establish a session with them: it can neither command a drone nor inject references, nor read their states
(tests/test_auth.py). Copy ``<drone>.json5`` and ``credentials.txt`` to each drone computer over a trusted
channel; keep OUT out of version control.

    python -m tools.zenoh_secure --out ~/.config/racing-stack/zenoh --drones d0 d1
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
from pathlib import Path

PEER_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "zenoh" / "peer.json5"


def node_names(drones: list[str]) -> list[str]:
    """Every node of a race: the groundstation (and its referee), the emulator or mocap, drones, planners."""
    return ["groundstation", "emulator", *drones, *(f"planner-{d}" for d in drones)]


def _peer_config_text() -> str:
    """``configs/zenoh/peer.json5`` without its comments (JSON5 comments are ``//`` lines here)."""
    return "\n".join(line for line in PEER_CONFIG.read_text().splitlines() if not line.lstrip().startswith("//"))


def write_secure_configs(out: str | Path, drones: list[str], password_bytes: int = 24) -> dict[str, Path]:
    """Generate credentials for every node and one config file per node; returns user -> config path."""
    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    users = node_names(drones)
    passwords = {u: secrets.token_urlsafe(password_bytes) for u in users}
    dictionary = out / "credentials.txt"
    _write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    base = _peer_config_text().rstrip()
    assert base.endswith("}"), "configs/zenoh/peer.json5 must be one JSON5 object"
    paths = {}
    for user in users:
        auth = {"usrpwd": {"user": user, "password": passwords[user], "dictionary_file": str(dictionary)}}
        text = (f"// {user}: the stack's peer config with user/password authentication (tools/zenoh_secure.py)\n"
                + base[:-1].rstrip().rstrip(",") + ",\n  transport: { auth: " + json.dumps(auth) + " },\n}\n")
        paths[user] = out / f"{user}.json5"
        _write_private(paths[user], text)
    return paths


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(path, 0o600)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zenoh_secure", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for credentials.txt and one <user>.json5 per node")
    parser.add_argument("--drones", nargs="+", default=["d0", "d1"])
    args = parser.parse_args(argv)
    paths = write_secure_configs(args.out, args.drones)
    print(f"Wrote {Path(args.out) / 'credentials.txt'} and " + ", ".join(p.name for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

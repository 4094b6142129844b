"""Test helper (run as a process): listen on a Zenoh endpoint, subscribe to a key expression, and write what
arrives as JSON ``[[key, receive perf_counter_ns, attachment log time ns, sha1 of payload], ...]``.

    python tests/zenoh_listener.py tcp/127.0.0.1:PORT 'race/**' COUNT OUT.json

Prints ``ready`` once subscribed; exits 0 after COUNT samples, 3 if none came for 10 s.
"""

from __future__ import annotations

import hashlib
import json
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from onboard.protocol import open_session


def main() -> int:
    endpoint, key, count, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
    got: list = []
    done = threading.Event()

    def on_sample(sample) -> None:
        now = time.perf_counter_ns()
        att = sample.attachment
        log = struct.unpack("<q", att.to_bytes())[0] if att is not None else -1
        got.append([str(sample.key_expr), now, log, hashlib.sha1(sample.payload.to_bytes()).hexdigest()])
        if len(got) >= count:
            done.set()

    with open_session(listen=[endpoint]) as session:
        sub = session.declare_subscriber(key, on_sample)
        print("ready", flush=True)
        last = -1
        while not done.wait(10.0):
            if len(got) == last:
                break
            last = len(got)
        sub.undeclare()
    out.write_text(json.dumps(got))
    return 0 if len(got) >= count else 3


if __name__ == "__main__":
    sys.exit(main())

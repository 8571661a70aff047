"""A small artrack service used by the bus integration tests (a real process on the real runtime).

    python tests/bus_peer.py send N      publish N scan-sized frames (reliable, blocking), then exit
    python tests/bus_peer.py receive N   receive and check N frames, print a JSON summary, exit
    python tests/bus_peer.py idle        subscribe to scans and run until SIGTERM (for stats and kill tests)
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from common import keys, schema
from common.runtime import Service
from common.zconfig import ZenohSettings

N_BEAMS = 361


def frame(i: int) -> schema.Scan:
    ranges = ((np.arange(N_BEAMS) + i) % 960).astype(np.float32) / 100.0
    return schema.Scan(robot="peer", seq=i, stamp=i / 12.5, ranges=ranges, angle_min=-np.pi / 2,
                       angle_increment=np.pi / (N_BEAMS - 1), range_max=9.6, scan_number=i)


def main() -> int:
    mode, n = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0
    node = {"send": "driver", "receive": "background", "idle": "background"}[mode]
    with Service(node, robot="peer", settings=ZenohSettings.from_env("client")) as svc:
        key = svc.key(keys.SCAN)
        if mode == "send":
            publish = svc.publisher(keys.SCAN, reliable=True, block=True)
            # wait until the receiver is subscribed: its liveliness token is up
            deadline = time.monotonic() + 10
            while not list(svc.session.liveliness().get("artrack/peer/background/alive", timeout=1.0)):
                if time.monotonic() > deadline:
                    return 3
            time.sleep(0.3)
            for i in range(n):
                publish(frame(i))
            time.sleep(0.5)
            return 0
        got: list[int] = []
        bad: list[int] = []

        def on_scan(msg: schema.Scan) -> None:
            if msg.ranges.shape != (N_BEAMS,) or not np.array_equal(msg.ranges, frame(msg.seq).ranges):
                bad.append(msg.seq)
            got.append(msg.seq)

        svc.subscribe(key, schema.Scan, on_scan)
        if mode == "receive":
            deadline = time.monotonic() + 60
            svc.run(until=lambda: len(got) >= n or time.monotonic() > deadline)
            print(json.dumps({"received": len(got), "in_order": got == sorted(got), "bad": len(bad),
                              "missing": sorted(set(range(n)) - set(got))[:10]}))
        else:
            svc.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())

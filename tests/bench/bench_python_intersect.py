#!/usr/bin/env python3
"""Intersect from Python: the packed arrays (packed_only) against copying the per-hit messages
into numpy, 65,536 rays on the bundled room; medians of 5. Against --server, else a server it
starts on loopback (tests/fixtures/server.py: $SRDH_SERVER_BIN, else the build's).

    .venv/bin/python tests/bench/bench_python_intersect.py --scene build/bundled-scenes/room
    .venv/bin/python tests/bench/bench_python_intersect.py --server 127.0.0.1:PORT --scene build/bundled-scenes/room
"""
import argparse
import contextlib
import json
import os
import sys
import time

import numpy as np

import srdh
from srdh.v1 import srdh_pb2 as pb

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tests/
from fixtures.server import ServerProcess  # noqa: E402


def median_ms(f, k=5):
    ts = []
    for _ in range(k):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[k // 2] * 1000


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", help="host:port of a running server (default: start one)")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--rays", type=int, default=65536)
    a = ap.parse_args()
    with contextlib.ExitStack() as stack:
        server = a.server or stack.enter_context(ServerProcess(["--auto-rebuild", "false"])).address
        run(srdh.Client(server), a)


def run(c, a):
    sid = c.upload(a.scene)
    with open(os.path.join(a.scene, "view.json")) as f:
        cam = json.load(f)["camera"]
    eye, target = np.array(cam["eye"], np.float32), np.array(cam["target"], np.float32)
    rng = np.random.default_rng(1)
    rays = np.zeros((a.rays, 8), np.float32)
    rays[:, :3] = eye
    rays[:, 4:7] = target + rng.uniform(-1, 1, (a.rays, 3)).astype(np.float32) * 3 - eye
    rays[:, 7] = np.inf
    data = rays.tobytes()

    def messages():
        r = c._stub.Intersect(pb.IntersectRequest(scene_id=sid, rays=data))
        np.array([h.t for h in r.hits], np.float32)
        np.array([h.triangle for h in r.hits], np.uint32)
        np.array([(h.u, h.v) for h in r.hits], np.float32)
        np.array([list(h.normal) or [0, 0, 0] for h in r.hits], np.float32)

    packed = median_ms(lambda: c.intersect(sid, rays))
    call = median_ms(lambda: c._stub.Intersect(pb.IntersectRequest(scene_id=sid, rays=data, packed_only=True)))
    msg = median_ms(messages)
    print(f"{a.rays} rays: srdh.Client.intersect (packed arrays into numpy) {packed:.1f} ms; the packed_only call alone "
          f"{call:.1f} ms; per-hit messages, call and copy into numpy {msg:.1f} ms ({msg / packed:.1f}x)")


if __name__ == "__main__":
    main()

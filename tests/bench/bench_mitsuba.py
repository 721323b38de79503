#!/usr/bin/env python3
"""Mitsuba's scene.ray_test against srdh.mitsuba.ray_test over TCP, on the same shadow rays.

    .venv/bin/python tests/bench/bench_mitsuba.py [--scene DIR] [--out tests/bench/results/mitsuba.md]

The scene ($SRDH_SCENES/bedroom by default) is loaded by Mitsuba's obj plugin (llvm_ad_rgb);
its view's shadow rays are made by Mitsuba: the camera's primary rays at 256 x 256 (one per
pixel centre), their hits, and from each hit a ray to a uniform point on one of the view's quad
lights, by Interaction.spawn_ray_to (maxt a shadow epsilon short). For batches of 4096 and
65,536 of those rays, each side is timed 5 times after a warm-up, medians reported:

- mitsuba: scene.ray_test(rays), evaluated and read back to numpy (what a numpy consumer of
  the answers pays);
- srdh: srdh.mitsuba.ray_test to a local srdh-server (tests/fixtures/server.py) over TCP
  loopback, split into packing (Dr.Jit kernel and numpy view), the RPC (encoding, the call,
  the server, decoding: everything between), unpacking into a mi.Bool; and of the RPC, the
  server's own time answering (GetStats busy_seconds before and after).

Answers are compared; the count that differ is reported (rays the two tracers' rounding
decides differently).
"""
import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def fixture_server():
    import importlib.util

    path = os.path.join(ROOT, "tests", "fixtures", "server.py")
    spec = importlib.util.spec_from_file_location("srdh_fixture_server", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cpu_model():
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown"


def load(mi, directory, res):
    with open(os.path.join(directory, "view.json")) as f:
        view = json.load(f)
    cam = view["camera"]
    obj = [f for f in os.listdir(directory) if f.endswith(".obj")][0]
    scene = mi.load_dict({
        "type": "scene",
        "mesh": {"type": "obj", "filename": os.path.join(directory, obj), "bsdf": {"type": "diffuse"}},
        "sensor": {"type": "perspective", "fov": cam["vfov_deg"], "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=cam["eye"], target=cam["target"], up=cam["up"]),
                   "film": {"type": "hdrfilm", "width": res, "height": res}},
    })
    quads = [l for l in view["lights"] if l["type"] == "quad"]
    points = [l for l in view["lights"] if l["type"] == "point"]
    return scene, quads, points


def shadow_rays(mi, dr, scene, quads, points, res, seed=1):
    """The view's shadow rays: primary hits at pixel centres, one light each, spawn_ray_to."""
    sensor = scene.sensors()[0]
    idx = dr.arange(mi.UInt32, res * res)
    pos = mi.Vector2f(mi.Float(idx % res) + 0.5, mi.Float(idx // res) + 0.5) / res
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    valid = si.is_valid().numpy()
    n = int(valid.sum())
    rng = np.random.default_rng(seed)
    targets = []
    for light in quads:
        u = rng.random((n, 2))
        c, e1, e2 = (np.array(light[k], np.float64) for k in ("corner", "edge1", "edge2"))
        targets.append(c + u[:, :1] * e1 + u[:, 1:] * e2)
    for light in points:
        targets.append(np.tile(np.array(light["position"], np.float64), (n, 1)))
    pick = rng.integers(0, len(targets), n)
    target = np.stack(targets)[pick, np.arange(n)].astype(np.float32)
    hits = dr.gather(type(si), si, mi.UInt32(np.flatnonzero(valid).astype(np.uint32)))
    rays = hits.spawn_ray_to(mi.Point3f(*target.T))
    dr.eval(rays)
    return rays, n


def subset(mi, dr, rays, n, total):
    """The first n rays (repeated when there are fewer than n)."""
    return dr.gather(mi.Ray3f, rays, mi.UInt32((np.arange(n) % total).astype(np.uint32)))


def busy(client, sid):
    return sum(t.busy_seconds for s in client.stats(sid).scenes for t in s.trees)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=os.path.join(os.environ.get("SRDH_SCENES", os.path.join(ROOT, "..", "shared", "scenes")), "bedroom"))
    ap.add_argument("--out", default=os.path.join(ROOT, "tests", "bench", "results", "mitsuba.md"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--transport", default="bytes", choices=("auto", "shm", "bytes"),
                    help="how srdh.mitsuba.ray_test sends the rays: in the messages (bytes) or through shared memory (shm)")
    args = ap.parse_args()

    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import srdh
    import srdh.mitsuba as smi

    t0 = time.perf_counter()
    scene, quads, points = load(mi, args.scene, args.resolution)
    load_s = time.perf_counter() - t0
    rays, total = shadow_rays(mi, dr, scene, quads, points, args.resolution)
    rows = []
    with fixture_server().ServerProcess(["--auto-rebuild", "false"]) as server, srdh.Client(server.address) as client:
        t0 = time.perf_counter()
        sid = smi.upload(client, scene, name=os.path.basename(args.scene))
        upload_s = time.perf_counter() - t0
        triangles = client.scene(sid).triangles
        for n in (4096, 65536):
            batch = subset(mi, dr, rays, n, total)
            dr.eval(batch)
            mitsuba_s, srdh_s, parts, server_s = [], [], {"pack": [], "rpc": [], "unpack": []}, []
            theirs = ours = None
            for rep in range(args.repeats + 1):  # the first of each is a warm-up (kernels compiled, caches filled)
                t = time.perf_counter()
                theirs = scene.ray_test(batch).numpy()
                a = time.perf_counter() - t
                timings = {}
                before = busy(client, sid)
                t = time.perf_counter()
                ours = smi.ray_test(client, sid, batch, timings=timings, transport=args.transport).numpy()
                b = time.perf_counter() - t
                answered = busy(client, sid) - before
                if rep:
                    mitsuba_s.append(a)
                    srdh_s.append(b)
                    server_s.append(answered)
                    for k in parts:
                        parts[k].append(timings[k])
            med = statistics.median
            rows.append({"n": n, "mitsuba": med(mitsuba_s), "srdh": med(srdh_s), "pack": med(parts["pack"]), "rpc": med(parts["rpc"]),
                         "unpack": med(parts["unpack"]), "server": med(server_s), "differ": int((ours != theirs).sum()),
                         "occluded": float(ours.mean())})

    cmd = "cd /work/main && .venv/bin/python tests/bench/bench_mitsuba.py" + ("" if args.scene.endswith("/bedroom") else f" --scene {args.scene}")
    if args.transport != "bytes":
        cmd += f" --transport {args.transport} --out {os.path.relpath(args.out, ROOT)}"
    lines = [
        "# Mitsuba 3: scene.ray_test against srdh.mitsuba.ray_test over TCP" + ("" if args.transport == "bytes" else f", transport {args.transport}"),
        "",
        f"Command: `{cmd}` (written by tests/bench/bench_mitsuba.py; its docstring says what each column times).",
        "",
        f"- Date: {datetime.date.today().isoformat()}; CPU: {cpu_model()} ({os.cpu_count()} logical CPUs, shared by the server and the client)",
        f"- Mitsuba {mi.__version__}, Dr.Jit {dr.__version__} (llvm_ad_rgb, LLVM {'.'.join(map(str, dr.detail.llvm_version()))}), "
        f"srdh-server on 127.0.0.1 (TCP), scene `{os.path.basename(args.scene)}`: {triangles} triangles; "
        f"Mitsuba loaded it in {load_s:.1f} s, srdh.mitsuba.upload took {upload_s:.1f} s (server build included)",
        f"- Rays: the view's shadow rays ({total} primary hits at {args.resolution}x{args.resolution}, one light each, "
        "spawn_ray_to); medians of {} runs after a warm-up".format(args.repeats),
        "",
        "| batch | scene.ray_test Mrays/s | srdh Mrays/s | srdh / mitsuba | srdh total ms | pack ms | RPC ms | of it server ms | unpack ms | answers differ | occluded |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['n']} | {r['n'] / r['mitsuba'] / 1e6:.2f} | {r['n'] / r['srdh'] / 1e6:.2f} | {r['mitsuba'] / r['srdh']:.2f}x | "
                     f"{r['srdh'] * 1e3:.2f} | {r['pack'] * 1e3:.2f} | {r['rpc'] * 1e3:.2f} | {r['server'] * 1e3:.2f} | "
                     f"{r['unpack'] * 1e3:.2f} | {r['differ']} | {r['occluded']:.3f} |")
    lines += ["", "srdh / mitsuba is the speed ratio (above 1: srdh faster). RPC minus server is the transport: protobuf "
              "encoding, the loopback TCP hop both ways, gRPC, and decoding the answer bits.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    sys.exit(main())

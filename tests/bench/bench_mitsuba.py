#!/usr/bin/env python3
"""Mitsuba 3 with srdh's visibility against Mitsuba's own: renders and shadow-ray batches.

    .venv/bin/python tests/bench/bench_mitsuba.py [--scenes sibenik bedroom] [--out FILE]
    .venv/bin/python tests/bench/bench_mitsuba.py --batches [--scene DIR] [--out tests/bench/results/mitsuba.md]
    .venv/bin/python tests/bench/bench_mitsuba.py --call-sizes [--repeats 100]

Without --batches (render()): on Mitsuba's Cornell box (mi.cornell_box(), 256 x 256) and on the
shared scenes named by --scenes under $SRDH_SCENES (OBJ scenes through Mitsuba's obj plugin,
their view.json camera and lights: point lights as they are, a quad light as a point at its
centre, a directional light as Mitsuba's, an environment as a constant emitter; glTF scenes are
skipped, Mitsuba 3 has no glTF loader), srdh_direct (emitter_samples 4, 16 spp) is rendered with
visibility "mitsuba" (scene.ray_test), mode "embedded" (a srdh.LocalTracer in this process,
threads = every core), mode "attached" (the same engine on the local server's trees, streamed by
WatchTree, its traffic reported) and mode "service" (a local srdh-server over TCP, the server's defaults:
it learns from the traffic), in turn, --repeats times after warm-up renders that let both learn
(the embedded tracer's rebuild waited for, the server's rebuild asked and waited for); medians
and ratios reported (mitsuba time / srdh time: above 1, srdh faster). One embedded pass is
profiled (srdh.mitsuba's pack, trace and unpack seconds against the pass). Then ray_test on
Mitsuba's own shadow rays (one 16 spp pass's, captured by on_shadow_rays): scene.ray_test
against srdh.mitsuba.ray_test embedded, on a fresh tracer (auto: Embree) and after it learned,
and attached, on the server's learned trees.

With --call-sizes (call_sizes()): the embedded tracer's calls by size on the Cornell box, on
Dr.Jit's pool, on TBB and on one thread, against scene.ray_test.

With --batches (batches()): the older ray_test benchmark over TCP by batch size, below.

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


def batches(argv=None):
    ap = argparse.ArgumentParser(description="scene.ray_test against srdh.mitsuba.ray_test over TCP, by batch size")
    ap.add_argument("--batches", action="store_true")
    ap.add_argument("--scene", default=os.path.join(os.environ.get("SRDH_SCENES", os.path.join(ROOT, "..", "shared", "scenes")), "bedroom"))
    ap.add_argument("--out", default=os.path.join(ROOT, "tests", "bench", "results", "mitsuba.md"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--transport", default="bytes", choices=("auto", "shm", "bytes"),
                    help="how srdh.mitsuba.ray_test sends the rays: in the messages (bytes) or through shared memory (shm)")
    args = ap.parse_args(argv)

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

    cmd = "cd /work/main && .venv/bin/python tests/bench/bench_mitsuba.py --batches" + ("" if args.scene.endswith("/bedroom") else f" --scene {args.scene}")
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




# --- renders: srdh_direct with each visibility -----------------------------------------------


def load_view_scene(mi, directory, res):
    """An OBJ scene of the shared set with its view's camera and lights, or None (no OBJ)."""
    objs = sorted(f for f in os.listdir(directory) if f.endswith(".obj"))
    if not objs:
        return None
    with open(os.path.join(directory, "view.json")) as f:
        view = json.load(f)
    cam = view["camera"]
    d = {
        "type": "scene",
        "mesh": {"type": "obj", "filename": os.path.join(directory, objs[0]), "bsdf": {"type": "diffuse"}},
        "sensor": {"type": "perspective", "fov": cam["vfov_deg"], "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=cam["eye"], target=cam["target"], up=cam["up"]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
    }
    for i, light in enumerate(view["lights"]):
        kind = light["type"]
        if kind == "point":
            d[f"light{i}"] = {"type": "point", "position": light["position"],
                              "intensity": {"type": "rgb", "value": light.get("intensity", [100, 100, 100])}}
        elif kind == "quad":
            c, e1, e2 = (np.array(light[k], np.float64) for k in ("corner", "edge1", "edge2"))
            area = float(np.linalg.norm(np.cross(e1, e2)))
            d[f"light{i}"] = {"type": "point", "position": (c + 0.5 * e1 + 0.5 * e2).tolist(),
                              "intensity": {"type": "rgb", "value": (np.array(light["radiance"]) * area).tolist()}}
        elif kind == "directional":
            d[f"light{i}"] = {"type": "directional", "direction": (-np.array(light["direction"], np.float64)).tolist(),
                              "irradiance": {"type": "rgb", "value": light["irradiance"]}}
        elif kind == "environment":
            d[f"light{i}"] = {"type": "constant", "radiance": {"type": "rgb", "value": light["radiance"]}}
    return mi.load_dict(d)


def cornell(mi, res):
    d = mi.cornell_box()
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = res
    return mi.load_dict(d)


def timed_render(mi, dr, scene, it, spp, seed):
    t = time.perf_counter()
    img = mi.render(scene, integrator=it, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return time.perf_counter() - t, img


def captured_shadow_rays(mi, dr, smi, scene, spp):
    """The shadow rays of one srdh_direct pass (visibility mitsuba), as one mi.Ray3f."""
    it = smi.integrator(visibility="mitsuba", emitter_samples=4)
    got = []
    it.on_shadow_rays = lambda packed, lanes, answers: got.append(packed.copy())
    mi.render(scene, integrator=it, spp=spp, seed=1)
    packed = np.concatenate(got)
    r = mi.Ray3f(mi.Point3f(*packed[:, 0:3].T), mi.Vector3f(*packed[:, 4:7].T))
    r.maxt = mi.Float(packed[:, 7])
    dr.eval(r)
    return r, len(packed)


def bench_scene(mi, dr, srdh, smi, name, scene, client, args):
    med = statistics.median
    row = {"scene": name, "triangles": len(smi.scene_triangles(scene)[1])}
    sid = smi.upload(client, scene, name=name)
    learner = smi.integrator(mode="embedded", emitter_samples=4)
    tracer = learner._tracer(scene)
    # Learning, timed on its own: renders on a fresh tracer (Embree answers, each pass sampled)
    # until its first rebuild is in, then its builds waited for. Nothing else is timed while a
    # build runs (it takes every core).
    t0 = time.perf_counter()
    first = [timed_render(mi, dr, scene, learner, args.spp, 0)[0]]
    while tracer.version < 2 and len(first) < 6:
        first.append(timed_render(mi, dr, scene, learner, args.spp, len(first))[0])
        if tracer.version < 2 and not tracer.stats()["rebuilding"]:
            continue
        tracer.wait_for_rebuild(900)
    tracer.wait_for_rebuild(900)
    row["learn_renders"] = first
    row["learn_s"] = time.perf_counter() - t0
    modes = {
        "mitsuba": smi.integrator(visibility="mitsuba", emitter_samples=4),
        # The tracer once learned, its passes no longer sampled (no rebuild while timing).
        "frozen": smi.integrator(mode="embedded", emitter_samples=4, sample_passes=False),
        "service": smi.integrator(client, sid, mode="service", emitter_samples=4),
        # The engine in this process on the server's trees (WatchTree), its traffic reported.
        "attached": smi.integrator(client, sid, mode="attached", emitter_samples=4),
    }
    modes["frozen"].tracer = tracer
    # Warm-up: kernels compiled; the server samples this traffic, then rebuilds once, asked.
    for _ in range(2):
        for it in modes.values():
            timed_render(mi, dr, scene, it, args.spp, 0)
    try:
        client.rebuild(sid, wait=True)
    except srdh.Error as e:
        row["service_rebuild"] = f"failed: {e}"
    time.sleep(1.0)  # the attached tracer takes the rebuilt version (watched every 100 ms)
    timed_render(mi, dr, scene, modes["attached"], args.spp, 0)
    times = {k: [] for k in modes}
    for rep in range(args.repeats):  # alternating, the order rotated each round
        order = list(modes)[rep % len(modes):] + list(modes)[:rep % len(modes)]
        for k in order:
            times[k].append(timed_render(mi, dr, scene, modes[k], args.spp, rep + 1)[0])
    for k in modes:
        row[k] = med(times[k])
    st = tracer.stats()
    row["embedded_tree"] = f"{st['kind']} v{st['version']}, {st['rebuilds_done']} rebuilds ({st['last_build_ms'] / 1e3:.1f} s the last)"
    # One embedded pass profiled: srdh.mitsuba's own seconds within the render.
    row["profiles"] = []
    for sample in (False, True):
        timings = {}
        prof = smi.integrator(mode="embedded", emitter_samples=4, sample_passes=sample)
        prof.tracer = tracer
        prof.timings = timings
        total = timed_render(mi, dr, scene, prof, args.spp, 99)[0]
        row["profiles"].append((sample, total, dict(timings)))
        tracer.wait_for_rebuild(600)
    # ray_test on Mitsuba's own shadow rays: before learning (a fresh tracer) and after.
    rays, n = captured_shadow_rays(mi, dr, smi, scene, args.spp)
    row["rays"] = n

    def mitsuba_s():
        t = time.perf_counter()
        r = scene.ray_test(rays)
        dr.eval(r)
        dr.sync_thread()
        return time.perf_counter() - t

    def ours_s(tr, **q):
        t = time.perf_counter()
        r = smi.ray_test(scene, rays, tracer=tr, **q)
        dr.eval(r)
        return time.perf_counter() - t

    fresh = srdh.LocalTracer(*smi.scene_triangles(scene), threads=srdh.local.default_threads(), learn=False)
    # Before learning, as a renderer's first calls leave it: the first sampled rays timed the
    # SAH tree's kinds against Embree (no rebuild: min_rebuild_rays beyond what is sampled).
    timed = srdh.LocalTracer(*smi.scene_triangles(scene), threads=srdh.local.default_threads(),
                             max_sampled_rays=1 << 20, min_rebuild_rays=1 << 20)
    ours_s(timed)
    until = time.time() + 60
    while not timed.stats()["auto_reason"].startswith("fastest") and time.time() < until:
        time.sleep(0.01)
    row["timed_tree"] = f"{timed.stats()['kind']}"
    # Attached, on the server's learned trees (the version it serves now), teaching nothing.
    attached = smi.attached_tracer(scene, client, sid, learn=False)
    pairs = {"before": [], "after": [], "sah": [], "timed": [], "attached": []}
    mit = []
    ours_s(fresh), ours_s(tracer), ours_s(attached, sample=False), mitsuba_s()
    for _ in range(args.repeats):
        mit.append(mitsuba_s())
        pairs["timed"].append(ours_s(timed, sample=False))
        pairs["before"].append(ours_s(fresh, sample=False))
        pairs["after"].append(ours_s(tracer, sample=False))
        pairs["sah"].append(ours_s(fresh, sample=False, tree="sah"))
        pairs["attached"].append(ours_s(attached, sample=False))
    row["ray_test_mitsuba"] = med(mit)
    for k, v in pairs.items():
        row[f"ray_test_{k}"] = med(v)
    fresh.close()
    timed.close()
    return row


def render(argv=None):
    ap = argparse.ArgumentParser(description="srdh_direct with srdh's visibility (embedded, attached, service) against Mitsuba's own")
    ap.add_argument("--scenes", nargs="*", default=["sibenik", "bedroom"], help="names under $SRDH_SCENES (skipped without it)")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-cornell", action="store_true")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import srdh
    import srdh.local
    import srdh.mitsuba as smi

    scenes, skipped = [], []
    if not args.no_cornell:
        scenes.append(("cornell-box", lambda: cornell(mi, args.resolution)))
    root = os.environ.get("SRDH_SCENES")
    for name in args.scenes if root else []:
        directory = os.path.join(root, name)
        if not os.path.isfile(os.path.join(directory, "view.json")):
            skipped.append(f"{name} (no view.json)")
            continue
        if not any(f.endswith(".obj") for f in os.listdir(directory)):
            skipped.append(f"{name} (glTF: Mitsuba 3 has no glTF loader)")
            continue
        scenes.append((name, lambda d=directory: load_view_scene(mi, d, args.resolution)))
    if args.scenes and not root:
        skipped.append("the shared scenes ($SRDH_SCENES is not set)")
    rows = []
    # The server samples its traffic (its default) but rebuilds only when asked: no build of its
    # own runs while anything is timed.
    with fixture_server().ServerProcess(["--auto-rebuild", "false"]) as server, srdh.Client(server.address) as client:
        for name, make in scenes:
            print(f"bench_mitsuba: {name} ...", file=sys.stderr, flush=True)
            rows.append(bench_scene(mi, dr, srdh, smi, name, make(), client, args))

    argv_s = " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        f"- Command: `SRDH_SCENES={root or '(unset)'} .venv/bin/python tests/bench/bench_mitsuba.py {argv_s}`".rstrip() + "`" * 0,
        f"- Date: {datetime.date.today().isoformat()}; CPU: {cpu_model()} ({os.cpu_count()} logical CPUs, shared with other jobs: noisy); "
        f"Mitsuba {mi.__version__}, Dr.Jit {dr.__version__} (llvm_ad_rgb); srdh_direct emitter_samples 4, {args.spp} spp, "
        f"{args.resolution}x{args.resolution}; medians of {args.repeats} alternating renders after 2 warm-up rounds",
        "",
        "| scene | triangles | mitsuba s | embedded s | attached s | service s | mitsuba / embedded | mitsuba / attached | mitsuba / service | learning: renders until v2, their s | learned in s | embedded tree | shadow rays in a render | ray_test: mitsuba ms | embedded, fresh (auto: Embree) | embedded, sah | embedded, before learning (kinds timed) | embedded, learned | attached, learned |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        m = r["ray_test_mitsuba"]
        lines.append(f"| {r['scene']} | {r['triangles']} | {r['mitsuba']:.3f} | {r['frozen']:.3f} | {r['attached']:.3f} | {r['service']:.3f} | "
                     f"{r['mitsuba'] / r['frozen']:.2f}x | {r['mitsuba'] / r['attached']:.2f}x | {r['mitsuba'] / r['service']:.2f}x | "
                     f"{len(r['learn_renders'])}: {', '.join(f'{x:.2f}' for x in r['learn_renders'])} | {r['learn_s']:.1f} | "
                     f"{r['embedded_tree']} | {r['rays']} | "
                     f"{m * 1e3:.1f} | {m / r['ray_test_before']:.2f}x | {m / r['ray_test_sah']:.2f}x | "
                     f"{m / r['ray_test_timed']:.2f}x ({r['timed_tree']}) | {m / r['ray_test_after']:.2f}x | "
                     f"{m / r['ray_test_attached']:.2f}x |")
    lines += ["", "Ratios: Mitsuba's render time (or ray_test time) over srdh's; above 1, srdh is faster. embedded: the "
              "scene's tracer once it has learned (renders on a fresh tracer, sampled, until its first rebuild is in, "
              "then its builds waited for: the learning columns), its timed passes not sampled; attached: the engine in this process on the local "
              "srdh-server's trees (WatchTree), its traffic reported; service: a local "
              "srdh-server over TCP after one rebuild on the traffic it sampled. ray_test: the captured shadow rays of "
              "one render (visibility mitsuba), sample=False; attached, learned: an AttachedTracer (learn=False) on the "
              "version the server serves after its rebuild.", ""]
    for r in rows:
        for sample, total, p in r["profiles"]:
            lines.append(f"- Profile of one embedded render ({'sampled' if sample else 'frozen'}), {r['scene']}: {total * 1e3:.0f} ms in all; "
                         + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in p.items())
                         + f"; the rest {(total - sum(p.values())) * 1e3:.0f} ms (Mitsuba's primary rays, BSDFs, film)")
    for s_ in skipped:
        lines.append(f"- Skipped: {s_}")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


def _profile_runs(mi, dr, smi, scene, rays, client, sid, tracer):
    """The ray_test paths the service profile times, each a function of a timings dict."""
    hook = {t: smi.srdh_transport(client, sid, transport=t, tree="sah") for t in ("shm", "bytes")}
    return {
        "embedded": lambda t: smi.ray_test(scene, rays, tracer=tracer, tree="sah", sample=False, timings=t),
        "service shm": lambda t: smi.ray_test(client, sid, rays, transport="shm", tree="sah", timings=t),
        "service bytes": lambda t: smi.ray_test(client, sid, rays, transport="bytes", tree="sah", timings=t),
        # The path before the native packing: Dr.Jit packs an (M, 8) array, Client.occluded sends
        # it (copied into the region, or into the message), the answers scattered back by Dr.Jit.
        "service shm, packed array (before)": lambda t: smi.ray_test(client, sid, rays, transport=hook["shm"], timings=t),
        "service bytes, packed array (before)": lambda t: smi.ray_test(client, sid, rays, transport=hook["bytes"], timings=t),
        "scene.ray_test (Mitsuba)": lambda t: _evaluated(dr, scene.ray_test(rays)),
    }


def _evaluated(dr, v):
    dr.eval(v)
    return v


def _profile_packing(mi, dr, smi, rays, client, sid, repeats):
    """The rays made ready to send, before (Dr.Jit's packed array, then copied into the region,
    or into the serialized request by protobuf) and after (the columns packed natively straight
    into the region or the request's bytes): median (wall, CPU) ms of each, interleaved."""
    from srdh import _native
    from srdh.shm import BATCH_OFFSET
    from srdh.v1 import srdh_pb2 as pb
    region = client._region_for(BATCH_OFFSET + 32 * dr.width(rays) + dr.width(rays), "shm")

    def old_shm():
        _, packed = smi.pack_rays(rays)
        region.fill(BATCH_OFFSET, packed)

    def old_bytes():
        _, packed = smi.pack_rays(rays)
        pb.OccludedRequest(scene_id=sid, rays=packed.tobytes(), tree=pb.TREE_SAH).SerializeToString()

    marks = np.empty(dr.width(rays), np.bool_)

    def new_shm():  # as Client.occluded_columns with skip_unsendable: the lanes marked, then packed
        org, d, maxt, act = smi.ray_columns(rays)
        _native.mark_sendable(*org, *d, None, maxt, act, marks)
        _native.pack_rays(*org, *d, None, maxt, marks, region.view, BATCH_OFFSET)

    def new_bytes():
        org, d, maxt, act = smi.ray_columns(rays)
        _native.mark_sendable(*org, *d, None, maxt, act, marks)
        _native.request_bytes(pb.OccludedRequest(scene_id=sid, tree=pb.TREE_SAH).SerializeToString(), *org, *d, None, maxt, marks)

    runs = {"shm, before": old_shm, "shm, after": new_shm, "bytes, before": old_bytes, "bytes, after": new_bytes}
    got = {k: [] for k in runs}
    for _ in range(repeats + 1):
        for k, f in runs.items():
            w, c = time.perf_counter(), time.process_time()
            f()
            got[k].append(((time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3))
    return {k: (statistics.median(x[0] for x in v[1:]), statistics.median(x[1] for x in v[1:])) for k, v in got.items()}


def _profile_learned(mi, dr, smi, scene, rays, client, sid, tracer, repeats):
    """ray_test after learning: the pass's rays given to the server and to the embedded tracer
    as representative rays, one rebuild each, then tree auto (what each measured fastest)
    against scene.ray_test, interleaved: median wall ms."""
    _, packed = smi.pack_rays(rays)
    client.submit_rays(sid, packed)
    client.rebuild(sid, wait=True)
    tracer.submit_rays(packed)
    tracer.rebuild(wait=True)
    runs = {"scene.ray_test (Mitsuba)": lambda: _evaluated(dr, scene.ray_test(rays)),
            "embedded, auto after a rebuild": lambda: smi.ray_test(scene, rays, tracer=tracer, sample=False),
            "service shm, auto after a rebuild": lambda: smi.ray_test(client, sid, rays, transport="shm"),
            "service bytes, auto after a rebuild": lambda: smi.ray_test(client, sid, rays, transport="bytes")}
    got = {k: [] for k in runs}
    for rep in range(repeats + 1):
        for k, f in runs.items():
            start = time.perf_counter()
            f()
            dr.sync_thread()
            if rep:
                got[k].append((time.perf_counter() - start) * 1e3)
    tree = tracer.stats()
    return {k: statistics.median(v) for k, v in got.items()}, f"embedded {tree['kind']} v{tree['version']}"


def _profile_renders(mi, dr, smi, scene, client, sid, args):
    """srdh_direct (4 emitter samples) with Mitsuba's visibility, in embedded mode (the same SAH
    tree, its passes not sampled) and in service mode (the native path by shm and bytes, and the
    packed-array path before it): median seconds of alternating renders after a warm-up round."""
    its = {"mitsuba": smi.integrator(visibility="mitsuba", emitter_samples=4),
           "embedded": smi.integrator(mode="embedded", emitter_samples=4, tree="sah", sample_passes=False)}
    for t in ("shm", "bytes"):
        its[f"service {t}"] = smi.integrator(client, sid, mode="service", emitter_samples=4, tree="sah")
        its[f"service {t}"].transport = t
        its[f"service {t}, packed array (before)"] = smi.integrator(client, sid, mode="service", emitter_samples=4)
        its[f"service {t}, packed array (before)"].transport = smi.srdh_transport(client, sid, transport=t, tree="sah")
    for it in its.values():
        timed_render(mi, dr, scene, it, args.spp, 0)
    got = {k: [] for k in its}
    for rep in range(args.repeats):
        order = list(its)[rep % len(its):] + list(its)[:rep % len(its)]
        for k in order:
            got[k].append(timed_render(mi, dr, scene, its[k], args.spp, rep + 1)[0])
    return {k: statistics.median(v) for k, v in got.items()}


def service_profile(argv=None):
    """One pass's shadow rays (the Cornell box, or --scene, 256x256, 4 emitter samples, 1 spp:
    about a million lanes, 244k rays on the Cornell box) answered through the service by shared memory (the doorbell) and by bytes,
    both by the native path (columns packed straight into the region or the request) and by the
    packed-array path before it (the transport hook), against the embedded tracer and Mitsuba's
    scene.ray_test on the same rays (the SAH tree for srdh): the service's cost per pass beyond
    the trace, split into packing, the call and unpacking, the wall time of each call with
    Dr.Jit's queue drained, and this process's CPU time in it (every thread: for the service
    paths the client's own cost, for embedded and scene.ray_test the trace too). Then srdh_direct renders (4 emitter samples, --spp) with Mitsuba's
    visibility against service mode on each path."""
    ap = argparse.ArgumentParser(description="srdh.mitsuba.ray_test through the service (shm, bytes) against embedded, one pass")
    ap.add_argument("--service-profile", action="store_true")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--scene", default="cornell-box", help="cornell-box, or an OBJ scene's name under $SRDH_SCENES")
    args = ap.parse_args(argv)
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import srdh
    import srdh.mitsuba as smi

    if args.scene == "cornell-box":
        scene = cornell(mi, args.resolution)
    else:
        scene = load_view_scene(mi, os.path.join(os.environ.get("SRDH_SCENES", ""), args.scene), args.resolution)
    rays, n = captured_shadow_rays(mi, dr, smi, scene, 1)
    med = statistics.median
    with fixture_server().ServerProcess(["--auto-rebuild", "false", "--sample-traffic", "0"]) as server, srdh.Client(server.address) as client:
        sid = smi.upload(client, scene, name=args.scene)
        tracer = smi.local_tracer(scene, learn=False)
        runs = _profile_runs(mi, dr, smi, scene, rays, client, sid, tracer)
        answers = {k: f({}).numpy() for k, f in runs.items()}
        got = {k: [] for k in runs}
        for _ in range(args.repeats):
            for k, f in runs.items():
                t = {}
                start, cpu = time.perf_counter(), time.process_time()
                f(t)
                dr.sync_thread()
                t["wall"], t["cpu"] = time.perf_counter() - start, time.process_time() - cpu
                got[k].append(t)
        packing = _profile_packing(mi, dr, smi, rays, client, sid, args.repeats)
        renders = _profile_renders(mi, dr, smi, scene, client, sid, args)
        learned, tree = _profile_learned(mi, dr, smi, scene, rays, client, sid, tracer, args.repeats)
        st = client.stats(sid).scenes[0]
        tree += f", server {st.auto_tree} {st.auto_layout} v{st.version}"
    where = "" if args.scene == "cornell-box" else f"SRDH_SCENES={os.environ.get('SRDH_SCENES')} "
    print(f"- Command: `{where}.venv/bin/python tests/bench/bench_mitsuba.py --service-profile --repeats {args.repeats} --spp {args.spp}"
          + ("" if args.scene == "cornell-box" else f" --scene {args.scene}") + "`")
    print(f"- Date: {datetime.date.today().isoformat()}; CPU: {cpu_model()} ({os.cpu_count()} logical CPUs, shared: noisy); "
          f"{n} shadow rays of one {args.scene} pass, tree sah, medians of {args.repeats}, ms")
    print()
    print("| path | pack | trace or call | unpack | wall | scene.ray_test / this | client CPU | answers differ from embedded |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    mitsuba_wall = med(t["wall"] for t in got["scene.ray_test (Mitsuba)"])
    for k, ts in got.items():
        parts = {x: med(t.get(x, 0.0) for t in ts) * 1e3 for x in ("pack", "trace", "rpc", "unpack", "wall", "cpu")}
        mid = parts["trace"] or parts["rpc"]
        print(f"| {k} | {parts['pack']:.1f} | {mid:.1f} | {parts['unpack']:.1f} | {parts['wall']:.1f} | "
              f"{mitsuba_wall * 1e3 / parts['wall']:.2f}x | {parts['cpu']:.1f} | {int((answers[k] != answers['embedded']).sum())} |")
    print()
    print("The rays made ready to send (columns or packed array, then into the region or the serialized request), ms:")
    print()
    print("| transport, path | wall | CPU (every thread) |")
    print("|---|---:|---:|")
    for k, (w, c) in packing.items():
        print(f"| {k} | {w:.2f} | {c:.2f} |")
    print()
    print(f"srdh_direct, {args.resolution}x{args.resolution}, 4 emitter samples, {args.spp} spp, medians of {args.repeats} alternating renders:")
    print()
    print("| visibility | render s | this / mitsuba |")
    print("|---|---:|---:|")
    for k, v in renders.items():
        print(f"| {k} | {v:.3f} | {v / renders['mitsuba']:.2f}x |")
    print()
    print(f"ray_test after one rebuild on the pass's rays, tree auto ({tree}), medians of {args.repeats}:")
    print()
    print("| path | wall ms | scene.ray_test / this |")
    print("|---|---:|---:|")
    for k, v in learned.items():
        print(f"| {k} | {v:.1f} | {learned['scene.ray_test (Mitsuba)'] / v:.2f}x |")
    del tracer
    return 0


def call_sizes(argv=None):
    """--call-sizes: the Cornell box's shadow rays (4 spp's worth, one call each) in calls of 8k to
    976k rays, the embedded tracer learned: ns a ray for srdh.mitsuba's tracer on Dr.Jit's pool,
    on the engine's own TBB threads, on one thread, and scene.ray_test, interleaved, medians; and
    the CPU Dr.Jit's workers spend in the 200 ms after a kernel (they spin for work)."""
    ap = argparse.ArgumentParser(description="embedded calls by size on the Cornell box against scene.ray_test")
    ap.add_argument("--call-sizes", action="store_true")
    ap.add_argument("--repeats", type=int, default=100)
    args = ap.parse_args(argv)
    import timeit
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    import drjit as dr
    import srdh
    import srdh.mitsuba as smi
    med = statistics.median
    x = dr.arange(mi.Float, 1 << 20)
    spins = []
    for k in range(5):
        dr.eval(dr.sin(x + k))
        dr.sync_thread()
        c0 = time.process_time()
        time.sleep(0.2)
        spins.append((time.process_time() - c0) * 1e3)
    scene = cornell(mi, 256)
    rays, n = captured_shadow_rays(mi, dr, smi, scene, 4)
    tracers = {"drjit": smi.local_tracer(scene), "tbb": smi.local_tracer(scene, pool="tbb")}
    for t in tracers.values():
        for _ in range(4):
            smi.ray_test(scene, rays, tracer=t)
            t.wait_for_rebuild(300)
    print(f"- Dr.Jit's workers after a kernel: {med(spins):.1f} ms of CPU in the next 200 ms (median of 5)")
    print(f"- Cornell box, {n} shadow rays of 4 spp; tracers {tracers['drjit'].stats()['kind']} v{tracers['drjit'].stats()['version']}; "
          f"{args.repeats} calls each, interleaved, medians; {os.cpu_count()} logical CPUs")
    print()
    print("| rays a call | Dr.Jit's pool ns/ray | TBB ns/ray | one thread ns/ray | scene.ray_test ns/ray | scene.ray_test / Dr.Jit's pool |")
    print("|---:|---:|---:|---:|---:|---:|")
    for m in (8000, 61000, 244000, min(976000, n)):
        sub = dr.gather(mi.Ray3f, rays, mi.UInt32(np.arange(0, m, dtype=np.uint32)))
        dr.eval(sub)
        org, d, maxt, _ = smi.ray_columns(sub)
        out = np.empty(m, np.bool_)
        calls = {
            "drjit": lambda: tracers["drjit"].occluded(org, d, maxt, out=out, sample=False, skip_invalid=True),
            "tbb": lambda: tracers["tbb"].occluded(org, d, maxt, out=out, sample=False, skip_invalid=True),
            "one": lambda: tracers["tbb"].occluded(org, d, maxt, out=out, sample=False, skip_invalid=True, threads=1),
            "mitsuba": lambda: (dr.eval(scene.ray_test(sub)), dr.sync_thread()),
        }
        got = {k: [] for k in calls}
        reps = args.repeats if m < 500000 else max(5, args.repeats // 10)
        for _ in range(reps):
            for k, f in calls.items():
                got[k].append(timeit.timeit(f, number=1))
        ns = {k: med(v) * 1e9 / m for k, v in got.items()}
        print(f"| {m} | {ns['drjit']:.2f} | {ns['tbb']:.2f} | {ns['one']:.2f} | {ns['mitsuba']:.2f} | {ns['mitsuba'] / ns['drjit']:.2f}x |")
    return 0


def main():
    if "--call-sizes" in sys.argv[1:]:
        return call_sizes()
    if "--batches" in sys.argv[1:]:
        return batches()
    if "--service-profile" in sys.argv[1:]:
        return service_profile()
    return render()


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Mitsuba 3 renders with srdh's visibility against Mitsuba's own, on a real srdh-server.

    mitsuba_render_test.py cornell     mi.cornell_box()
    mitsuba_render_test.py scene       $SRDH_SCENES/sibenik (the obj plugin, its view's two
                                       point lights)

Each scene is rendered twice with one seed by srdh_direct (srdh.mitsuba): once with shadow rays
answered by scene.ray_test, once by the server. The shadow rays of the two renders must be the
same bytes; where the answers differ, the double-precision reference (srdh-reference-verdicts,
tests/reference_tracer.h) must call the ray ambiguous; and the images may differ only at the
pixels of those rays (a box filter puts each sample in its own pixel). The reference also checks
both answers on the cornell box's every ray and on a sample of the scene's. Exit 77 (skip, one
line) without Mitsuba, or for `scene` without SRDH_SCENES.
"""
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SKIP = 77


def skip(why):
    print(f"SKIP: {why}")
    sys.exit(SKIP)


def main():
    half = sys.argv[1] if len(sys.argv) > 1 else "cornell"
    if half not in ("cornell", "scene"):
        sys.exit(f"usage: {sys.argv[0]} cornell|scene")
    try:
        import drjit as dr  # noqa: F401
        import mitsuba as mi
    except ImportError as e:
        skip(f"mitsuba not importable ({e}); deploy/install-python.sh installs the package's mitsuba extra")
    scenes = os.environ.get("SRDH_SCENES")
    if half == "scene" and not scenes:
        skip("SRDH_SCENES unset: the shared OBJ scenes are not here")
    mi.set_variant("llvm_ad_rgb")
    ServerProcess = fixture_server().ServerProcess

    import srdh
    import srdh.mitsuba as smi

    if half == "cornell":
        d = mi.cornell_box()
        d["sensor"]["film"].update(width=64, height=64, rfilter={"type": "box"})
        scene, spp, opts, sample_rays = mi.load_dict(d), 4, {"emitter_samples": 2, "bsdf_samples": 1}, None
    else:
        scene, spp, opts, sample_rays = load_sibenik(mi, os.path.join(scenes, "sibenik")), 2, {"emitter_samples": 1}, 1024

    reference = os.environ.get("SRDH_REFERENCE_VERDICTS") or os.path.join(ROOT, "build", "tests", "mitsuba", "srdh-reference-verdicts")
    with ServerProcess(["--auto-rebuild", "false"]) as server, srdh.Client(server.address) as client, \
            tempfile.TemporaryDirectory(prefix="srdh-mitsuba-") as tmp:
        positions, indices = smi.scene_triangles(scene)
        sid = smi.upload(client, scene, name=half, precision="robust")
        assert sid == srdh.raw_scene_id_of(positions, indices), "the upload's id is not the one computed here"
        assert client.scene(sid).triangles == len(indices), (client.scene(sid).triangles, len(indices))

        images, batches = {}, {}
        for source in ("mitsuba", "srdh"):
            it = smi.integrator(client, sid, mode="service", visibility=source, precision="robust", **opts)
            got = []
            it.on_shadow_rays = lambda packed, lanes, answers, got=got: got.append((packed.copy(), lanes.copy(), answers.copy()))
            images[source] = np.array(mi.render(scene, integrator=it, spp=spp, seed=11))
            batches[source] = got

        assert len(batches["mitsuba"]) == len(batches["srdh"]) > 0
        rays, lanes, ours, theirs, batch_of = [], [], [], [], []
        for b, ((pa, la, aa), (pb, lb, ab)) in enumerate(zip(batches["mitsuba"], batches["srdh"])):
            assert np.array_equal(pa, pb) and np.array_equal(la, lb), f"batch {b}: the two renders cast different shadow rays"
            rays.append(pa), lanes.append(la), theirs.append(aa), ours.append(ab), batch_of.append(np.full(len(la), b))
        rays, lanes = np.concatenate(rays), np.concatenate(lanes)
        ours, theirs = np.concatenate(ours), np.concatenate(theirs)
        differ = np.flatnonzero(ours != theirs)

        # The reference: on the rays whose answers differ, and on every ray (cornell) or a sample.
        rng = np.random.default_rng(5)
        checked = np.arange(len(rays)) if sample_rays is None else np.union1d(differ, rng.choice(len(rays), min(sample_rays, len(rays)), replace=False))
        verdicts = run_reference(reference, tmp, positions, indices, rays[checked])
        at = {int(i): int(v) for i, v in zip(checked, verdicts)}
        not_ambiguous = [int(i) for i in differ if at[int(i)] != 2]
        wrong = [int(i) for i, v in zip(checked, verdicts) if v != 2 and (bool(ours[i]) != (v == 1) or bool(theirs[i]) != (v == 1))]
        ambiguous = int((verdicts == 2).sum())

        a, b = images["mitsuba"], images["srdh"]
        h, w = a.shape[:2]
        differing_pixels = set(np.flatnonzero(np.any(a != b, axis=2)).tolist())
        allowed_pixels = set((lanes[differ] // spp).tolist())
        stray = sorted(differing_pixels - allowed_pixels)

        print(f"{half}: {len(indices)} triangles; {h * w} pixels compared at {spp} spp, {len(differing_pixels)} differ; "
              f"{len(rays)} shadow rays, {len(differ)} answers differ; reference on {len(checked)} rays: "
              f"{ambiguous} ambiguous, {len(wrong)} where an answer is wrong; occluded {ours.mean():.3f}")
        assert not not_ambiguous, f"rays whose answers differ and that the reference does not call ambiguous: {not_ambiguous[:10]}"
        assert not wrong, f"rays answered against the reference (index, srdh, mitsuba): {[(i, bool(ours[i]), bool(theirs[i])) for i in wrong[:10]]}"
        assert not stray, f"pixels that differ with no differing shadow ray in them: {stray[:10]}"
        assert 0 < ours.mean() < 1, "every shadow ray had the same answer: the comparison would show nothing"


def fixture_server():
    """tests/fixtures/server.py ($SRDH_FIXTURES/server.py where ctest says), loaded by path."""
    import importlib.util

    path = os.path.join(os.environ.get("SRDH_FIXTURES") or os.path.join(ROOT, "tests", "fixtures"), "server.py")
    spec = importlib.util.spec_from_file_location("srdh_fixture_server", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_sibenik(mi, directory):
    import json

    with open(os.path.join(directory, "view.json")) as f:
        view = json.load(f)
    cam = view["camera"]
    d = {
        "type": "scene",
        "mesh": {"type": "obj", "filename": os.path.join(directory, "sibenik.obj"), "bsdf": {"type": "diffuse"}},
        "sensor": {"type": "perspective", "fov": cam["vfov_deg"], "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=cam["eye"], target=cam["target"], up=cam["up"]),
                   "film": {"type": "hdrfilm", "width": 128, "height": 128, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
    }
    for i, light in enumerate(view["lights"]):
        assert light["type"] == "point", light
        d[f"light{i}"] = {"type": "point", "position": light["position"], "intensity": {"type": "rgb", "value": light["intensity"]}}
    return mi.load_dict(d)


def run_reference(tool, tmp, positions, indices, rays):
    paths = [os.path.join(tmp, n) for n in ("positions.f32", "indices.u32", "rays", "verdicts")]
    np.ascontiguousarray(positions, "<f4").tofile(paths[0])
    np.ascontiguousarray(indices, "<u4").tofile(paths[1])
    np.ascontiguousarray(rays, "<f4").tofile(paths[2])
    subprocess.run([tool] + paths, check=True)
    out = np.fromfile(paths[3], dtype=np.uint8)
    assert len(out) == len(rays)
    return out


if __name__ == "__main__":
    main()

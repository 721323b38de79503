"""srdh.mitsuba with the real Mitsuba 3 (llvm_ad_rgb) against a real srdh-server: a scene's
world-space triangles (meshes, rectangles, cubes, instances of a shapegroup), shapes that are
not meshes refused by name, ray_test answering as scene.ray_test (maxt, active lanes, rays that
cannot be sent), the transport hook, and srdh_direct's properties checked."""
import importlib.util
import os

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba", reason="mitsuba not importable (the package's mitsuba extra)", exc_type=ImportError)
dr = pytest.importorskip("drjit", exc_type=ImportError)

import srdh  # noqa: E402
import srdh.mitsuba as smi  # noqa: E402

import helpers  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))


@pytest.fixture(scope="module", autouse=True)
def variant():
    mi.set_variant("llvm_ad_rgb")


@pytest.fixture(scope="module")
def client():
    path = os.path.join(os.environ.get("SRDH_FIXTURES") or os.path.join(ROOT, "tests", "fixtures"), "server.py")
    spec = importlib.util.spec_from_file_location("srdh_fixture_server", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with module.ServerProcess(["--auto-rebuild", "false"]) as s, srdh.Client(s.address) as c:
        yield c


def T():
    return mi.ScalarTransform4f()


def instanced_scene():
    return mi.load_dict({
        "type": "scene",
        "group": {"type": "shapegroup", "box": {"type": "cube", "to_world": T().scale(0.5)}},
        "a": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"}, "to_world": T().translate([2, 0, 0])},
        "b": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([-2, 1, 0]) @ T().rotate([0, 0, 1], 30) @ T().scale([1, 2, 1])},
        "floor": {"type": "rectangle", "to_world": T().translate([0, -1, 0]) @ T().rotate([1, 0, 0], -90) @ T().scale(5)},
        "light": {"type": "point", "position": [0, 4, 0]},
    })


def ray3f(o, d, maxt):
    r = mi.Ray3f(o, d)  # (o, d, time, ...): maxt is set as an attribute
    r.maxt = maxt
    return r


def test_instances_are_placed_by_their_to_world():
    scene = instanced_scene()
    p, t = smi.scene_triangles(scene)
    assert len(t) == 12 + 12 + 2 and len(p) == 24 + 24 + 4  # Mitsuba's cube: 24 vertices, 12 triangles
    floor = np.abs(p[:, 1] + 1) < 1e-6
    a = (p[:, 0] > 1.0) & ~floor
    b = ~a & ~floor
    assert floor.sum() == 4 and a.sum() == 24 and b.sum() == 24
    assert np.allclose(p[a].min(axis=0), [1.5, -0.5, -0.5], atol=1e-6)
    assert np.allclose(p[a].max(axis=0), [2.5, 0.5, 0.5], atol=1e-6)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]) * [1, 2, 1]
    placed = corners @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [-2, 1, 0]
    assert np.allclose(p[b].min(axis=0), placed.min(axis=0), atol=1e-5)
    assert np.allclose(p[b].max(axis=0), placed.max(axis=0), atol=1e-5)


def test_ray_test_answers_as_scene_ray_test(client):
    scene = instanced_scene()
    sid = smi.upload(client, scene)
    assert sid == srdh.raw_scene_id_of(*smi.scene_triangles(scene))
    rays = helpers.rays_through(mi, 4000)
    theirs = scene.ray_test(rays).numpy()
    timings = {}
    ours = smi.ray_test(client, sid, rays, timings=timings)
    assert isinstance(ours, mi.Bool)
    ours = ours.numpy()
    assert 0.05 < theirs.mean() < 0.95
    assert (ours != theirs).sum() <= 2, np.flatnonzero(ours != theirs)  # at most a grazing ray or two
    assert set(timings) == {"pack", "rpc", "unpack"} and all(v >= 0 for v in timings.values())


def test_maxt_active_lanes_and_unsendable_rays(client):
    scene = mi.load_dict({"type": "scene", "quad": {"type": "rectangle"}})  # z = 0, |x|, |y| <= 1
    sid = smi.upload(client, scene)
    nan = float("nan")
    o = mi.Point3f([0, 0, 0, 0, nan, 0], [0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1])
    d = mi.Vector3f([0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [-1, -1, -1, -1, -1, 0])
    maxt = mi.Float([0.5, 2, 2, 0.999, 2, 2])
    active = mi.Bool([True, True, False, True, True, True])
    rays = ray3f(o, d, maxt)
    got = smi.ray_test(client, sid, rays, active).numpy().tolist()
    assert got == [False, True, False, False, False, False]
    assert got == scene.ray_test(rays, active).numpy().tolist()
    for transport in ("shm", "bytes", smi.srdh_transport(client, sid)):  # the native path on each transport, and the hook's
        assert smi.ray_test(client, sid, rays, active, transport=transport).numpy().tolist() == got


def test_the_transports_and_the_hook_give_the_same_answers(client):
    scene = instanced_scene()
    sid = smi.upload(client, scene)
    rays = helpers.rays_through(mi, 30000, seed=4)
    active = mi.Bool(np.random.default_rng(1).random(30000) < 0.6)
    want = smi.ray_test(client, sid, rays, active, transport=smi.srdh_transport(client, sid, tree="sah"), tree="sah").numpy()
    assert 0.05 < want.mean() < 0.95
    for transport in ("shm", "bytes"):
        for batch_rays in (1 << 20, 5000):  # one call, or a stream of batches
            timings = {}
            got = smi.ray_test(client, sid, rays, active, transport=transport, tree="sah", batch_rays=batch_rays, timings=timings)
            assert isinstance(got, mi.Bool) and np.array_equal(got.numpy(), want), (transport, batch_rays)
            assert set(timings) == {"pack", "rpc", "unpack"}
    with pytest.raises(TypeError, match="unknown query option"):
        smi.ray_test(client, sid, rays, transport="shm", threads=2)


def test_the_transport_hook_gets_the_packed_rays():
    seen = []

    def transport(packed):
        seen.append(packed.copy())
        return packed[:, 7] > 1.5

    o = mi.Point3f([1, 2, 3], [4, 5, 6], [7, 8, 9])
    rays = ray3f(o, mi.Vector3f(0, 0, 1), mi.Float([1, 2, 3]))
    got = smi.ray_test(None, "", rays, mi.Bool([True, False, True]), transport=transport).numpy().tolist()
    assert got == [False, False, True]
    assert np.array_equal(seen[0], np.array([[1, 4, 7, 0, 0, 0, 1, 1], [3, 6, 9, 0, 0, 0, 1, 3]], np.float32))


def test_shapes_that_are_not_meshes_are_refused_by_name(client):
    for kind in ("sphere", "disk", "cylinder"):
        scene = mi.load_dict({"type": "scene", "thing": {"type": kind}, "floor": {"type": "rectangle"}})
        with pytest.raises(ValueError, match=f"'thing' is a {kind.capitalize()}"):
            smi.upload(client, scene)


def test_an_instance_of_one_of_two_lookalike_groups_is_refused():
    scene = mi.load_dict({
        "type": "scene",
        "g1": {"type": "shapegroup", "q": {"type": "rectangle"}},
        "g2": {"type": "shapegroup", "q": {"type": "rectangle", "to_world": T().rotate([0, 0, 1], 90)}},
        "i": {"type": "instance", "shapegroup": {"type": "ref", "id": "g1"}},
    })
    with pytest.raises(ValueError, match="2 different shapegroups"):
        smi.scene_triangles(scene)


def test_srdh_direct_checks_its_properties():
    smi.register()
    with pytest.raises(Exception, match="visibility must be"):
        mi.load_dict({"type": "srdh_direct", "visibility": "guess"})
    it = mi.load_dict({"type": "srdh_direct", "emitter_samples": 3, "server": "127.0.0.1:1"})
    assert it.emitter_samples == 3 and it.visibility == "srdh"

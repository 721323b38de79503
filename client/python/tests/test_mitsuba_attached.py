"""srdh.mitsuba in "attached" mode (a srdh.AttachedTracer in this process on a real server's
trees, made from the scene's world-space triangles, uploaded, and kept per scene) with the real
Mitsuba 3 (llvm_ad_rgb): ray_test answering as the service bit for bit on the same version,
before and after a rebuild on the server, Dr.Jit's columns read in place, the traffic reported
to the server, and srdh_direct's images equal pixel for pixel to the service mode's."""

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba", reason="mitsuba not importable (the package's mitsuba extra)", exc_type=ImportError)
dr = pytest.importorskip("drjit", exc_type=ImportError)

import srdh  # noqa: E402
import srdh.mitsuba as smi  # noqa: E402
import helpers  # noqa: E402



@pytest.fixture(scope="module", autouse=True)
def variant():
    mi.set_variant("llvm_ad_rgb")


@pytest.fixture(scope="module")
def client():
    with helpers.server_module().ServerProcess(["--auto-rebuild", "false"]) as s, srdh.Client(s.address) as c:
        yield c


def boxes_scene():
    return helpers.boxes_scene(mi)


def rays_through(n=6000, seed=2):
    return helpers.rays_through(mi, n, seed)


def test_attached_ray_test_is_the_services_on_the_same_version(client):
    scene = boxes_scene()
    rays = rays_through()
    try:
        got = smi.ray_test(scene, rays, mode="attached", client=client, tree="sah")
        tracer = smi.attached_tracer(scene, client)
        assert smi.attached_tracer(scene, client) is tracer  # kept per scene
        sid = tracer.scene_id
        assert sid == srdh.raw_scene_id_of(*smi.scene_triangles(scene))
        for tree in ("auto", "sah", "embree"):
            a = smi.ray_test(scene, rays, mode="attached", client=client, tree=tree).numpy()
            b = smi.ray_test(client, sid, rays, tree=tree).numpy()
            assert np.array_equal(a, b), tree
        assert np.array_equal(got.numpy(), smi.ray_test(client, sid, rays, tree="sah").numpy())
        assert 0 < got.numpy().sum() < dr.width(rays)
        # A rebuild on the server: the new version streams in and answers as the server does.
        client.submit_rays(sid, smi.pack_rays(rays)[1])
        client.rebuild(sid, wait=True)
        assert tracer.wait_for_version(2, 60)
        for tree in ("auto", "srdh", "sah"):
            a = smi.ray_test(scene, rays, mode="attached", client=client, tree=tree).numpy()
            b = smi.ray_test(client, sid, rays, tree=tree).numpy()
            assert np.array_equal(a, b), tree
        tracer.flush()
        attached = client.stats(sid).scenes[0].attached
        assert attached.watchers == 1 and attached.rays_answered >= 7 * dr.width(rays) - 100  # the sendable lanes
    finally:
        smi.forget(scene)


def render(scene, it, spp=4):
    return np.array(mi.render(scene, integrator=it, spp=spp, seed=3))


def test_srdh_direct_images_are_equal_in_attached_and_service_modes(client):
    d = mi.cornell_box()
    # A box filter: each sample lands in one pixel (the Gaussian's atomic splats vary in order).
    d["sensor"]["film"].update({"width": 48, "height": 48, "rfilter": {"type": "box"}})
    scene = mi.load_dict(d)
    try:
        att = smi.integrator(client, mode="attached", emitter_samples=2, precision="fast")
        svc = smi.integrator(client, mode="service", emitter_samples=2, precision="fast")
        assert att.chosen_mode() == "attached" and svc.chosen_mode() == "service"
        a, b = render(scene, att), render(scene, svc)
        assert att.shadow_rays > 0 and att.shadow_rays == svc.shadow_rays
        assert np.array_equal(a, b), (np.argwhere(a != b)[:10], int((a != b).sum()))
        # On the server's SRDH tree after a rebuild, version 2 on both sides.
        tracer = att._tracer(scene)
        sid = tracer.scene_id
        assert svc._scene_id(scene) == sid  # the same triangles: the same scene on the server
        packed = []
        svc.on_shadow_rays = lambda p, l, ans: packed.append(p)
        render(scene, svc, spp=1)
        svc.on_shadow_rays = None
        client.submit_rays(sid, np.concatenate(packed))
        client.rebuild(sid, wait=True)
        assert tracer.wait_for_version(2, 60)
        att.tree = svc.tree = "srdh"
        a, b = render(scene, att), render(scene, svc)
        assert tracer.stats()["version"] == 2
        assert np.array_equal(a, b), (np.argwhere(a != b)[:10], int((a != b).sum()))
    finally:
        smi.forget(scene)

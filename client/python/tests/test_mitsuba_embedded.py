"""srdh.mitsuba in "embedded" mode (a srdh.LocalTracer in this process, made from the scene's
world-space triangles and kept per scene) with the real Mitsuba 3 (llvm_ad_rgb): ray_test
answering as scene.ray_test and as the service bit for bit on the same tree, Dr.Jit's arrays
read in place, inactive and unsendable lanes, the modes chosen, and srdh_direct's images equal
pixel for pixel between the embedded and service modes."""
import os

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
    with helpers.server_module().ServerProcess(["--auto-rebuild", "false", "--sample-traffic", "0"]) as s, srdh.Client(s.address) as c:
        yield c


def boxes_scene():
    return helpers.boxes_scene(mi)


def rays_through(n=6000, seed=2):
    return helpers.rays_through(mi, n, seed)


def test_embedded_ray_test_answers_as_scene_ray_test():
    scene = boxes_scene()
    rays = rays_through()
    theirs = scene.ray_test(rays).numpy()
    timings = {}
    ours = smi.ray_test(scene, rays, timings=timings)
    assert isinstance(ours, mi.Bool)
    ours = ours.numpy()
    assert 0.05 < theirs.mean() < 0.95
    assert (ours != theirs).sum() <= 2, np.flatnonzero(ours != theirs)  # at most a grazing ray or two
    assert set(timings) == {"pack", "trace", "unpack"} and all(v >= 0 for v in timings.values())
    # The tracer is made once per scene and kept.
    assert smi.local_tracer(scene) is smi.local_tracer(scene)
    other = boxes_scene()
    assert smi.local_tracer(other) is not smi.local_tracer(scene)


def test_the_calls_run_on_dr_jits_pool_and_answer_as_on_the_engines_own_threads():
    scene = boxes_scene()
    rays = rays_through(70000, seed=8)  # five blocks of 16,384 rays
    tracer = smi.local_tracer(scene)
    assert tracer is smi.local_tracer(scene, pool="drjit")  # the default in srdh.mitsuba
    own = smi.local_tracer(scene, pool="tbb")
    org, dir, maxt, act = smi.ray_columns(rays)
    for tree in ("embree", "sah"):
        ours = tracer.occluded(org, dir, maxt, tree=tree, sample=False)
        theirs = own.occluded(org, dir, maxt, tree=tree, sample=False)
        assert 0.05 < ours.mean() < 0.95 and np.array_equal(ours, theirs)
    # A Dr.Jit kernel and a call on its pool, from two Python threads at once.
    import threading
    results = []
    worker = threading.Thread(target=lambda: results.append(tracer.occluded(org, dir, maxt, tree="sah", sample=False)))
    worker.start()
    dr.eval(dr.sum(rays.o.x * 2))
    worker.join(60)
    assert len(results) == 1 and np.array_equal(results[0], theirs)
    p, i = smi.scene_triangles(scene)
    with pytest.raises(ValueError, match="pool must be one of"):
        srdh.LocalTracer(p, i, pool="openmp")


def test_dr_jits_workers_park_asleep_and_come_back():
    """PoolPark, which the service mode holds around a call: Dr.Jit's workers, which spin for
    work after a kernel, sleep while it is held, and run kernels again once it is released."""
    import time
    from srdh import _native
    from srdh.local import _pool_library

    x = dr.arange(mi.Float, 1 << 20)

    def cpu_after_a_kernel(park):
        dr.eval(dr.sin(x + 1))
        dr.sync_thread()
        held = _native.PoolPark(_pool_library("drjit")) if park else None
        c0 = time.process_time()
        time.sleep(0.2)
        spent = time.process_time() - c0
        if held is not None:
            held.release()
            held.release()  # a second release is a no-op
        return spent

    if dr.thread_count() < 2:
        pytest.skip("Dr.Jit has no worker threads here (one core)")
    free = sorted(cpu_after_a_kernel(False) for _ in range(3))[1]
    parked = sorted(cpu_after_a_kernel(True) for _ in range(3))[1]
    assert parked < 0.5 * free, (parked, free)
    y = x * 2 + 1  # the pool runs kernels again
    dr.eval(y)
    assert np.array_equal(y.numpy(), np.arange(1 << 20, dtype=np.float32) * 2 + 1)


def test_embedded_equals_the_service_bit_for_bit_on_the_same_tree(client):
    scene = boxes_scene()
    sid = smi.upload(client, scene, precision="fast")
    rays = rays_through(20000, seed=5)
    tracer = smi.local_tracer(scene, learn=False, precision="fast")
    for tree in ("sah", "embree"):
        theirs = smi.ray_test(client, sid, rays, tree=tree, precision="fast").numpy()
        ours = smi.ray_test(scene, rays, tracer=tracer, tree=tree).numpy()
        assert np.array_equal(ours, theirs), tree


def test_dr_jit_columns_are_read_in_place():
    scene = boxes_scene()
    rays = rays_through(3000)
    tracer = smi.local_tracer(scene, learn=False)
    o, d, maxt = rays.o, rays.d, mi.Float(rays.maxt)
    dr.eval(o, d, maxt)
    from srdh import _native
    for v in (o.x, d.z, maxt):  # Dr.Jit's own memory, through DLPack: the address numpy's view of it has
        assert _native._address_of(v) == np.from_dlpack(v).__array_interface__["data"][0]
    out = np.zeros(3000, np.uint8)
    got = tracer.occluded(o, d, maxt, out=out)  # mi.Float columns through DLPack, no numpy round trip
    assert got is out
    assert (out.astype(bool) != scene.ray_test(rays).numpy()).sum() <= 2
    assert np.array_equal(out.astype(bool), smi.ray_test(scene, rays, tracer=tracer).numpy())
    mask = mi.Bool(np.arange(3000) % 2 == 0)
    dr.eval(mask)
    half = tracer.occluded(o, d, maxt, active=mask)
    assert np.array_equal(half[0::2], out[0::2].astype(bool)) and not half[1::2].any()
    with pytest.raises(ValueError, match="float32"):
        tracer.occluded(o, d, mi.Float64(maxt))


def test_embedded_masks_inactive_and_unsendable_lanes():
    scene = mi.load_dict({"type": "scene", "quad": {"type": "rectangle"}})  # z = 0, |x|, |y| <= 1
    nan = float("nan")
    o = mi.Point3f([0, 0, 0, 0, nan, 0, 0], [0, 0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1, 1])
    d = mi.Vector3f([0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [-1, -1, -1, -1, -1, 0, -1])
    maxt = mi.Float([0.5, 2, 2, 0.999, 2, 2, -1])
    active = mi.Bool([True, True, False, True, True, True, True])
    rays = mi.Ray3f(o, d)
    rays.maxt = maxt
    got = smi.ray_test(scene, rays, active).numpy().tolist()
    assert got == [False, True, False, False, False, False, False]  # a negative maxt is not traced
    assert got[:6] == scene.ray_test(rays, active).numpy().tolist()[:6]
    # A scalar direction (width 1) is broadcast to the rays' width.
    r2 = mi.Ray3f(mi.Point3f([0, 0.5, 3], [0, 0.5, 0], [1, 1, 1]), mi.Vector3f(0, 0, -1))
    r2.maxt = mi.Float([2, 2, 2])
    assert smi.ray_test(scene, r2).numpy().tolist() == [True, True, False]
    # The native paths find the lanes to trace as they read the rays (the tracer's skip_invalid,
    # the service's mark_sendable): the same lanes as pack_rays' mask.
    from srdh import _native
    tracer = smi.local_tracer(scene)
    for r, a in ((rays, active), (r2, True)):
        lanes, _ = smi.pack_rays(r, a)
        keep = np.zeros(dr.width(r), bool)
        keep[lanes.numpy()] = True
        o2, d2, m2, act = smi.ray_columns(r, a)
        marks = np.zeros(dr.width(r), np.uint8)
        _native.mark_sendable(*o2, *d2, None, m2, act, marks)
        assert marks.astype(bool).tolist() == keep.tolist()
        if r is rays:
            with pytest.raises(ValueError, match="rays: ray 4: origin is NaN"):
                tracer.occluded(o2, d2, m2, active=act, sample=False)  # without skip_invalid a bad lane is refused
        before = tracer.stats()["rays_answered"]
        got = tracer.occluded(o2, d2, m2, active=act, sample=False, skip_invalid=True)
        assert tracer.stats()["rays_answered"] - before == keep.sum()  # exactly the kept lanes were traced
        assert not got[~keep].any()


def test_the_modes_are_chosen_and_checked(client):
    scene = boxes_scene()
    rays = rays_through(100)
    with pytest.raises(ValueError, match="takes the mi.Scene"):
        smi.ray_test(client, "0" * 64, rays, mode="attached")
    with pytest.raises(ValueError, match="mode must be one of"):
        smi.ray_test(scene, rays, mode="remote")
    with pytest.raises(ValueError, match="takes a client"):
        smi.ray_test(scene, rays, mode="service")
    with pytest.raises(TypeError, match="unknown option"):
        smi.ray_test(scene, rays, kernel="left")
    saved = os.environ.pop("SRDH_SERVER", None)
    try:
        assert smi.integrator().chosen_mode() == "embedded"
        # A server named: attached (the engine here on the server's trees), the faster of the
        # two modes that use a server; a transport named is the service's.
        assert smi.integrator(client).chosen_mode() == "attached"
        with_transport = smi.integrator(client)
        with_transport.transport = smi.srdh_transport(client, "0" * 64)
        assert with_transport.chosen_mode() == "service"
        assert smi.integrator(client, mode="service").chosen_mode() == "service"
        assert smi.integrator(mode="embedded").chosen_mode() == "embedded"
        assert smi.integrator(mode="attached").chosen_mode() == "attached"
    finally:
        if saved is not None:
            os.environ["SRDH_SERVER"] = saved


def render(scene, it, spp=4):
    return np.array(mi.render(scene, integrator=it, spp=spp, seed=3))


def test_srdh_direct_images_are_equal_in_embedded_and_service_modes(client):
    d = mi.cornell_box()
    # A box filter: each sample lands in one pixel. The default (Gaussian) splats samples into
    # neighbours by atomic adds, whose order, and so the float sums, vary from render to render
    # whatever the visibility.
    d["sensor"]["film"].update({"width": 48, "height": 48, "rfilter": {"type": "box"}})
    scene = mi.load_dict(d)
    tracer = smi.local_tracer(scene, learn=False, precision="fast")
    emb = smi.integrator(mode="embedded", emitter_samples=2, tree="sah", precision="fast")
    emb.tracer = tracer
    svc = smi.integrator(client, mode="service", emitter_samples=2, tree="sah", precision="fast")
    base = smi.integrator(visibility="mitsuba", emitter_samples=2)
    a, b, c = render(scene, emb), render(scene, svc), render(scene, base)
    assert emb.shadow_rays > 0 and emb.shadow_rays == svc.shadow_rays
    assert np.array_equal(a, b), (np.argwhere(a != b)[:10], int((a != b).sum()))  # the same tree, the same answers: the same image
    # Service mode by each transport, and through the transport hook (the packed-array path).
    for transport in ("bytes", "shm", smi.srdh_transport(client, smi.upload(client, scene, precision="fast"), tree="sah", precision="fast")):
        other = smi.integrator(client, mode="service", emitter_samples=2, tree="sah", precision="fast")
        other.transport = transport
        assert np.array_equal(a, render(scene, other)) and other.shadow_rays == emb.shadow_rays, transport
    assert a.mean() > 0.01 and np.abs(a - c).mean() < 1e-3  # and Mitsuba's visibility, but for a grazing ray or two

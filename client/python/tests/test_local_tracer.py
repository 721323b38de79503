"""srdh.LocalTracer, the engine in Python's process (srdh._native), against a real srdh-server:
the same answers bit for bit on the same tree (the SAH tree, Embree's, and an SRDH tree rebuilt
on the same rays), columns and (N, 8) rays alike, answers written into the caller's array,
inputs read in place or refused by name, hostile input named, the GIL released while it
traces, and learning by itself."""
import threading
import time

import numpy as np
import pytest

import srdh
from helpers import SERVER, columns, segments, server_module, soup



@pytest.fixture(scope="module")
def client():
    # No automatic rebuild and no sampling of traffic: the server's trees change only when asked.
    with server_module().ServerProcess(["--auto-rebuild", "false", "--sample-traffic", "0"], bin=SERVER) as s, \
            srdh.Client(s.address) as c:
        yield c


@pytest.fixture(scope="module")
def scene(client):
    p, i = soup()
    return p, i, client.upload_mesh(p, i, precision="fast")


def test_the_sah_and_embree_answers_are_the_servers_bit_for_bit(client, scene):
    p, i, sid = scene
    rays = segments()
    with srdh.LocalTracer(p, i, learn=False, threads=2) as t:
        assert t.version == 1
        for tree in ("sah", "embree"):
            for precision in ("fast", "robust"):
                theirs = client.occluded(sid, rays, tree=tree, precision=precision)
                assert 0.1 < theirs.mean() < 0.9
                ours = t.occluded(rays, tree=tree, precision=precision)
                assert ours.dtype == np.bool_ and np.array_equal(ours, theirs), (tree, precision)
                org, dir, maxt = columns(rays)
                assert np.array_equal(t.occluded(org, dir, maxt, tree=tree, precision=precision), theirs), (tree, precision)
        hits, theirs = t.intersect(rays[:2000]), client.intersect(sid, rays[:2000])
        assert np.array_equal(hits["triangle"], theirs["triangle"])
        assert np.array_equal(hits["t"], theirs["t"]) and np.array_equal(hits["uv"], theirs["uv"])
        assert t.stats()["version"] == 1 and t.stats()["rebuilds_done"] == 0  # learn=False: nothing sampled


def test_after_a_rebuild_on_the_same_rays_the_srdh_answers_are_the_servers(client):
    p, i = soup(seed=11)
    sid = client.upload_mesh(p, i, precision="fast")
    train, rays = segments(8192, seed=5), segments(20000, seed=6)
    client.submit_rays(sid, train)
    client.rebuild(sid, wait=True)
    with srdh.LocalTracer(p, i, learn=False, build_threads=1) as t:
        t.submit_rays(train)
        assert t.rebuild(wait=True, timeout_s=300)
        st = t.stats()
        assert st["version"] == 2 and st["rebuilds_done"] == 1, st
        theirs = client.occluded(sid, rays, tree="srdh", precision="fast")
        info = {}
        ours = t.occluded(rays, tree="srdh", info=info)
        assert info["tree"] == "srdh" and info["version"] == 2
        assert np.array_equal(ours, theirs)
        # And each ray's traversal steps on it, the binary counted traversal's.
        _, their_steps = client.occluded(sid, rays[:4000], tree="srdh", layout="binary", want_steps=True, precision="fast")
        steps = np.zeros(4000, np.uint32)
        t.occluded(rays[:4000], tree="srdh", steps=steps)
        assert np.array_equal(steps, their_steps)


def test_columns_with_a_mask_and_tmin_answer_as_the_selected_rays(client, scene):
    p, i, sid = scene
    rays = segments(5000, seed=9)
    rays[:, 3] = np.float32(0.05)
    rng = np.random.default_rng(1)
    active = rng.random(len(rays)) < 0.6
    rays[~active, 4:7] = np.nan  # never read: inactive rays are not checked
    c = np.ascontiguousarray(rays.T)
    out = t_out = np.full(len(rays), 7, np.uint8)
    with srdh.LocalTracer(p, i, learn=False) as t:
        got = t.occluded((c[0], c[1], c[2]), (c[4], c[5], c[6]), c[7], tmin=c[3], active=active, out=out, tree="sah")
    assert got is t_out
    assert set(np.unique(out)) <= {0, 1} and not out[~active].any()
    theirs = client.occluded(sid, rays[active], tree="sah", precision="fast")
    assert np.array_equal(out[active].astype(bool), theirs)


def test_out_is_the_callers_array_written_in_place():
    p, i = soup(500)
    rays = segments(3000)
    org, dir, maxt = columns(rays)
    with srdh.LocalTracer(p, i, learn=False) as t:
        want = t.occluded(rays)
        for dtype in (np.uint8, np.bool_):
            buf = np.full(len(rays) + 10, 9, dtype)
            view = buf[5:-5]  # a contiguous view: written through into buf
            assert t.occluded(org, dir, maxt, out=view) is view
            assert np.array_equal(buf[5:-5].astype(bool), want)
            assert (buf[:5] == dtype(9)).all() and (buf[-5:] == dtype(9)).all()
        # The (3, N) form: rows of one C-contiguous array, read where they lie.
        o3 = np.ascontiguousarray(rays[:, 0:3].T)
        d3 = np.ascontiguousarray(rays[:, 4:7].T)
        assert np.array_equal(t.occluded(o3, d3, maxt), want)
        # A read-only input is read, not copied or refused.
        ro = rays.copy()
        ro.setflags(write=False)
        assert np.array_equal(t.occluded(ro), want)


def test_inputs_are_read_where_they_lie():
    from srdh import _native

    rays = segments(100)
    org, dir, maxt = columns(rays)
    for a in (rays, org[0], maxt, rays[10:20], np.ones(5, np.bool_)):
        assert _native._address_of(a) == a.__array_interface__["data"][0]  # the array's own memory, not a copy


def test_wrong_dtype_and_strided_inputs_are_refused_by_name():
    p, i = soup(500)
    rays = segments(1000)
    org, dir, maxt = columns(rays)
    with srdh.LocalTracer(p, i, learn=False) as t:
        with pytest.raises(ValueError, match=r"maxt: a float64 array.*must be float32"):
            t.occluded(org, dir, maxt.astype(np.float64))
        strided = np.ascontiguousarray(np.repeat(org[0], 2))[::2]
        with pytest.raises(ValueError, match=r"org x: not contiguous"):
            t.occluded((strided, org[1], org[2]), dir, maxt)
        with pytest.raises(ValueError, match=r"shape \(1000, 3\)"):
            t.occluded(rays[:, 0:3], dir, maxt)
        with pytest.raises(ValueError, match=r"out: a float32 array"):
            t.occluded(org, dir, maxt, out=np.zeros(1000, np.float32))
        with pytest.raises(ValueError, match=r"out: 999 elements for 1000 rays"):
            t.occluded(org, dir, maxt, out=np.zeros(999, np.bool_))
        with pytest.raises(ValueError, match=r"out: not contiguous"):
            t.occluded(org, dir, maxt, out=np.zeros(2000, np.bool_)[::2])
        with pytest.raises(ValueError, match=r"active: a int64 array"):
            t.occluded(org, dir, maxt, active=np.ones(1000, np.int64))
        with pytest.raises(ValueError, match=r"rays: the last dimension is 7, not 8"):
            t.occluded(np.zeros((10, 7), np.float32))
        with pytest.raises(ValueError, match=r"rays: not contiguous"):
            t.occluded(np.zeros((10, 16), np.float32)[:, :8])
        with pytest.raises(ValueError, match=r"tree: 'best' is not one of"):
            t.occluded(rays, tree="best")
        with pytest.raises(ValueError, match=r"precision: 'exact' is not one of"):
            t.occluded(rays, precision="exact")


def test_hostile_rays_and_scenes_are_named():
    p, i = soup(500)
    rays = segments(1000)
    with srdh.LocalTracer(p, i, learn=False) as t:
        bad = rays.copy()
        bad[3, 4:7] = 0
        with pytest.raises(ValueError, match=r"ray 3: direction is zero"):
            t.occluded(bad)
        bad = rays.copy()
        bad[17, 1] = np.nan
        with pytest.raises(ValueError, match=r"ray 17: origin is NaN"):
            t.occluded(bad)
        org, dir, maxt = columns(rays)
        m = maxt.copy()
        m[250] = np.nan
        active = np.ones(1000, np.bool_)
        active[:100] = False
        with pytest.raises(ValueError, match=r"ray 250: tmin or tmax is NaN"):  # the caller's index, past the inactive ones
            t.occluded(org, dir, m, active=active)
        with pytest.raises(ValueError, match=r"org_y: 999 values for 1000 rays"):
            t.occluded((org[0], org[1][:999], org[2]), dir, maxt)
        with pytest.raises(ValueError, match=r"active: 10 flags for 1000 rays"):
            t.occluded(org, dir, maxt, active=np.ones(10, np.bool_))
        with pytest.raises(ValueError, match=r"ray 5: tmin is negative"):
            neg = rays.copy()
            neg[5, 3] = -1
            t.submit_rays(neg)
    with pytest.raises(ValueError, match=rf"triangle 0 uses vertex {len(p)} but there are only {len(p)} vertices"):
        srdh.LocalTracer(p, np.array([[0, 1, len(p)]], np.uint32))
    with pytest.raises(ValueError, match=r"negative"):
        srdh.LocalTracer(p, np.array([[0, 1, -2]], np.int64))
    q = p.copy()
    q[4, 2] = np.inf
    with pytest.raises(ValueError, match=r"NaN or infinite|infinite|finite"):
        srdh.LocalTracer(q, i)
    with pytest.raises(ValueError, match=r"positions: 10 floats"):
        srdh.LocalTracer(np.zeros(10, np.float32), i)
    with pytest.raises(ValueError, match=r"threads: 0 is below 1"):
        srdh.LocalTracer(p, i, threads=0)
    with pytest.raises(ValueError, match=r"sample_share: 2 is not in"):
        srdh.LocalTracer(p, i, sample_share=2.0)
    with srdh.LocalTracer(p, i, learn=False) as t:
        with pytest.raises(RuntimeError, match=r"FAILED_PRECONDITION"):
            t.rebuild()  # no rays held


def test_the_gil_is_released_while_it_traces():
    p, i = soup(3000)
    rays = segments(1 << 21, seed=4)  # about a second on one thread
    beats, span, done = [], {}, threading.Event()

    def heartbeat():
        while not done.is_set():
            beats.append(time.perf_counter())
            time.sleep(0.001)

    with srdh.LocalTracer(p, i, learn=False, threads=1) as t:
        t.occluded(rays[:1000])  # warm
        hb = threading.Thread(target=heartbeat)
        hb.start()
        try:
            span["start"] = time.perf_counter()
            t.occluded(rays, tree="sah", sample=False)
            span["end"] = time.perf_counter()
        finally:
            done.set()
            hb.join()
    lo, hi = span["start"] + 0.02, span["end"] - 0.02
    assert hi - lo > 0.1, "the call was too short to tell"
    inside = sum(lo < b < hi for b in beats)
    # The heartbeat thread runs Python code during the call: with the GIL held it could not.
    assert inside >= 5, (inside, hi - lo)


def test_it_learns_by_itself():
    p, i = soup(3000)
    with srdh.LocalTracer(p, i, sample_share=0.5, min_rebuild_rays=4096, build_threads=1) as t:
        assert t.stats()["version"] == 1 and t.stats()["tree"] == "embree"
        for seed in range(4):
            t.occluded(segments(4096, seed=20 + seed))
        assert t.wait_for_rebuild(300)
        st = t.stats()
        assert st["rays_sampled"] >= 4096 and st["rebuilds_done"] == 1 and st["rebuilds_failed"] == 0, st
        assert st["version"] == 2 and t.version == 2
        assert st["tree"] in ("srdh", "sah", "embree") and st["bytes_held"] > 0
        # Answers on the learned tree are still the SAH tree's and Embree's.
        rays = segments(20000, seed=99)
        assert np.array_equal(t.occluded(rays, tree="srdh"), t.occluded(rays, tree="sah"))

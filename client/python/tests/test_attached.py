"""srdh.AttachedTracer, the engine in Python's process on a real srdh-server's trees: the
server's Occluded answers bit for bit per tree before and after a rebuild on the server
(wait_for_version), columns and (N, 8) rays, answers in the caller's array; the server's
GetStats showing this process's traffic; another copy of the scene and an unknown scene refused
at attach; the server killed (answers go on, connected false, the flush fails and keeps its
rays) and restarted on the same data directory and port (reconnected, later versions streamed
in); a damaged bundle refused with last_error while the last good version answers (a scripted
WatchTree relaying the real server's bundles); close and the context manager."""
import signal
import threading
import time
from concurrent import futures

import grpc
import numpy as np
import pytest

import srdh
from helpers import SERVER, columns, segments, server_module, soup
from srdh.v1 import srdh_pb2 as pb
from srdh.v1 import srdh_pb2_grpc as pb_grpc

TREES = ("auto", "srdh", "sah", "embree")


ServerProcess = server_module().ServerProcess


def wait_until(cond, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"{what}: not within {timeout} s")


def same_as_server(t, client, sid, rays, trees=TREES):
    for tree in trees:
        mine = t.occluded(rays, tree=tree, sample=False)
        theirs = client.occluded(sid, rays, tree=tree)
        assert np.array_equal(mine, theirs), (tree, int((mine != theirs).sum()))


@pytest.fixture(scope="module")
def server():
    # No automatic rebuild: the server's trees change only when a test asks.
    with ServerProcess(["--auto-rebuild", "false"], bin=SERVER) as s:
        yield s


@pytest.fixture(scope="module")
def client(server):
    with srdh.Client(server.address) as c:
        yield c


@pytest.fixture(scope="module")
def scene(client):
    p, i = soup()
    return p, i, client.upload_mesh(p, i, precision="fast")


def test_the_answers_are_the_servers_bit_for_bit_before_and_after_a_rebuild(server, client):
    p, i = soup(2500, seed=11)
    sid = client.upload_mesh(p, i, precision="fast")
    rays = segments(20000, seed=5)
    with srdh.AttachedTracer(server.address, sid, p, i, threads=2) as t:
        st = t.stats()
        assert st["version"] == 1 and st["connected"] and st["versions_received"] == 1 and st["bundles_refused"] == 0
        same_as_server(t, client, sid, rays, trees=("auto", "sah", "embree"))
        # Columns, a mask and tmin, into the caller's uint8 array, as LocalTracer's.
        org, dir, maxt = columns(rays)
        active = (np.arange(len(rays)) % 3 != 0).astype(np.uint8)
        tmin = np.full(len(rays), 0.05, np.float32)
        out = np.full(len(rays), 7, np.uint8)
        info = {}
        got = t.occluded(org, dir, maxt, tmin=tmin, active=active, out=out, tree="sah", info=info)
        assert got is out and info["version"] == 1 and info["tree"] == "sah"
        sel = rays[active == 1].copy()
        sel[:, 3] = 0.05
        assert not out[active == 0].any()
        assert np.array_equal(out[active == 1].astype(bool), client.occluded(sid, sel, tree="sah"))
        # The server learns and rebuilds; the new version streams in and answers as the server's.
        client.submit_rays(sid, rays)
        client.rebuild(sid, wait=True)
        assert t.wait_for_version(2, 60)
        assert t.version == 2 and t.stats()["versions_received"] == 2
        same_as_server(t, client, sid, rays)
        same_as_server(t, client, sid, segments(5000, seed=9))
        assert not t.wait_for_version(3, 0.2)
        hits, theirs = t.intersect(rays[:2000]), client.intersect(sid, rays[:2000])
        assert np.array_equal(hits["t"], theirs["t"]) and np.array_equal(hits["triangle"], theirs["triangle"])


def test_the_servers_stats_show_this_processs_traffic(server, client, scene):
    p, i, sid = scene
    rays = segments(8000, seed=21)
    with srdh.AttachedTracer(server.address, sid, p, i, sample_share=0.25, report_every=60) as t:
        a = client.stats(sid).scenes[0].attached
        assert a.watchers >= 1 and a.bundles_sent >= 1
        for _ in range(3):
            t.occluded(rays)
        st = t.stats()
        assert st["queued_rays"] > 0 and st["calls"] == 3 and st["rays_answered"] == 3 * len(rays)
        t.flush()
        st = t.stats()
        assert st["queued_rays"] == 0 and st["reports"] == 1 and st["rays_reported"] == 3 * len(rays) and st["rays_sent"] > 0
        b = client.stats(sid).scenes[0].attached
        assert b.rays_answered - a.rays_answered == 3 * len(rays)
        assert b.batches - a.batches == 3 and b.reports - a.reports == 1
        assert b.rays_sampled - a.rays_sampled == st["rays_sent"]
        assert st["bytes_held"] > 0 and st["last_error"] == ""
    # close() reported once more, and the watch ended.
    t.close()
    wait_until(lambda: client.stats(sid).scenes[0].attached.watchers == a.watchers - 1, what="the watch ended")


def test_a_scene_that_differs_from_the_servers_is_refused_at_attach(server, scene):
    p, i, sid = scene
    moved = p.copy()
    moved[0, 0] += 1e-3
    with pytest.raises(srdh.Error) as e:
        srdh.AttachedTracer(server.address, sid, moved, i, first_tree_timeout=30)
    assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION and "another copy of the scene" in str(e.value)
    with pytest.raises(srdh.Error) as e:
        srdh.AttachedTracer(server.address, "0" * 64, p, i, first_tree_timeout=30)
    assert e.value.code == grpc.StatusCode.NOT_FOUND
    with pytest.raises(ValueError, match="lengths not multiples of 3|positions"):
        srdh.AttachedTracer(server.address, sid, p.ravel()[:-1], i)


def test_no_server_is_unavailable_after_first_tree_timeout():
    p, i = soup(100)
    t0 = time.monotonic()
    with pytest.raises(srdh.Error) as e:
        srdh.AttachedTracer("127.0.0.1:1", "0" * 64, p, i, first_tree_timeout=0.5)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE and "within 0.5 s" in str(e.value)
    assert time.monotonic() - t0 < 10


def test_the_server_killed_and_restarted_on_the_same_port(tmp_path):
    p, i = soup(2000, seed=13)
    rays = segments(10000, seed=17)
    s = ServerProcess(["--auto-rebuild", "false"], directory=str(tmp_path), bin=SERVER)
    try:
        with srdh.Client(s.address) as c:
            sid = c.upload_mesh(p, i, precision="fast")
            c.submit_rays(sid, rays)
            c.rebuild(sid, wait=True)
            before = {tree: c.occluded(sid, rays, tree=tree) for tree in TREES}
        t = srdh.AttachedTracer(s.address, sid, p, i, backoff_min=0.05, backoff_max=0.4, report_every=60)
        with t:
            assert t.version == 2
            port = s.port
            s.stop(signal.SIGKILL)
            wait_until(lambda: not t.stats()["connected"], what="connected turned false")
            # It answers on its last tree, as the server did.
            for tree in TREES:
                assert np.array_equal(t.occluded(rays, tree=tree), before[tree]), tree
            with pytest.raises(srdh.Error):
                t.flush()
            st = t.stats()
            assert st["queued_rays"] > 0 and st["reports_failed"] == 1 and st["last_error"].startswith("report: ")
            time.sleep(1.0)
            assert t.stats()["reconnects"] >= 2  # tried again, backing off
            # Back on the same data directory and port: the watch reopens by itself.
            s.listen = f"127.0.0.1:{port}"
            s.start()
            wait_until(lambda: t.stats()["connected"], timeout=30, what="reconnected")
            assert t.version == 2
            t.flush()  # the rays kept while it was away
            assert t.stats()["queued_rays"] == 0
            with srdh.Client(s.address) as c:
                assert c.stats(sid).scenes[0].attached.rays_answered >= 4 * len(rays)
                c.submit_rays(sid, segments(10000, seed=19))
                c.rebuild(sid, wait=True)
                assert t.wait_for_version(3, 60)
                same_as_server(t, c, sid, rays)
    finally:
        s.close()


class _ScriptedWatch(pb_grpc.SrdhServicer):
    """WatchTree sending the chunks it is given (then holding the stream open); ReportTraffic
    taking everything."""

    def __init__(self, updates):
        self.updates = updates
        self.reports = []

    def WatchTree(self, request, context):
        context.send_initial_metadata((("srdh-watch", "1"),))
        for u in self.updates:
            if u.version > request.after_version:
                yield u
        while context.is_active():
            time.sleep(0.05)

    def ReportTraffic(self, request, context):
        self.reports.append(request)
        return pb.ReportTrafficResponse(rays_accepted=len(request.sampled_rays) // 32, version=1)


def _bundles(client, sid, versions):
    """The real server's TreeUpdate chunks for `versions` (each as sent)."""
    call = client._stub.WatchTree(pb.WatchTreeRequest(scene_id=sid))
    got, seen = [], set()
    try:
        for m in call:
            got.append(m)
            if m.last:
                seen.add(m.version)
                if seen >= set(versions):
                    break
    finally:
        call.cancel()
    return got


def test_a_damaged_bundle_is_refused_and_the_last_good_tree_answers(client):
    p, i = soup(1500, seed=23)
    sid = client.upload_mesh(p, i, precision="fast")
    rays = segments(8000, seed=29)
    v1 = _bundles(client, sid, [1])
    v1_answers = {tree: client.occluded(sid, rays, tree=tree) for tree in ("auto", "sah", "embree")}
    client.submit_rays(sid, rays)
    client.rebuild(sid, wait=True)
    v2 = _bundles(client, sid, [2])
    assert all(m.version == 2 for m in v2)
    damaged = []
    for m in v2:
        d = pb.TreeUpdate()
        d.CopyFrom(m)
        if m.offset == 0:
            data = bytearray(m.data)
            data[len(data) // 2] ^= 0x40
            d.data = bytes(data)
        damaged.append(d)
    servicer = _ScriptedWatch(v1 + damaged)
    fake = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb_grpc.add_SrdhServicer_to_server(servicer, fake)
    port = fake.add_insecure_port("127.0.0.1:0")
    fake.start()
    try:
        with srdh.AttachedTracer(f"127.0.0.1:{port}", sid, p, i, report_every=60) as t:
            wait_until(lambda: t.stats()["bundles_refused"] == 1, what="the damaged bundle refused")
            st = t.stats()
            assert st["version"] == 1 and st["server_version"] == 2 and st["versions_received"] == 1 and st["connected"]
            assert "version 2 refused, version 1 answers on" in st["last_error"], st["last_error"]
            for tree, want in v1_answers.items():
                assert np.array_equal(t.occluded(rays, tree=tree), want), tree
            t.flush()
            assert servicer.reports and servicer.reports[-1].scene_id == sid and servicer.reports[-1].version == 1
    finally:
        fake.stop(0)


def test_close_and_the_gil(server, scene):
    p, i, sid = scene
    rays = segments(1 << 20, seed=31)
    beats, span, done = [], {}, threading.Event()

    def heartbeat():
        while not done.is_set():
            beats.append(time.perf_counter())
            time.sleep(0.001)

    with srdh.AttachedTracer(server.address, sid, p, i, learn=False) as t:
        t.occluded(rays[:1000])
        assert srdh._native._address_of(rays) == rays.__array_interface__["data"][0]
        hb = threading.Thread(target=heartbeat)
        hb.start()
        try:
            span["start"] = time.perf_counter()
            t.occluded(rays, tree="sah")
            span["end"] = time.perf_counter()
        finally:
            done.set()
            hb.join()
        assert t.stats()["queued_rays"] == 0  # learn=False: nothing sampled
    lo, hi = span["start"] + 0.02, span["end"] - 0.02
    if hi - lo > 0.1:
        assert sum(lo < b < hi for b in beats) >= 5
    with pytest.raises(ValueError, match="closed"):
        t.occluded(rays[:10])
    t.close()  # twice: nothing more

"""The local transports against real servers (started here, in a temporary directory): a unix
socket (mode, tokens as on TCP), and shared-memory batches (sealed memfds registered with
RegisterRegion): answers identical to the bytes path, every refusal named, regions unmapped
on unregister, on a client's kill -9 and at shutdown, and a client that rewrites or tries to
truncate its memory mid-query does not hurt the server."""
import fcntl
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time

import grpc
import numpy as np
import pytest

import srdh
from srdh.shm import BATCH_OFFSET, DOORBELL_BYTES, hand_over
from srdh.v1 import srdh_pb2 as pb

from helpers import server_module

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
SERVER = os.environ.get("SRDH_SERVER_BIN", os.path.join(ROOT, "build", "server", "srdh-server"))
SCENES = os.environ.get("SRDH_BUNDLED_SCENES", os.path.join(ROOT, "build", "bundled-scenes"))
ROOM = os.path.join(SCENES, "room")
WRITE, WRITE2, QUERY = "write-token-local-0001", "write-token-local-0002", "query-token-local-0001"


ServerProcess = server_module().ServerProcess


def view_rays(n=4000, seed=1):
    with open(os.path.join(ROOM, "view.json")) as f:
        cam = json.load(f)["camera"]
    eye, target = np.array(cam["eye"], dtype=np.float32), np.array(cam["target"], dtype=np.float32)
    rng = np.random.default_rng(seed)
    ends = target + rng.uniform(-1.0, 1.0, size=(n, 3)).astype(np.float32) * np.linalg.norm(target - eye)
    rays = np.zeros((n, 8), dtype=np.float32)
    rays[:, 0:3] = eye
    rays[:, 4:7] = ends - eye
    rays[:, 7] = 1.0
    return rays


def maps_of(pid):
    with open(f"/proc/{pid}/maps") as f:
        return f.read()


def wait_unmapped(pid, name, seconds):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if name not in maps_of(pid):
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def tmp():
    with tempfile.TemporaryDirectory(prefix="srdh-local-") as d:
        yield d


@pytest.fixture(scope="module")
def unix_server(tmp):
    d = os.path.join(tmp, "unix")
    os.makedirs(d)
    with ServerProcess(["--auto-rebuild", "false", "--shm-max-regions", "4", "--shm-max-mib", "64"], directory=d, bin=SERVER,
                       listen=f"unix:{d}/srdh.sock") as s:
        with srdh.Client(s.address, transport="bytes") as c:
            s.scene = c.upload(ROOM)
        yield s


class RawRegion:
    """A RegisterRegion stream held open by hand: `size` asked for, then the memfd `fd` handed
    over the socket the server names (as srdh.shm does). `first` replaces the first message."""

    def __init__(self, client, fd, size, first=None):
        self.done = threading.Event()
        req = first or pb.RegisterRegionRequest(size=size)

        def requests():
            yield req
            self.done.wait()

        self.call = client._stub.RegisterRegion(requests(), metadata=client._metadata, timeout=30)
        try:
            offer = next(self.call)
            hand_over(offer.handoff_socket, offer.handoff_nonce, fd)
            self.id = next(self.call).region_id
        except (grpc.RpcError, srdh.Error):
            self.done.set()
            self.call.cancel()
            raise

    def close(self):
        self.done.set()
        for _ in self.call:
            pass


def sealed_memfd(size, seals=None):
    import fcntl
    fd = os.memfd_create("srdh-test", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
    os.ftruncate(fd, size)
    if seals is None:
        seals = fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW
    if seals:
        fcntl.fcntl(fd, fcntl.F_ADD_SEALS, seals)
    return fd


def test_unix_socket_is_0600_and_answers(unix_server):
    path = unix_server.listen[len("unix:"):]
    st = os.lstat(path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o600
    with srdh.Client(unix_server.address, transport="bytes") as c:
        assert c.scene(unix_server.scene).triangles > 0
        assert c.last_transport is None


def test_shm_answers_equal_bytes_on_a_unix_socket(unix_server):
    rays = view_rays(5000)
    with srdh.Client(unix_server.address, transport="bytes") as b, srdh.Client(unix_server.address, transport="shm") as s:
        want = b.occluded(unix_server.scene, rays)
        assert b.last_transport == "bytes"
        got = s.occluded(unix_server.scene, rays)
        assert s.last_transport == "shm"
        assert want.any() and not want.all()
        np.testing.assert_array_equal(got, want)
        # Steps come in the response as before.
        _, steps_b = b.occluded(unix_server.scene, rays, tree="sah", layout="binary", want_steps=True)
        _, steps_s = s.occluded(unix_server.scene, rays, tree="sah", layout="binary", want_steps=True)
        np.testing.assert_array_equal(steps_s, steps_b)
        # Streamed, several slots in flight, a last partial batch; the region grows for larger batches.
        many = view_rays(20000, seed=3)
        np.testing.assert_array_equal(s.occluded_stream(unix_server.scene, many, batch_rays=3000, in_flight=3),
                                      b.occluded_stream(unix_server.scene, many, batch_rays=3000, in_flight=3))
        assert s.last_transport == "shm"
        big = view_rays(70000, seed=4)
        np.testing.assert_array_equal(s.occluded(unix_server.scene, big), b.occluded(unix_server.scene, big))
        assert s._region.size >= 70000 * 32
        stats = s.stats()
        assert stats.shm.regions == 1 and stats.shm.bytes == s._region.size


def test_auto_uses_shm_on_loopback_and_falls_back_when_off(tmp):
    d = os.path.join(tmp, "loopback")
    os.makedirs(d)
    rays = view_rays(3000)
    with ServerProcess(["--auto-rebuild", "false"], directory=d, bin=SERVER) as s:
        with srdh.Client(s.address) as c:
            sid = c.upload(ROOM)
            got = c.occluded(sid, rays)
            assert c.last_transport == "shm"
            np.testing.assert_array_equal(got, c.occluded(sid, rays, transport="bytes"))
    d2 = os.path.join(tmp, "shm-off")
    os.makedirs(d2)
    with ServerProcess(["--auto-rebuild", "false", "--shared-memory", "false"], directory=d2, bin=SERVER) as s:
        with srdh.Client(s.address) as c:
            sid = c.upload(ROOM)
            c.occluded(sid, rays)
            assert c.last_transport == "bytes"  # auto fell back
        with srdh.Client(s.address, transport="shm") as c:
            with pytest.raises(srdh.Error) as e:
                c.occluded(sid, rays)  # forced: an error, not a silent fallback
            assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION and "--shared-memory false" in e.value.message


def refused_registration(c, fd, size, code, words, first=None):
    """RegisterRegion of `fd` refused with `code`, its message holding `words`."""
    with pytest.raises((grpc.RpcError, srdh.Error)) as e:
        RawRegion(c, fd, size, first).close()
    got = (e.value.code(), e.value.details()) if isinstance(e.value, grpc.RpcError) else (e.value.code, str(e.value))
    assert got[0] == code, got
    assert words in got[1], got


def test_refusals_name_what_was_wrong(unix_server):
    with srdh.Client(unix_server.address, transport="bytes") as c:
        me = os.getpid()
        unsealed = sealed_memfd(1 << 16, seals=0)
        refused_registration(c, unsealed, 1 << 16, grpc.StatusCode.FAILED_PRECONDITION, "not sealed against shrinking")
        fd = sealed_memfd(1 << 16)
        refused_registration(c, fd, (1 << 16) + 4096, grpc.StatusCode.FAILED_PRECONDITION, "size mismatch")
        refused_registration(c, fd, 65 << 20, grpc.StatusCode.RESOURCE_EXHAUSTED, "--shm-max-mib")
        # A pid and descriptor named (the server would open /proc/PID/fd/FD): refused, whoever's.
        refused_registration(c, fd, 1 << 16, grpc.StatusCode.INVALID_ARGUMENT, "pid and fd are not accepted",
                             first=pb.RegisterRegionRequest(pid=me, fd=fd, size=1 << 16))
        refused_registration(c, fd, 0, grpc.StatusCode.INVALID_ARGUMENT, "size 0")
        # Nothing about other processes comes back: a live pid and a pid that cannot exist read the same.
        msgs = set()
        for pid in (1, 4194304 + 12345):
            with pytest.raises(grpc.RpcError) as e:
                RawRegion(c, fd, 1 << 16, first=pb.RegisterRegionRequest(pid=pid, fd=3, size=1 << 16))
            msgs.add((e.value.code(), e.value.details()))
        assert len(msgs) == 1, msgs
        with open(os.path.join(ROOM, "view.json"), "rb") as f:  # a regular file, not a memfd
            refused_registration(c, f.fileno(), os.fstat(f.fileno()).st_size, grpc.StatusCode.FAILED_PRECONDITION, "not a memfd")
        for x in (unsealed, fd):
            os.close(x)


def test_the_handoff_socket_refuses_a_wrong_nonce_and_a_missing_descriptor(unix_server):
    with srdh.Client(unix_server.address, transport="bytes") as c:
        fd = sealed_memfd(1 << 16)
        pending = c._stub.RegisterRegion(iter([pb.RegisterRegionRequest(size=4096)]), metadata=c._metadata, timeout=30)
        try:
            offer = next(pending)
            assert offer.handoff_socket.startswith("@srdh-handoff-") and len(offer.handoff_nonce) == 32
            with pytest.raises(srdh.Error) as e:
                hand_over(offer.handoff_socket, "0" * 32, fd)
            assert "unknown or spent nonce" in str(e.value)
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as raw:
                raw.settimeout(5)
                raw.connect("\0" + offer.handoff_socket[1:])
                raw.sendall(offer.handoff_nonce.encode())  # the right nonce, no descriptor
                assert "carries 0 descriptors" in raw.recv(512).decode()
        finally:
            pending.cancel()
            os.close(fd)


def test_batches_outside_a_region_and_regions_past_the_bound_are_refused(unix_server):
    with srdh.Client(unix_server.address, transport="bytes") as c:
        fd = sealed_memfd(1 << 16)
        r = RawRegion(c, fd, 1 << 16)
        try:
            req = lambda **kw: pb.OccludedRequest(scene_id=unix_server.scene, shm=pb.SharedBatch(region_id=r.id, **kw))  # noqa: E731
            cases = [
                (dict(rays_offset=0, ray_count=2049, answers_offset=0), grpc.StatusCode.OUT_OF_RANGE),  # 2049 * 32 > 65536
                (dict(rays_offset=65536 - 31, ray_count=1, answers_offset=0), grpc.StatusCode.OUT_OF_RANGE),
                (dict(rays_offset=2**64 - 1, ray_count=1, answers_offset=0), grpc.StatusCode.OUT_OF_RANGE),
                (dict(rays_offset=32, ray_count=2**59, answers_offset=0), grpc.StatusCode.OUT_OF_RANGE),  # 32 * count wraps
                (dict(rays_offset=0, ray_count=8, answers_offset=65536), grpc.StatusCode.OUT_OF_RANGE),
                (dict(rays_offset=0, ray_count=8, answers_offset=2**64 - 1), grpc.StatusCode.OUT_OF_RANGE),
            ]
            for kw, code in cases:
                with pytest.raises(grpc.RpcError) as e:
                    c._stub.Occluded(req(**kw), timeout=30)
                assert e.value.code() == code, (kw, e.value.details())
                assert "do not lie within region" in e.value.details()
            # Zeroed memory is 1 ray of tmin 0 = tmax 0 with a zero direction: named, not crashed.
            with pytest.raises(grpc.RpcError) as e:
                c._stub.Occluded(req(rays_offset=0, ray_count=1, answers_offset=64), timeout=30)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            with pytest.raises(grpc.RpcError) as e:
                c._stub.Occluded(pb.OccludedRequest(scene_id=unix_server.scene, rays=b"\0" * 32,
                                                    shm=pb.SharedBatch(region_id=r.id, ray_count=1)), timeout=30)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "one way" in e.value.details()
            with pytest.raises(grpc.RpcError) as e:
                c._stub.Occluded(pb.OccludedRequest(scene_id=unix_server.scene, shm=pb.SharedBatch(region_id="r-unknown", ray_count=1)),
                                 timeout=30)
            assert e.value.code() == grpc.StatusCode.NOT_FOUND
            # Too many regions: this server maps at most 4.
            extra = []
            with pytest.raises(grpc.RpcError) as e:
                for _ in range(4):
                    extra.append(RawRegion(c, sealed_memfd(4096), 4096))
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "--shm-max-regions" in e.value.details()
            assert len(extra) == 3
            for x in extra:
                x.close()
        finally:
            r.close()
        os.close(fd)


def test_a_memfd_shrunk_and_sealed_during_its_registration_is_never_mapped(unix_server):
    """The seals are read before the size: a client that hands over an unsealed 1 MiB memfd,
    then shrinks it to 4 KiB and seals it, is refused whichever check the change meets, so the
    server never maps past the file's end (where its next answer write would raise SIGBUS)."""
    with srdh.Client(unix_server.address, transport="bytes") as c:
        registered = []
        for i in range(40):
            fd = os.memfd_create("srdh-race", os.MFD_ALLOW_SEALING)
            os.ftruncate(fd, 1 << 20)
            out = __import__("queue").Queue()
            out.put(pb.RegisterRegionRequest(size=1 << 20))

            def requests():
                while (m := out.get()) is not None:
                    yield m

            call = c._stub.RegisterRegion(requests(), metadata=c._metadata, timeout=30)
            try:
                offer = next(call)
                hand_over(offer.handoff_socket, offer.handoff_nonce, fd)
                if i % 2:
                    time.sleep(0.0005 * (i % 7))
                os.ftruncate(fd, 4096)
                fcntl.fcntl(fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK)
                try:
                    rid = next(call).region_id
                    registered.append(rid)
                    req = pb.OccludedRequest(scene_id=unix_server.scene,
                                             shm=pb.SharedBatch(region_id=rid, rays_offset=0, ray_count=1, answers_offset=(1 << 20) - 1))
                    with pytest.raises(grpc.RpcError):
                        c._stub.Occluded(req, timeout=30)
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.FAILED_PRECONDITION, e.details()
                    assert "not sealed" in e.details() or "size mismatch" in e.details(), e.details()
            finally:
                out.put(None)
                call.cancel()
                os.close(fd)
        assert unix_server.process.poll() is None, "the server died (a mapping past the end of a shrunk memfd)"
        assert registered == [], "a memfd that shrank before it was sealed was registered"


def test_unregister_unmaps_and_the_region_cannot_shrink(unix_server):
    pid = unix_server.pid
    with srdh.Client(unix_server.address, transport="shm") as c:
        rays = view_rays(2000)
        c.occluded(unix_server.scene, rays)
        region = c._region
        assert f"/memfd:{region.name}" in maps_of(pid)
        with pytest.raises(OSError):  # sealed: the creator cannot shrink it under the server
            os.ftruncate(region.fd, 4096)
        # A client rewriting its memory during queries: answers or INVALID_ARGUMENT, never a crash.
        stop = threading.Event()

        def scribble():
            rng = np.random.default_rng(5)
            while not stop.is_set():
                region.view[at:at + 32 * 2000] = rng.integers(0, 256, 32 * 2000, dtype=np.uint8)

        at = BATCH_OFFSET
        t = threading.Thread(target=scribble)
        t.start()
        try:
            for _ in range(30):
                req = pb.OccludedRequest(scene_id=unix_server.scene, shm=pb.SharedBatch(region_id=region.id, rays_offset=at, ray_count=2000,
                                                                                       answers_offset=at + 32 * 2000))
                try:
                    c._stub.Occluded(req, timeout=30)
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e.details()
        finally:
            stop.set()
            t.join()
        np.testing.assert_array_equal(c.occluded(unix_server.scene, rays), c.occluded(unix_server.scene, rays, transport="bytes"))
        name = region.name
    assert wait_unmapped(pid, f"/memfd:{name}", 2.0), "the region is still mapped after close()"
    with srdh.Client(unix_server.address) as c:
        assert c.stats().shm.regions == 0


KILLED_CLIENT = r"""
import sys, time
import numpy as np
import srdh
c = srdh.Client(sys.argv[1], transport="shm")
rays = np.zeros((16, 8), np.float32); rays[:, 4] = 1; rays[:, 7] = 1
c.occluded(sys.argv[2], rays)
assert c._region._bound is not None  # the doorbell: a thread on the server serves its block
print(c._region.name, flush=True)
time.sleep(60)
"""


def test_a_killed_client_leaves_nothing_mapped(unix_server):
    p = subprocess.Popen([sys.executable, "-c", KILLED_CLIENT, unix_server.address, unix_server.scene], stdout=subprocess.PIPE, text=True)
    try:
        name = p.stdout.readline().strip()
        assert name.startswith("srdh-shm-"), name
        assert f"/memfd:{name}" in maps_of(unix_server.pid)
        p.send_signal(signal.SIGKILL)
        p.wait()
        assert wait_unmapped(unix_server.pid, f"/memfd:{name}", 3.0), "still mapped 3 s after the client's kill -9"
        with srdh.Client(unix_server.address, transport="bytes") as c:
            assert c.stats().shm.doorbells == 0, "the killed client's doorbell is still served"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_tokens_over_a_unix_socket_as_on_tcp(tmp):
    d = os.path.join(tmp, "tokens")
    os.makedirs(d)
    tokens = os.path.join(d, "tokens")
    with open(tokens, "w") as f:
        f.write(f"{WRITE} write\n{WRITE2} write\n{QUERY} query\n")
    with ServerProcess(["--auto-rebuild", "false", "--auth-tokens", tokens], directory=d, bin=SERVER, listen=f"unix:{d}/s.sock") as s:
        with srdh.Client(s.address, token="", transport="bytes") as c:
            with pytest.raises(srdh.Error) as e:
                c.scenes()
            assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        rays = view_rays(1000)
        with srdh.Client(s.address, token=WRITE, transport="shm") as w:
            sid = w.upload(ROOM)
            want = w.occluded(sid, rays, transport="bytes")
            np.testing.assert_array_equal(w.occluded(sid, rays), want)
            region_id = w._region.id
            # Another caller (another token) cannot use it.
            with srdh.Client(s.address, token=WRITE2, transport="bytes") as other:
                with pytest.raises(grpc.RpcError) as e2:
                    other._stub.Occluded(pb.OccludedRequest(scene_id=sid, shm=pb.SharedBatch(region_id=region_id, ray_count=1, answers_offset=32)),
                                         metadata=other._metadata, timeout=30)
                assert e2.value.code() == grpc.StatusCode.PERMISSION_DENIED and "another caller" in e2.value.details()
        # The query role answers queries but registers nothing: shm forced is an error, auto falls back.
        with srdh.Client(s.address, token=QUERY, transport="shm") as q:
            with pytest.raises(srdh.Error) as e:
                q.occluded(sid, rays)
            assert e.value.code == grpc.StatusCode.PERMISSION_DENIED
        with srdh.Client(s.address, token=QUERY) as q:
            np.testing.assert_array_equal(q.occluded(sid, rays), want)
            assert q.last_transport == "bytes"


def _outside_address():
    """An address of this host that is not loopback, or None."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            u.connect(("10.255.255.255", 1))
            ip = u.getsockname()[0]
    except OSError:
        return None
    return None if ip.startswith("127.") else ip


def test_registration_refused_from_a_peer_that_is_not_local(tmp):
    ip = _outside_address()
    if not ip:
        pytest.skip("no non-loopback address on this host")
    d = os.path.join(tmp, "outside")
    os.makedirs(d)
    with ServerProcess(["--auto-rebuild", "false", "--insecure-listen"], directory=d, bin=SERVER, listen="0.0.0.0:0") as s:
        with srdh.Client(f"{ip}:{s.port}", transport="bytes") as c:
            fd = sealed_memfd(4096)
            with pytest.raises(grpc.RpcError) as e:
                RawRegion(c, fd, 4096)
            os.close(fd)
            assert e.value.code() == grpc.StatusCode.PERMISSION_DENIED and "only over a unix socket or loopback" in e.value.details()
        with srdh.Client(f"{ip}:{s.port}") as c:  # auto: not local, so bytes without trying
            sid = c.upload(ROOM)
            c.occluded(sid, view_rays(100))
            assert c.last_transport == "bytes"


def test_shutdown_with_regions_mapped_is_clean_and_removes_the_socket(tmp):
    d = os.path.join(tmp, "shutdown")
    os.makedirs(d)
    s = ServerProcess(["--auto-rebuild", "false"], directory=d, bin=SERVER, listen=f"unix:{d}/s.sock")
    try:
        c = srdh.Client(s.address, transport="shm")
        sid = c.upload(ROOM)
        c.occluded(sid, view_rays(500))
        assert c.stats().shm.regions == 1
        t0 = time.monotonic()
        assert s.stop() == 0
        assert time.monotonic() - t0 < 5, "a held region delayed the shutdown"
        assert not os.path.exists(f"{d}/s.sock")
        c.close()  # the server is gone: closing the region does not hang
    finally:
        s.close()


def test_a_path_that_is_not_a_socket_is_refused(tmp):
    d = os.path.join(tmp, "notsock")
    os.makedirs(d)
    with open(f"{d}/file", "w") as f:
        f.write("keep me")
    with pytest.raises(RuntimeError) as e:
        ServerProcess([], directory=d, bin=SERVER, listen=f"unix:{d}/file", wait_s=10)
    assert "exists and is not a socket" in str(e.value)
    with open(f"{d}/file") as f:
        assert f.read() == "keep me"


def test_example_render_over_a_unix_socket_through_shared_memory(unix_server, tmp_path):
    script = os.path.join(ROOT, "client", "python", "examples", "render.py")
    outs = {}
    for transport in ("shm", "bytes"):
        out = tmp_path / f"{transport}.png"
        r = subprocess.run([sys.executable, script, ROOM, str(out), "--server", unix_server.address, "--res", "48", "--transport", transport],
                           check=True, capture_output=True, text=True)
        assert ("through shared memory" if transport == "shm" else "in messages") in r.stdout
        outs[transport] = out.read_bytes()
    assert outs["shm"] == outs["bytes"]


def test_the_doorbell_answers_as_occluded_does(unix_server):
    """Batches rung on the doorbell: the answers, counts and errors of Occluded, no call each."""
    rays = view_rays(3000, seed=4)
    with srdh.Client(unix_server.address, transport="bytes") as ref:
        before = ref.stats().shm
        with srdh.Client(unix_server.address, transport="shm") as c:
            for tree in ("auto", "sah", "embree", "sah"):  # a change of query rebinds the doorbell
                want = ref.occluded(unix_server.scene, rays, tree=tree)
                np.testing.assert_array_equal(c.occluded(unix_server.scene, rays, tree=tree), want)
                assert c.last_transport == "shm" and c._region._bound is not None
            assert ref.stats().shm.doorbells == 1
            # Steps do not fit the control block: that query goes by call, through the region.
            occ, steps = c.occluded(unix_server.scene, rays, tree="sah", want_steps=True)
            assert len(steps) == len(rays) and steps.sum() > 0
            # The errors of Occluded, named the same.
            bad = rays.copy()
            bad[7, 4] = np.nan
            with pytest.raises(srdh.Error) as e_shm:
                c.occluded(unix_server.scene, bad)
            with pytest.raises(srdh.Error) as e_bytes:
                ref.occluded(unix_server.scene, bad)
            assert e_shm.value.code == e_bytes.value.code == grpc.StatusCode.INVALID_ARGUMENT
            assert e_shm.value.message == e_bytes.value.message and "7" in e_shm.value.message
            for scene in ("f" * 64, ""):  # unknown, and empty: checked at the batch, as Occluded checks them
                with pytest.raises(srdh.Error) as e_shm:
                    c.occluded(scene, rays)
                with pytest.raises(srdh.Error) as e_bytes:
                    ref.occluded(scene, rays)
                assert (e_shm.value.code, e_shm.value.message) == (e_bytes.value.code, e_bytes.value.message)
            np.testing.assert_array_equal(c.occluded(unix_server.scene, rays), ref.occluded(unix_server.scene, rays))
        after = ref.stats().shm
        assert after.doorbell_batches - before.doorbell_batches == 5, (before, after)  # answered: 4 trees + the last (not the refused)
        assert after.batches - before.batches == 1  # the steps query
        assert after.doorbells == 0  # closed with the client


def test_a_hostile_doorbell_harms_only_its_own_region(unix_server):
    """Binds refused by name; a client scribbling over its control block while ringing gets
    answers or errors, the server neither crashes nor writes outside the region."""
    rays = view_rays(2000, seed=6)
    with srdh.Client(unix_server.address, transport="shm") as c:
        want = c.occluded(unix_server.scene, rays, transport="bytes")
        c.occluded(unix_server.scene, rays)
        region = c._region
        ok = pb.OccludedRequest(scene_id=unix_server.scene)
        for bind, code, words in [
            (pb.DoorbellBind(control_offset=60, request=ok), grpc.StatusCode.INVALID_ARGUMENT, "multiple of 64"),
            (pb.DoorbellBind(control_offset=region.size - 64, request=ok), grpc.StatusCode.OUT_OF_RANGE, "does not lie within"),
            (pb.DoorbellBind(control_offset=2**64 - 64, request=ok), grpc.StatusCode.OUT_OF_RANGE, "does not lie within"),
            (pb.DoorbellBind(request=pb.OccludedRequest(scene_id=unix_server.scene, rays=b"x" * 32)), grpc.StatusCode.INVALID_ARGUMENT, "rays"),
            (pb.DoorbellBind(request=pb.OccludedRequest(scene_id=unix_server.scene, want_steps=True)), grpc.StatusCode.INVALID_ARGUMENT, "want_steps"),
        ]:
            region._outbox.put(pb.RegisterRegionRequest(doorbell=bind))
            r = next(region._call)
            assert not r.doorbell_bound and r.error_code == code.value[0] and words in r.error_message, (bind, r)
        region._bound = None  # the refused binds left the old binding; bind again all the same
        np.testing.assert_array_equal(c.occluded(unix_server.scene, rays), want)
        # Scribbling over the whole control block and the batch while ringing by hand.
        stop = threading.Event()

        def scribble():
            rng = np.random.default_rng(9)
            while not stop.is_set():
                region.view[:DOORBELL_BYTES + 32 * 2000] = rng.integers(0, 256, DOORBELL_BYTES + 32 * 2000, dtype=np.uint8)

        t = threading.Thread(target=scribble)
        t.start()
        errors = 0
        try:
            for _ in range(40):
                try:
                    region.ring(BATCH_OFFSET, 2000, timeout=0.5)
                except srdh.Error:
                    errors += 1
        finally:
            stop.set()
            t.join()
        assert unix_server.process.poll() is None, "the server died under a scribbled control block"
        region._bound = None
        np.testing.assert_array_equal(c.occluded(unix_server.scene, rays), want)
        assert c.last_transport == "shm"


HOLDER = r"""
import os, sys, time
from srdh.shm import hand_over
hand_over(sys.argv[1], sys.argv[2], int(sys.argv[3]))
print("handed", flush=True)
time.sleep(60)
"""


def test_a_reaped_region_takes_its_doorbell_with_it(unix_server):
    """A region handed over by another process, its doorbell bound, then that process ends:
    the reaper drops the region (it lives as long as the process that handed the memfd over),
    and the stream holding it is ended, so that neither the doorbell's thread nor its mapping
    outlives the region (nor --shm-max-*)."""
    fd = os.memfd_create("srdh-reaped", os.MFD_ALLOW_SEALING)
    os.ftruncate(fd, 1 << 20)
    fcntl.fcntl(fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW)
    holder = None
    try:
        with srdh.Client(unix_server.address, transport="bytes") as c:
            out = __import__("queue").Queue()
            out.put(pb.RegisterRegionRequest(size=1 << 20))

            def requests():
                while (m := out.get()) is not None:
                    yield m

            call = c._stub.RegisterRegion(requests(), timeout=30)
            offer = next(call)
            holder = subprocess.Popen([sys.executable, "-c", HOLDER, offer.handoff_socket, offer.handoff_nonce, str(fd)], pass_fds=[fd],
                                      stdout=subprocess.PIPE, text=True)
            assert holder.stdout.readline().strip() == "handed"
            assert next(call).region_id
            out.put(pb.RegisterRegionRequest(doorbell=pb.DoorbellBind(request=pb.OccludedRequest(scene_id=unix_server.scene))))
            assert next(call).doorbell_bound
            assert c.stats().shm.doorbells >= 1
            holder.kill()
            holder.wait()
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and (c.stats().shm.doorbells or c.stats().shm.regions):
                time.sleep(0.1)
            st = c.stats().shm
            assert (st.regions, st.doorbells) == (0, 0), st
            assert wait_unmapped(unix_server.pid, "/memfd:srdh-reaped", 2.0), "the reaped region is still mapped"
            with pytest.raises(grpc.RpcError) as e:  # the stream was ended by the server
                next(call)
            assert e.value.code() == grpc.StatusCode.CANCELLED
            out.put(None)
    finally:
        if holder is not None and holder.poll() is None:
            holder.kill()
        os.close(fd)


def test_a_rebind_refuses_a_batch_rung_and_not_taken(unix_server):
    """A batch rung while the doorbell is rebound is answered ABORTED (or served before the
    rebind), never served afterwards under the new query."""
    rays = view_rays(3000, seed=8)
    with srdh.Client(unix_server.address, transport="shm") as c:
        want = c.occluded(unix_server.scene, rays, transport="bytes")
        c.occluded(unix_server.scene, rays)
        region = c._region
        region.fill(BATCH_OFFSET, rays)
        aborted = answered = 0
        for i in range(60):
            # Ring by hand without waiting, then rebind at once (another tree) on the stream.
            region._u64[3], region._u64[4], region._u64[5], region._u64[6] = BATCH_OFFSET, len(rays), BATCH_OFFSET + 32 * len(rays), i
            region._ring = ring = (region._ring + 1) & 0xFFFFFFFF
            region._u32[0] = ring
            srdh.shm._futex(region._addr, srdh.shm._FUTEX_WAKE, 1)
            region._bound = None
            region.bind(pb.OccludedRequest(scene_id=unix_server.scene, tree=pb.TREE_SAH if i % 2 else pb.TREE_EMBREE))
            assert int(region._u32[1]) == ring, "the rebind left the rung batch pending"
            code = int(region._u32[4])
            if code == grpc.StatusCode.ABORTED.value[0]:
                aborted += 1
                assert b"rebound before this batch was taken" in region.map[64:64 + int(region._u32[3])]
            else:
                assert code == 0
                answered += 1
            # Nothing is written into the region after the rebind answered: a sentinel over the
            # batch's answers and the block's code stays.
            at = BATCH_OFFSET + 32 * len(rays)
            region.view[at:at + (len(rays) + 7) // 8] = 0xA5
            region._u32[4] = 0xDEAD
            time.sleep(0.01)
            assert int(region._u32[4]) == 0xDEAD and (region.view[at:at + (len(rays) + 7) // 8] == 0xA5).all(), \
                "a batch was answered after the rebind"
            assert int(region._u32[1]) == ring
        print(f"rebinds with a batch pending: {aborted} refused, {answered} served before the rebind")
        region._bound = None
        np.testing.assert_array_equal(c.occluded(unix_server.scene, rays), want)

"""The srdh package against a real srdh-server on loopback (started here): upload and the id
computed locally, occluded one batch and streamed, every tree alike, intersect's arrays,
submit, rebuild, stats, and errors named."""
import importlib.util
import json
import os
import subprocess
import sys
import zlib

import grpc
import numpy as np
import pytest

import srdh

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
SERVER = os.environ.get("SRDH_SERVER_BIN", os.path.join(ROOT, "build", "server", "srdh-server"))
SCENES = os.environ.get("SRDH_BUNDLED_SCENES", os.path.join(ROOT, "build", "bundled-scenes"))
ROOM = os.path.join(SCENES, "room")


def _server_fixture():
    """The repository's server fixture (tests/fixtures/server.py): from $SRDH_FIXTURES (ctest
    sets it), else beside this package in the checkout."""
    path = os.path.join(os.environ.get("SRDH_FIXTURES") or os.path.join(ROOT, "tests", "fixtures"), "server.py")
    if not os.path.isfile(path):
        raise ImportError(f"{path} not found: these tests start srdh-server with the repository's tests/fixtures/server.py; "
                          "set SRDH_FIXTURES to that directory (ctest sets it)")
    spec = importlib.util.spec_from_file_location("srdh_fixtures_server", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ServerProcess = _server_fixture().ServerProcess


@pytest.fixture(scope="module")
def server():
    with ServerProcess(["--auto-rebuild", "false"], bin=SERVER) as s:
        yield s.address


def view_rays(n=4000, seed=1):
    """Rays from the room's camera to random points in front of it, ending there (tmax = 1)."""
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


def test_upload_id_is_the_locally_computed_one(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        assert sid == srdh.scene_id_of(ROOM)
        assert len(sid) == 64
        assert c.upload(ROOM, name="again") == sid
        assert c.scene(sid).triangles > 0
        assert sid in [s.scene_id for s in c.scenes()]


def test_occluded_batch_stream_and_trees_agree(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        rays = view_rays()
        one = c.occluded(sid, rays)
        assert one.dtype == bool and one.shape == (len(rays),)
        assert 0 < one.sum() < len(rays)
        streamed = c.occluded_stream(sid, rays, batch_rays=700, in_flight=3)
        assert np.array_equal(one, streamed)
        for tree in ("sah", "embree"):
            assert np.array_equal(c.occluded(sid, rays, tree=tree), one), tree
        for layout in ("wide", "stream", "binary"):
            assert np.array_equal(c.occluded(sid, rays, tree="sah", layout=layout), one), layout
        with pytest.raises(ValueError, match="layout"):
            c.occluded(sid, rays, layout="wide16")
        occ, steps = c.occluded(sid, rays, tree="sah", want_steps=True)
        assert np.array_equal(occ, one)
        assert steps.dtype == np.uint32 and steps.shape == (len(rays),) and steps.min() >= 1


def test_precision_robust_and_fast(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        rays = view_rays()
        fast = c.occluded(sid, rays, tree="sah", precision="fast")
        robust = c.occluded(sid, rays, tree="sah", precision="robust")
        # The room's view rays are not aimed at edges: the two tests agree on nearly all.
        assert np.mean(fast == robust) > 0.99
        with pytest.raises(ValueError, match="precision"):
            c.occluded(sid, rays, precision="exact")


def test_alpha_and_stats_modes(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        rays = view_rays()
        # The room has no alpha-tested triangle: opaque answers the same.
        assert np.array_equal(c.occluded(sid, rays, tree="sah", alpha="opaque"), c.occluded(sid, rays, tree="sah", alpha="exact"))
        before = {(t.version, t.tree): t.rays for s in c.stats().scenes if s.scene_id == sid for t in s.trees}
        c.occluded(sid, rays, tree="sah", stats="off")
        after = {(t.version, t.tree): t.rays for s in c.stats().scenes if s.scene_id == sid for t in s.trees}
        assert before == after, "stats off adds nothing"
        with pytest.raises(ValueError, match="alpha"):
            c.occluded(sid, rays, alpha="half")
        with pytest.raises(ValueError, match="stats"):
            c.occluded(sid, rays, stats="some")


def test_a_list_of_replicas_is_one_target(server):
    # The same server named twice: the ipv4: resolver's list, balanced round_robin.
    assert srdh.client.channel_target("127.0.0.1:1,127.0.0.1:2") == "ipv4:127.0.0.1:1,127.0.0.1:2"
    assert srdh.client.channel_target("dns:///srdh-headless:50051") == "dns:///srdh-headless:50051"
    with srdh.Client(f"{server},{server}") as c:
        sid = c.upload(ROOM)
        assert len(c.occluded(sid, view_rays(), tree="sah")) == len(view_rays())


def test_intersect_returns_arrays(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        rays = view_rays(500)
        rays[:, 7] = np.inf
        hits = c.intersect(sid, rays)
        assert hits["t"].shape == (500,) and hits["uv"].shape == (500, 2) and hits["normal"].shape == (500, 3)
        hit = hits["triangle"] != 0xFFFFFFFF
        assert hit.sum() > 400  # inside a closed room almost every ray hits a wall
        assert np.all(np.isinf(hits["t"][~hit]))
        assert np.allclose(np.linalg.norm(hits["normal"][hit], axis=1), 1.0, atol=1e-5)


def test_submit_rebuild_stats(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        r = c.submit_rays(sid, view_rays(2000, seed=5))
        assert r.ray_set_size >= 2000
        seen = []
        final = c.rebuild(sid, wait=True, on_status=lambda s: seen.append(s.phase))
        assert final.version >= 2
        assert seen
        occ = c.occluded(sid, view_rays(), tree="srdh")
        assert np.array_equal(occ, c.occluded(sid, view_rays(), tree="embree"))
        assert np.array_equal(occ, c.occluded(sid, view_rays(), tree="srdh", layout="stream"))
        st = c.stats(sid)
        assert st.scenes[0].auto_tree in ("srdh", "sah", "embree")
        assert "fastest" in st.scenes[0].auto_reason
        # auto answers on one of the kinds it timed: its tree and layout are a row of the timings.
        timed = [(t.tree, t.layout) for t in st.scenes[0].timings]
        assert (st.scenes[0].auto_tree, st.scenes[0].auto_layout) in timed
        assert any(layout.endswith("-stream") for _, layout in timed)


def test_errors_are_named(server):
    with srdh.Client(server) as c:
        sid = c.upload(ROOM)
        bad = view_rays(10)
        bad[3, 4] = np.nan
        with pytest.raises(srdh.Error) as e:
            c.occluded(sid, bad)
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "ray 3" in e.value.message
        with pytest.raises(srdh.Error) as e:
            c.occluded("0" * 64, view_rays(4))
        assert e.value.code == grpc.StatusCode.NOT_FOUND
        with pytest.raises(ValueError):
            c.occluded(sid, np.zeros((4, 7), dtype=np.float32))
        with pytest.raises(FileNotFoundError):
            c.upload("/nonexistent/scene.gltf")


def test_example_renders_a_png(server, tmp_path):
    out = tmp_path / "room.png"
    subprocess.run([sys.executable, os.path.join(ROOT, "client", "python", "examples", "render.py"),
                    ROOM, str(out), "--server", server, "--res", "48"], check=True, capture_output=True)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    # Decode the (single) IDAT chunk: 48 rows of a filter byte and 48 RGB pixels, some lit.
    at = data.index(b"IDAT")
    length = int.from_bytes(data[at - 4:at], "big")
    raw = zlib.decompress(data[at + 4:at + 4 + length])
    assert len(raw) == 48 * (1 + 48 * 3)
    assert max(raw) > 100, "the sunlit patch shows"
    assert raw.count(0) > len(raw) // 4, "and the shadowed room does not" 

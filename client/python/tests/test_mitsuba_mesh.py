"""Client.upload_mesh (raw triangles) against a real srdh-server: the id is the one computed
here and does not depend on how the arrays arrived; an OBJ file of the same triangles has its
own id (the id hashes what was uploaded) and the same answers; bad arrays are refused by name
before anything is sent; arrays of the wire's types are not copied."""
import os

import numpy as np
import pytest

import srdh
from srdh.client import _raw_upload_message
from srdh.v1 import srdh_pb2 as pb
from helpers import server_module  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))


@pytest.fixture(scope="module")
def server():
    with server_module().ServerProcess(["--auto-rebuild", "false"]) as s:
        yield s.address


def grid_mesh(n=6):
    """A bumpy n x n grid in the z = 0 plane, two triangles per cell."""
    xs, ys = np.meshgrid(np.arange(n + 1, dtype=np.float32), np.arange(n + 1, dtype=np.float32), indexing="ij")
    z = (np.sin(xs * 1.3) * np.cos(ys * 0.7) * 0.25).astype(np.float32)
    positions = np.stack([xs.ravel(), ys.ravel(), z.ravel()], axis=1)
    tris = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            tris += [(a, b, c), (a, c, d)]
    return positions, np.array(tris, dtype=np.uint32)


def down_rays(n=2000, size=6.0, seed=3):
    rng = np.random.default_rng(seed)
    rays = np.zeros((n, 8), np.float32)
    rays[:, 0:2] = rng.uniform(0.2, size - 0.2, (n, 2))
    rays[:, 2] = 2.0
    rays[:, 4:7] = rng.normal(0, 0.2, (n, 3))
    rays[:, 6] = -1.0
    rays[:, 7] = rng.uniform(1.0, 3.0, n)  # some end above the surface, most pass it
    return rays


def test_id_is_computed_here_and_independent_of_how_the_arrays_arrived(server):
    p, t = grid_mesh()
    want = srdh.raw_scene_id_of(p, t)
    with srdh.Client(server) as c:
        sid = c.upload_mesh(p, t, name="grid")
        assert sid == want
        assert c.scene(sid).triangles == len(t)
        variants = [
            (p.astype(np.float64), t),                    # float64, rounded back exactly
            (np.asfortranarray(p), t.astype(np.int64)),   # not C-contiguous; int64
            (p.astype(">f4"), t.astype(">u4")),           # big-endian
            (p.tolist(), t.astype(np.int32)),             # a list; int32
            (np.repeat(p, 2, axis=0)[::2], t.astype(np.uint16)),  # a strided view
        ]
        for i, (vp, vt) in enumerate(variants):
            assert c.upload_mesh(vp, vt) == sid, i
        moved = p.copy()
        moved[0, 2] = np.nextafter(moved[0, 2], np.float32(1))  # one ulp on one vertex
        other = c.upload_mesh(moved, t)
        assert other != sid and other == srdh.raw_scene_id_of(moved, t)


def test_an_obj_of_the_same_triangles_has_its_own_id_and_the_same_answers(server, tmp_path):
    p, t = grid_mesh()
    path = tmp_path / "grid.obj"
    with open(path, "w") as f:
        for v in p:
            f.write("v " + " ".join(repr(float(x)) for x in v) + "\n")  # repr: float32 round-trips exactly
        for tri in t:
            f.write("f " + " ".join(str(int(k) + 1) for k in tri) + "\n")
    rays = down_rays()
    with srdh.Client(server) as c:
        raw = c.upload_mesh(p, t, precision="robust")
        obj = c.upload(str(path), precision="robust")
        assert obj == srdh.scene_id_of(str(path)) and raw == srdh.raw_scene_id_of(p, t)
        assert obj != raw  # the id hashes the uploaded bytes: an OBJ's text, the raw arrays
        assert c.scene(obj).triangles == c.scene(raw).triangles == len(t)
        a, b = c.occluded(raw, rays), c.occluded(obj, rays)
        assert 0 < a.sum() < len(rays)
        assert np.array_equal(a, b)


def test_arrays_of_the_wire_types_are_not_copied():
    p, t = grid_mesh()
    mp, mt = srdh.mesh_arrays(p, t)
    assert mp is p and mt is t
    _, mt32 = srdh.mesh_arrays(p, t.astype(np.int32))
    assert mt32.dtype == np.dtype("<u4")
    i32 = t.astype(np.int32)
    assert np.shares_memory(srdh.mesh_arrays(p, i32)[1], i32)  # int32 viewed as uint32
    assert not np.shares_memory(srdh.mesh_arrays(p, t.astype(np.int64))[1], t)
    # The hand-made message is the protobuf message.
    m = pb.UploadSceneChunk.FromString(_raw_upload_message(p, t, "grid", pb.PRECISION_ROBUST))
    assert m.WhichOneof("part") == "header"
    assert m.header.positions == p.tobytes() and m.header.indices == t.tobytes()
    assert m.header.name == "grid" and m.header.default_precision == pb.PRECISION_ROBUST and not m.header.files


@pytest.mark.parametrize("positions, indices, error, words", [
    ([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]], ValueError, "vertex 2"),
    ([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]], [[0, 1, 2]], ValueError, "not finite"),
    (np.array([[0, 0, 0], [1e39, 0, 0], [0, 1, 0]]), [[0, 1, 2]], ValueError, "overflows float32"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]], ValueError, "only 3 vertices"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, -1, 2]], ValueError, "negative"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.zeros((0, 3), np.uint32), ValueError, "no triangles"),
    ([[0, 0], [1, 0], [0, 1]], [[0, 1, 2]], ValueError, "positions: shape"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2, 0]], ValueError, "indices: shape"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [0, 1, 2], ValueError, "indices: shape"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.int32), [[0, 1, 2]], TypeError, "positions: dtype int32"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.array([[0.0, 1.0, 2.0]]), TypeError, "indices: dtype float64"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.array([[True, False, True]]), TypeError, "indices: dtype bool"),
    (b"\0" * 36, [[0, 1, 2]], TypeError, "not strings or bytes"),
])
def test_bad_arrays_are_refused_by_name(positions, indices, error, words):
    with pytest.raises(error, match=words):
        srdh.mesh_arrays(positions, indices)
    with srdh.Client("127.0.0.1:1") as c:  # refused before any call: no server needed
        with pytest.raises(error, match=words):
            c.upload_mesh(positions, indices)


def test_a_mesh_past_one_message_is_refused_before_it_is_sent():
    p = np.broadcast_to(np.zeros(3, np.float32), (6_000_000, 3))  # 72 MB described, none allocated
    t = np.broadcast_to(np.array([0, 1, 2], np.uint32), (10, 3))
    with pytest.raises(ValueError, match="64 MiB"):
        srdh.mesh_arrays(p, t)
    with srdh.Client("127.0.0.1:1") as c:
        with pytest.raises(ValueError, match="precision"):
            c.upload_mesh(*grid_mesh(), precision="exact")

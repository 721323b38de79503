"""Every query option reaches the server on every client path: Client.occluded (one call, or
the shared-memory doorbell), Client.occluded_stream (every batch of the stream, in the messages
and through shared memory) and srdh.mitsuba's srdh_transport (one call up to batch_rays, a
stream past it), each through "bytes" and "shm".

Two real servers, whose --precision, --alpha and --stats are opposite, are each asked for the
values that are not theirs, so that an option dropped anywhere falls back to the server's and
shows in what the server does:

- precision: rays just outside a triangle's edge (by 4 to 12 float ulps of 1, under FAST's
  2^-20 margin): FAST hits every one, ROBUST (watertight) none;
- alpha: rays through an alpha-tested quad whose texture is transparent everywhere: EXACT lets
  every one through, OPAQUE stops every one;
- stats: GetStats' ray counts grow by the rays sent, or (OFF) not at all.

Each request sent (OccludedRequest on Occluded and OccludedStream, DoorbellBind.request on
RegisterRegion) is also captured by a client interceptor and its precision, alpha and stats
checked, so that the test names the request that lost one. Small batch_rays (64) send the
stream paths a few hundred rays."""
import json
import os
import struct
import zlib

import grpc
import numpy as np
import pytest

import srdh
import srdh.mitsuba as smi  # srdh_transport needs no Mitsuba (only ray_test and the integrator do)
from srdh.v1 import srdh_pb2 as pb
from srdh.v1 import srdh_pb2_grpc as pb_grpc
from helpers import server_module  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
SERVER = os.environ.get("SRDH_SERVER_BIN", os.path.join(ROOT, "build", "server", "srdh-server"))
BATCH = 64  # rays per batch on the stream paths


ServerProcess = server_module().ServerProcess

# The server's defaults, and the options asked of it: each the value its default is not.
SERVERS = {
    "fast-exact-sampled": (["--precision", "fast", "--alpha", "exact", "--stats", "sampled"],
                           {"precision": "robust", "alpha": "opaque", "stats": "off"}),
    "robust-opaque-off": (["--precision", "robust", "--alpha", "opaque", "--stats", "off"],
                          {"precision": "fast", "alpha": "exact", "stats": "sampled"}),
}


# --- the scenes and their rays --------------------------------------------------------------


def edge_mesh():
    """The triangle (0,0,0) (1,0,0) (0,1,0), whose long edge x + y = 1 crosses its own box, and a
    second one far off (so that the tree has two leaves)."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0]], np.float32)
    return positions, np.array([[0, 1, 2], [3, 4, 5]], np.uint32)


def down(xy):
    """Rays straight down from z = 1 through the points xy to z = -1 (the plane z = 0 at t = 1)."""
    rays = np.zeros((len(xy), 8), np.float32)
    rays[:, 0:2] = xy
    rays[:, 2] = 1.0
    rays[:, 6] = -1.0
    rays[:, 7] = 2.0
    return rays


def edge_rays():
    """(rays, whether FAST hits, whether ROBUST hits): 200 rays outside the long edge by
    x + y - 1 = m 2^-24 (m = 4..12, even: the sum is a float), exactly, which FAST's 2^-20
    margin counts as hits and the watertight test does not; 50 well inside (both hit) and 50
    well outside (neither), shuffled so that every batch has some of each."""
    rng = np.random.default_rng(5)
    j = rng.integers(1, 32, 200)  # x = j / 64 in (0, 0.5): exact, and so is y = 1 - x + m 2^-24
    m = rng.choice([4, 6, 8, 10, 12], 200)
    x = (j / 64).astype(np.float32)
    band = np.stack([x, (np.float32(1) - x) + (m * 2.0 ** -24).astype(np.float32)], axis=1).astype(np.float32)
    assert np.all(band[:, 0].astype(np.float64) + band[:, 1] - 1 == m * 2.0 ** -24)
    inside = rng.uniform(0.05, 0.45, (50, 2)).astype(np.float32)
    outside = (rng.uniform(0.6, 0.95, (50, 2))).astype(np.float32)
    xy = np.concatenate([band, inside, outside])
    fast = np.concatenate([np.ones(200, bool), np.ones(50, bool), np.zeros(50, bool)])
    robust = np.concatenate([np.zeros(200, bool), np.ones(50, bool), np.zeros(50, bool)])
    order = rng.permutation(len(xy))
    return down(xy[order]), fast[order], robust[order]


def png_rgba(width, height, rgba):
    """A PNG of one RGBA colour (8 bits a channel, no filter)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    rows = b"".join(b"\x00" + bytes(rgba) * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def write_leaf(directory):
    """A glTF quad over [0, 1]^2 at z = 0, alpha-tested (MASK, cutoff 0.5) with a texture that is
    transparent everywhere: every ray through it passes under ALPHA_EXACT and stops under
    ALPHA_OPAQUE."""
    os.makedirs(directory, exist_ok=True)
    positions = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4")
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], "<f4")
    indices = np.array([0, 1, 2, 0, 2, 3], "<u2")
    data = positions.tobytes() + uvs.tobytes() + indices.tobytes()
    with open(os.path.join(directory, "leaf.bin"), "wb") as f:
        f.write(data)
    with open(os.path.join(directory, "leaf.png"), "wb") as f:
        f.write(png_rgba(4, 4, (40, 160, 40, 0)))
    gltf = {
        "asset": {"version": "2.0"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"name": "leaf", "alphaMode": "MASK", "alphaCutoff": 0.5, "doubleSided": True,
                       "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"magFilter": 9728, "minFilter": 9728}],
        "images": [{"uri": "leaf.png"}],
        "buffers": [{"uri": "leaf.bin", "byteLength": len(data)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 48},
                        {"buffer": 0, "byteOffset": 48, "byteLength": 32},
                        {"buffer": 0, "byteOffset": 80, "byteLength": 12}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
                      {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"},
                      {"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"}],
    }
    with open(os.path.join(directory, "leaf.gltf"), "w") as f:
        json.dump(gltf, f)
    return directory


def leaf_rays():
    """(rays, whether each crosses the quad): 250 through it, 50 beside it."""
    rng = np.random.default_rng(6)
    xy = np.concatenate([rng.uniform(0.05, 0.95, (250, 2)), rng.uniform(1.2, 1.9, (50, 2))]).astype(np.float32)
    through = np.concatenate([np.ones(250, bool), np.zeros(50, bool)])
    order = rng.permutation(len(xy))
    return down(xy[order]), through[order]


# --- what was sent --------------------------------------------------------------------------


class Capture(grpc.UnaryUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Every query request the client sends: (method, OccludedRequest), from Occluded,
    OccludedStream and the doorbell binds of RegisterRegion."""

    def __init__(self):
        self.sent = []

    def intercept_unary_unary(self, continuation, details, request):
        if isinstance(request, pb.OccludedRequest):
            self.sent.append((details.method, request))
        return continuation(details, request)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        def spy():
            for r in request_iterator:
                if isinstance(r, pb.OccludedRequest):
                    self.sent.append((details.method, r))
                elif isinstance(r, pb.RegisterRegionRequest) and r.HasField("doorbell"):
                    self.sent.append((details.method, r.doorbell.request))
                yield r

        return continuation(details, spy())


def captured_client(address, transport):
    c = srdh.Client(address, transport=transport)
    capture = Capture()
    c._stub = pb_grpc.SrdhStub(grpc.intercept_channel(c._channel, capture))  # the region's calls go through it too
    return c, capture


# --- the paths ------------------------------------------------------------------------------


def via_occluded(c, sid, rays, transport, **o):
    return c.occluded(sid, rays, transport=transport, **o)


def via_stream(c, sid, rays, transport, **o):
    return c.occluded_stream(sid, rays, batch_rays=BATCH, in_flight=3, transport=transport, **o)


def via_mitsuba_one_call(c, sid, rays, transport, **o):
    return smi.srdh_transport(c, sid, batch_rays=1 << 20, transport=transport, **o)(rays)


def via_mitsuba_stream(c, sid, rays, transport, **o):
    return smi.srdh_transport(c, sid, batch_rays=BATCH, in_flight=2, transport=transport, **o)(rays)


PATHS = {"occluded": (via_occluded, False), "occluded_stream": (via_stream, True),
         "mitsuba_one_call": (via_mitsuba_one_call, False), "mitsuba_stream": (via_mitsuba_stream, True)}


@pytest.fixture(scope="module", params=sorted(SERVERS))
def served(request, tmp_path_factory):
    flags, asked = SERVERS[request.param]
    with ServerProcess(["--auto-rebuild", "false", *flags], bin=SERVER) as s, srdh.Client(s.address) as c:
        edge = c.upload_mesh(*edge_mesh(), name="edge")
        leaf = c.upload(write_leaf(str(tmp_path_factory.mktemp("leaf"))))
        yield {"address": s.address, "edge": edge, "leaf": leaf, "asked": asked, "name": request.param}


def rays_counted(c, sid):
    return sum(t.rays for s in c.stats(sid).scenes if s.scene_id == sid for t in s.trees)


@pytest.mark.parametrize("transport", ["bytes", "shm"])
@pytest.mark.parametrize("path", sorted(PATHS))
def test_every_option_reaches_the_server(served, path, transport):
    send, streams = PATHS[path]
    asked = served["asked"]
    query = dict(tree="sah", **asked)
    c, capture = captured_client(served["address"], transport)
    with c:
        # The scenes answer as the asked values say, not as the server's own.
        rays, fast, robust = edge_rays()
        before = rays_counted(c, served["edge"])
        got = send(c, served["edge"], rays, transport, **query)
        assert c.last_transport == transport
        want = fast if asked["precision"] == "fast" else robust
        assert np.array_equal(got, want), (f"precision {asked['precision']} on {served['name']}: "
                                           f"{int((got != want).sum())} of {len(rays)} answers are the other precision's")
        delta = rays_counted(c, served["edge"]) - before
        assert delta == (0 if asked["stats"] == "off" else len(rays)), f"stats {asked['stats']}: the scene counted {delta} rays"

        rays, through = leaf_rays()
        before = rays_counted(c, served["leaf"])
        got = send(c, served["leaf"], rays, transport, **query)
        want = through if asked["alpha"] == "opaque" else np.zeros(len(rays), bool)
        assert np.array_equal(got, want), (f"alpha {asked['alpha']} on {served['name']}: "
                                           f"{int((got != want).sum())} of {len(rays)} answers are the other mode's")
        delta = rays_counted(c, served["leaf"]) - before
        assert delta == (0 if asked["stats"] == "off" else len(rays)), f"stats {asked['stats']}: the scene counted {delta} rays"

    # Each request carried every option: one per batch on the stream paths, one call (or one
    # doorbell bind, rung for the second scene's batch after a rebind) otherwise.
    methods = {m for m, _ in capture.sent}
    if streams:
        assert methods == {"/srdh.v1.Srdh/OccludedStream"}
        assert len(capture.sent) == -(-300 // BATCH) * 2
        assert all(r.HasField("shm") == (transport == "shm") for _, r in capture.sent)
    elif transport == "shm":
        assert methods == {"/srdh.v1.Srdh/RegisterRegion"} and len(capture.sent) == 2  # the doorbell, bound to each scene's query
    else:
        assert methods == {"/srdh.v1.Srdh/Occluded"} and len(capture.sent) == 2
    want = pb.OccludedRequest(tree=pb.TREE_SAH, precision=srdh.client._PRECISIONS[asked["precision"]],
                              alpha=srdh.client._ALPHAS[asked["alpha"]], stats=srdh.client._STATS[asked["stats"]])
    for i, (method, r) in enumerate(capture.sent):
        assert (r.tree, r.precision, r.alpha, r.stats) == (want.tree, want.precision, want.alpha, want.stats), \
            f"request {i} on {method} (batch {r.batch}): {r.tree, r.precision, r.alpha, r.stats}"


@pytest.mark.parametrize("option,value", [("precision", "exact"), ("alpha", "half"), ("stats", "some"),
                                          ("layout", "wide16"), ("tree", "bvh"), ("kernel", "up")])
def test_a_bad_option_is_refused_before_anything_is_sent(served, option, value):
    rays, _, _ = edge_rays()
    c, capture = captured_client(served["address"], "bytes")
    with c:
        for call in (lambda: c.occluded(served["edge"], rays, **{option: value}),
                     lambda: c.occluded_stream(served["edge"], rays, batch_rays=BATCH, **{option: value}),
                     lambda: smi.srdh_transport(c, served["edge"], batch_rays=BATCH, **{option: value})):
            with pytest.raises(ValueError, match=option):
                call()
    assert capture.sent == []


def test_srdh_transport_refuses_what_it_would_not_carry(served):
    with srdh.Client(served["address"], transport="bytes") as c:
        with pytest.raises(TypeError, match="want_steps"):
            smi.srdh_transport(c, served["edge"], want_steps=True)
        with pytest.raises(ValueError, match="transport"):
            smi.srdh_transport(c, served["edge"], transport="carrier-pigeon")
        with pytest.raises(ValueError, match="batch_rays"):
            smi.srdh_transport(c, served["edge"], batch_rays=0)
        with pytest.raises(ValueError, match="batch_rays"):
            c.occluded_stream(served["edge"], edge_rays()[0], batch_rays=0)

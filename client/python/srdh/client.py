"""srdh.Client: the srdh.v1 service from Python, numpy in and out."""
from __future__ import annotations

import hashlib
import json
import os
import threading
import time
import urllib.parse
from typing import Callable, Iterator, Optional

import grpc
import numpy as np

from .v1 import srdh_pb2 as pb
from .v1 import srdh_pb2_grpc as pb_grpc
from ._errors import Error, _call
from .shm import BATCH_OFFSET, SharedRegion, batch_bytes, is_local_target
from .local import _columns, _length, _maxt, _need_native


def enum_labels(enum) -> dict:
    """A srdh.v1 enum's values by the names this client takes (as the srdh CLI does): the proto
    name in lower case without its prefix, in the proto's order (TREE_SRDH: "srdh"), so that a
    value the proto adds is taken here without more code."""
    return {name.split("_", 1)[1].lower(): value for name, value in enum.items()}


_TREES = enum_labels(pb.Tree)  # auto, srdh, sah, embree
# The child orders keep the CLI's own spellings (front-to-back, left: not front_to_back, left_first).
_KERNELS = {"front-to-back": pb.KERNEL_FRONT_TO_BACK, "back-to-front": pb.KERNEL_BACK_TO_FRONT,
            "left": pb.KERNEL_LEFT_FIRST, "right": pb.KERNEL_RIGHT_FIRST, "random": pb.KERNEL_RANDOM}
_LAYOUTS = enum_labels(pb.Layout)  # default, binary, wide, stream
_PRECISIONS = enum_labels(pb.Precision)  # default, fast, robust
_ALPHAS = enum_labels(pb.Alpha)  # default, exact, opaque
_STATS = enum_labels(pb.StatsMode)  # default, sampled, exact, off
_SCENE_FILES = (".gltf", ".glb", ".obj")
# As the C++ client's (client/client.h): round_robin over every address the target resolves to,
# idempotent calls retried on UNAVAILABLE (a replica that died or drains).
_RETRIED = ("Occluded", "Intersect", "GetScene", "ListScenes", "GetStats", "WatchRebuild", "UploadScene")
_SERVICE_CONFIG = json.dumps({
    "loadBalancingConfig": [{"round_robin": {}}],
    "methodConfig": [{
        "name": [{"service": "srdh.v1.Srdh", "method": m} for m in _RETRIED],
        "retryPolicy": {"maxAttempts": 5, "initialBackoff": "0.05s", "maxBackoff": "1s", "backoffMultiplier": 2,
                        "retryableStatusCodes": ["UNAVAILABLE"]},
    }],
})


def channel_target(target: str) -> str:
    """gRPC's name for `target`: a comma-separated list of replicas ("10.0.0.1:50051,10.0.0.2:50051")
    becomes the ipv4:/ipv6: resolver's list; anything else (host:port, dns:///srdh-headless:50051)
    is passed as given."""
    if "," not in target or "://" in target or target.startswith(("ipv4:", "ipv6:")):
        return target
    return ("ipv6:" if target.startswith("[") else "ipv4:") + target
_MAX_MESSAGE = 64 << 20


def _rays_array(rays) -> np.ndarray:
    a = np.ascontiguousarray(rays, dtype="<f4")
    if a.ndim != 2 or a.shape[1] != 8:
        raise ValueError(f"rays: shape {a.shape}; want (N, 8) float32: ox oy oz tmin dx dy dz tmax")
    return a


def _rays_bytes(rays) -> bytes:
    return _rays_array(rays).tobytes()


_TRANSPORTS = ("auto", "shm", "bytes")
def _add_if_exists(root: str, rel: str, out: list):
    """A companion file the scene names, kept only if it lies inside `root` and is a regular
    file that is not a symlink (as the C++ client and the server require)."""
    if not rel or os.path.isabs(rel) or "://" in rel:
        return
    clean = os.path.normpath(rel).replace(os.sep, "/")
    if clean.startswith("../") or clean == "..":
        return
    at = os.path.join(root, clean)
    parts = clean.split("/")
    for i in range(1, len(parts) + 1):
        if os.path.islink(os.path.join(root, *parts[:i])):
            return
    if os.path.isfile(at) and clean not in out:
        out.append(clean)


def upload_plan(path: str):
    """(root, main_file, files): the scene file (or the one scene file in a directory) and the
    companions it names (glTF buffers and images; OBJ mtllib files and their texture maps)."""
    p = path
    if os.path.isdir(p):
        found = sorted(f for f in os.listdir(p) if os.path.isfile(os.path.join(p, f)) and f.lower().endswith(_SCENE_FILES))
        if not found:
            raise FileNotFoundError(f"{path}: no .gltf, .glb or .obj file in it")
        if len(found) > 1:
            raise ValueError(f"{path}: several scene files; name one")
        p = os.path.join(p, found[0])
    elif not os.path.isfile(p):
        raise FileNotFoundError(f"{path}: no such file or directory")
    root = os.path.dirname(p) or "."
    main = os.path.basename(p)
    files = [main]
    ext = os.path.splitext(main)[1].lower()
    if ext == ".gltf":
        try:
            with open(p, "rb") as f:
                doc = json.loads(f.read())
        except (ValueError, OSError):
            doc = {}  # the server names the fault
        for key in ("buffers", "images"):
            for item in doc.get(key, []) if isinstance(doc.get(key), list) else []:
                if isinstance(item, dict) and isinstance(item.get("uri"), str):
                    _add_if_exists(root, urllib.parse.unquote(item["uri"]), files)
    elif ext == ".obj":
        mtls = []
        with open(p, "r", errors="replace") as f:
            for line in f:
                if line.startswith("mtllib"):
                    mtls += line[6:].split()
        for m in mtls:
            _add_if_exists(root, m, files)
            try:
                with open(os.path.join(root, m), "r", errors="replace") as f:
                    for line in f:
                        tok = line.split()
                        if tok and (tok[0].startswith("map_") or tok[0] in ("bump", "disp", "decal", "norm")) and len(tok) > 1:
                            _add_if_exists(root, tok[-1], files)
            except OSError:
                pass
    return root, main, files


def scene_id_of(path: str) -> str:
    """The id the server gives the scene at `path`, computed here: the SHA-256 of the canonical
    manifest ("srdh-scene-v2", the main file, then "SHA256 SIZE PATH" per file sorted by path)."""
    root, main, files = upload_plan(path)
    lines = []
    for rel in files:
        h = hashlib.sha256()
        size = 0
        with open(os.path.join(root, rel), "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
                size += len(block)
        lines.append((rel, f"{h.hexdigest()} {size} {rel}\n"))
    text = f"srdh-scene-v2\nmain {main}\n" + "".join(line for _, line in sorted(lines, key=lambda x: x[0].encode()))
    return hashlib.sha256(text.encode()).hexdigest()


# A raw-triangle upload is one UploadSceneChunk (the header carries both arrays), so it must fit
# one gRPC message: this channel's send limit, which is also the server's default
# --max-message-mib. The server's --max-scene-mib and --max-triangles apply after it.
_RAW_FRAMING = 64  # the message's tags and lengths, with room for the name
_MAX_VERTICES = (1 << 32) - 1


def mesh_arrays(positions, indices):
    """The wire's two arrays for a raw-triangle upload, checked: (positions as (N, 3) '<f4',
    indices as (M, 3) '<u4'), both C-contiguous. Arrays that are already so are returned as they
    are (no copy); int32 indices are viewed as uint32 once checked non-negative; float64
    positions are rounded to float32. TypeError for a wrong kind of array, ValueError for a
    wrong shape, a NaN or infinite coordinate, an index that is negative or past the vertices,
    no triangles, or more than one message can carry."""
    if isinstance(positions, (str, bytes)) or isinstance(indices, (str, bytes)):
        raise TypeError("positions and indices must be numpy arrays, not strings or bytes")
    try:  # a list of numbers is taken as float positions; an ndarray's dtype must be right
        p = positions if isinstance(positions, np.ndarray) else np.asarray(positions, dtype=np.float64)
        t = np.asarray(indices)
    except Exception as e:  # noqa: BLE001 - whatever numpy refuses, named
        raise TypeError(f"positions and indices must be array-like: {e}") from None
    if p.dtype.kind != "f":
        raise TypeError(f"positions: dtype {p.dtype}; want float32 (or float64, rounded to float32)")
    if t.dtype.kind not in "iu":
        raise TypeError(f"indices: dtype {t.dtype}; want an integer type (uint32 or int32 are sent without a copy)")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions: shape {p.shape}; want (N, 3): x y z per vertex")
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"indices: shape {t.shape}; want (M, 3): three vertex indices per triangle")
    if t.shape[0] == 0:
        raise ValueError("indices: no triangles")
    if p.shape[0] > _MAX_VERTICES:
        raise ValueError(f"positions: {p.shape[0]} vertices; uint32 indices reach at most {_MAX_VERTICES}")
    size = p.shape[0] * 12 + t.shape[0] * 12 + _RAW_FRAMING
    if size > _MAX_MESSAGE:
        raise ValueError(f"mesh: {p.shape[0]} vertices and {t.shape[0]} triangles are {size} bytes, past the {_MAX_MESSAGE >> 20} MiB "
                         "of one message (a raw upload is one message); upload it as an OBJ or glTF file instead")
    if p.dtype != np.dtype("<f4") or not p.flags.c_contiguous:
        with np.errstate(over="ignore"):
            p = np.ascontiguousarray(p, dtype="<f4")
    if not np.isfinite(p.sum(dtype=np.float64)):  # no float32 sum overflows float64: only NaN or inf get here
        i = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        was = np.asarray(positions)[i]
        why = "overflows float32" if np.isfinite(was).all() else "is not finite"
        raise ValueError(f"positions: vertex {i} ({', '.join(repr(float(x)) for x in was)}) {why}")
    if t.size and t.dtype.kind == "i":
        lo = int(t.min())
        if lo < 0:
            k = int(np.flatnonzero((t < 0).any(axis=1))[0])
            raise ValueError(f"indices: triangle {k} has a negative index ({', '.join(str(int(x)) for x in t[k])})")
    hi = int(t.max())
    if hi >= p.shape[0]:
        k = int(np.flatnonzero((t >= p.shape[0]).any(axis=1))[0])
        raise ValueError(f"indices: triangle {k} uses vertex {int(t[k].max())} but there are only {p.shape[0]} vertices")
    if t.flags.c_contiguous and t.dtype == np.dtype("<u4"):
        pass
    elif t.flags.c_contiguous and t.dtype == np.dtype("<i4"):
        t = t.view("<u4")
    else:
        t = np.ascontiguousarray(t, dtype="<u4")
    return p, t


def raw_scene_id_of(positions, indices) -> str:
    """The id the server gives a raw-triangle upload of these arrays (Client.upload_mesh),
    computed here: the canonical manifest with an empty main file and the two files the server
    stores, indices.u32 and positions.f32, each the arrays' little-endian bytes."""
    p, t = mesh_arrays(positions, indices)
    lines = "".join(f"{hashlib.sha256(memoryview(a).cast('B')).hexdigest()} {a.nbytes} {rel}\n"
                    for rel, a in (("indices.u32", t), ("positions.f32", p)))
    return hashlib.sha256(f"srdh-scene-v2\nmain \n{lines}".encode()).hexdigest()


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _raw_upload_message(p: np.ndarray, t: np.ndarray, name: str, precision: int) -> bytes:
    """An UploadSceneChunk holding the header with raw triangles, encoded here so that the
    arrays are copied once, into the message (protobuf's own path copies them into bytes
    fields first). Fields: header = 1; in it positions = 3, indices = 4, name = 5,
    default_precision = 6."""
    name_bytes = name.encode()
    parts = [b"\x1a", _varint(p.nbytes), memoryview(p).cast("B"), b"\x22", _varint(t.nbytes), memoryview(t).cast("B")]
    if name_bytes:
        parts += [b"\x2a", _varint(len(name_bytes)), name_bytes]
    if precision:
        parts += [b"\x30", _varint(precision)]
    inner = sum(len(x) for x in parts)
    return b"".join([b"\x0a", _varint(inner)] + parts)


def query_fields(tree: str = "auto", kernel: str = "front-to-back", layout: str = "default", precision: str = "default",
                 alpha: str = "default", stats: str = "default") -> dict:
    """The OccludedRequest fields of a query's options, by the names Client.occluded takes
    (every one of them goes on each request of occluded and occluded_stream alike): a dict of
    field name to enum value. ValueError naming the option and its allowed values for one that
    is not one of them."""
    out = {}
    for name, value, table in (("tree", tree, _TREES), ("kernel", kernel, _KERNELS), ("layout", layout, _LAYOUTS),
                               ("precision", precision, _PRECISIONS), ("alpha", alpha, _ALPHAS), ("stats", stats, _STATS)):
        if not isinstance(value, str) or value not in table:
            raise ValueError(f"{name} must be one of {sorted(table)}, not {value!r}")
        out[name] = table[value]
    return out


class Client:
    """A channel to srdh-server.

    target: host:port (default $SRDH_SERVER, else 127.0.0.1:50051).
    credentials: grpc.ChannelCredentials for TLS (e.g. grpc.ssl_channel_credentials(ca)); None
    for plaintext on loopback. token: a bearer token (default $SRDH_TOKEN). timeout: seconds per
    call (None: no deadline). transport: how occluded and occluded_stream carry rays: "auto"
    (shared memory when the target is this host, a unix:PATH or loopback target, and the server
    lets a region be registered; else in the messages), "shm" (shared memory, or srdh.Error),
    "bytes" (in the messages). last_transport says what the last query used. channel_options:
    more grpc channel arguments, after the client's own (srdh.AttachedTracer sets the
    reconnect backoff with them).
    """

    def __init__(self, target: Optional[str] = None, credentials: Optional[grpc.ChannelCredentials] = None,
                 timeout: Optional[float] = None, token: Optional[str] = None, transport: str = "auto",
                 channel_options: Optional[list] = None):
        if transport not in _TRANSPORTS:
            raise ValueError(f"transport must be one of {_TRANSPORTS}, not {transport!r}")
        self.transport = transport
        self.last_transport = None
        self._region = None
        self._shm_failed = False
        self._shm_lock = threading.Lock()
        self.target = target or os.environ.get("SRDH_SERVER") or "127.0.0.1:50051"
        options = [("grpc.max_send_message_length", _MAX_MESSAGE), ("grpc.max_receive_message_length", _MAX_MESSAGE),
                   ("grpc.service_config", _SERVICE_CONFIG), ("grpc.enable_retries", 1)] + list(channel_options or ())
        address = channel_target(self.target)
        self._channel = (grpc.secure_channel(address, credentials, options) if credentials
                         else grpc.insecure_channel(address, options))
        self._stub = pb_grpc.SrdhStub(self._channel)
        # Occluded with the request already serialized (occluded_columns packs it natively).
        self._occluded_raw = self._channel.unary_unary("/srdh.v1.Srdh/Occluded", request_serializer=None,
                                                       response_deserializer=pb.OccludedResponse.FromString)
        self._occluded_stream_raw = self._channel.stream_stream("/srdh.v1.Srdh/OccludedStream", request_serializer=None,
                                                                response_deserializer=pb.OccludedResponse.FromString)
        self.timeout = timeout
        token = token if token is not None else os.environ.get("SRDH_TOKEN")
        self.credentials, self.token = credentials, token  # srdh.AttachedTracer(client, ...) opens its channel with them
        self._metadata = [("authorization", f"Bearer {token}")] if token else None

    def close(self):
        with self._shm_lock:
            if self._region is not None:
                self._region.close()
                self._region = None
        self._channel.close()

    def _region_for(self, nbytes: int, transport: Optional[str]):
        """The client's one region, grown to at least nbytes (lock held), or None for the bytes path.
        An error only when shared memory was asked for and cannot be had."""
        transport = transport or self.transport
        if transport not in _TRANSPORTS:
            raise ValueError(f"transport must be one of {_TRANSPORTS}, not {transport!r}")
        if transport == "bytes" or (transport == "auto" and (self._shm_failed or not is_local_target(self.target))):
            return None
        if self._region is not None and self._region.size >= nbytes:
            return self._region
        size = max(nbytes, 2 * self._region.size if self._region else 0, 1 << 20)
        if self._region is not None:
            self._region.close()
            self._region = None
        try:
            self._region = SharedRegion(self._stub, self._metadata, size)
        except (Error, OSError) as e:
            if transport == "shm":
                code = e.code if isinstance(e, Error) else grpc.StatusCode.UNAVAILABLE
                raise Error(code, f"transport shm: cannot use shared memory: {e}") from None
            self._shm_failed = True
            return None
        return self._region

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _kw(self):
        return {"timeout": self.timeout, "metadata": self._metadata}

    # --- scenes ---------------------------------------------------------------------------

    def upload(self, path: str, name: Optional[str] = None, chunk_bytes: int = 1 << 20, precision: str = "default") -> str:
        """Uploads the scene at `path` with its companion files; returns its id (the same
        content again returns the stored scene's id). precision: the scene's default for
        queries that do not say ("fast", "robust", or the server's); uploading again with
        another value replaces it."""
        if precision not in _PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(_PRECISIONS)}, not {precision!r}")
        root, main, files = upload_plan(path)

        def chunks() -> Iterator[pb.UploadSceneChunk]:
            header = pb.UploadHeader(main_file=main, name=name or os.path.splitext(main)[0],
                                     default_precision=_PRECISIONS[precision])
            for rel in files:
                header.files.add(path=rel, size=os.path.getsize(os.path.join(root, rel)))
            yield pb.UploadSceneChunk(header=header)
            for rel in files:
                with open(os.path.join(root, rel), "rb") as f:
                    for block in iter(lambda: f.read(chunk_bytes), b""):
                        yield pb.UploadSceneChunk(data=pb.FileData(path=rel, data=block))

        return _call(self._stub.UploadScene, chunks(), **self._kw()).scene_id

    def upload_mesh(self, positions, indices, name: Optional[str] = None, precision: str = "default") -> str:
        """Uploads raw triangles: positions (N, 3) float32 (float64 is rounded), indices (M, 3)
        integers, triangle k = indices[k]. Returns the id, the one raw_scene_id_of computes: a
        hash of the arrays' bytes, so the same arrays give the same id however they were made,
        but not the id of an OBJ or glTF file holding the same triangles (that id hashes the
        file). Arrays already C-contiguous little-endian float32 and uint32 (or int32) are not
        copied before the message is made. Errors as mesh_arrays; the server's own limits
        (--max-triangles, --max-scene-mib) come back as srdh.Error RESOURCE_EXHAUSTED."""
        if precision not in _PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(_PRECISIONS)}, not {precision!r}")
        p, t = mesh_arrays(positions, indices)
        message = _raw_upload_message(p, t, name or "mesh", _PRECISIONS[precision])
        call = self._channel.stream_unary("/srdh.v1.Srdh/UploadScene", request_serializer=None,
                                          response_deserializer=pb.SceneInfo.FromString)
        return _call(call, iter((message,)), **self._kw()).scene_id

    def scene(self, scene_id: str) -> pb.SceneInfo:
        return _call(self._stub.GetScene, pb.GetSceneRequest(scene_id=scene_id), **self._kw())

    def scenes(self) -> list:
        return list(_call(self._stub.ListScenes, pb.ListScenesRequest(), **self._kw()).scenes)

    def delete(self, scene_id: str):
        _call(self._stub.DeleteScene, pb.DeleteSceneRequest(scene_id=scene_id), **self._kw())

    # --- queries ---------------------------------------------------------------------------

    def _occluded_request(self, scene, data, tree, kernel, layout, want_steps, batch=0, precision="default",
                          alpha="default", stats="default"):
        return pb.OccludedRequest(scene_id=scene, rays=data, want_steps=want_steps, batch=batch,
                                  **query_fields(tree, kernel, layout, precision, alpha, stats))

    def occluded(self, scene: str, rays, tree: str = "auto", kernel: str = "front-to-back", layout: str = "default",
                 want_steps: bool = False, precision: str = "default", alpha: str = "default", stats: str = "default",
                 transport: Optional[str] = None):
        """One batch: a bool array, True where the ray is occluded. With want_steps, also the
        per-ray traversal steps (uint32) of the binary counted traversal: (occluded, steps).
        layout: "wide" (one ray at a time), "stream" (the same wide tree walked by octant ray
        streams: the same answers), "binary" (counted), or "default" (wide for a named tree; with
        tree "auto", the layout the server measured fastest).
        precision: "fast" (Moller-Trumbore), "robust" (watertight) or the server's default.
        alpha: "exact" (masks honoured), "opaque" (alpha-tested triangles solid) or the server's.
        stats: what the query adds to the server's statistics: "sampled", "exact", "off", or the
        server's default. transport: this call's ("auto", "shm", "bytes"; None: the client's).
        A bad value of any option is a ValueError naming it, before any call."""
        query_fields(tree, kernel, layout, precision, alpha, stats)
        a = _rays_array(rays)
        occ = None
        with self._shm_lock:
            region = self._region_for(BATCH_OFFSET + batch_bytes(len(a)), transport) if len(a) else None
            if region is not None:
                req = self._occluded_request(scene, b"", tree, kernel, layout, want_steps, precision=precision, alpha=alpha, stats=stats)
                shm = region.fill(BATCH_OFFSET, a)
                if not want_steps and region.has_doorbell:
                    # The doorbell: no call per batch (steps do not fit its control block: those go by call).
                    region.bind(req)
                    r = region.ring(BATCH_OFFSET, len(a), self.timeout)
                else:
                    req.shm.CopyFrom(shm)
                    r = _call(self._stub.Occluded, req, **self._kw())
                occ = region.answers(BATCH_OFFSET, len(a))
                self.last_transport = "shm"
        if occ is None:
            r = _call(self._stub.Occluded, self._occluded_request(scene, a.tobytes(), tree, kernel, layout, want_steps, precision=precision,
                                                                  alpha=alpha, stats=stats),
                      **self._kw())
            occ = np.unpackbits(np.frombuffer(r.occluded, dtype=np.uint8), bitorder="little")[: r.ray_count].astype(bool)
            self.last_transport = "bytes"
        if want_steps:
            return occ, np.array(r.steps, dtype=np.uint32)
        return occ

    def occluded_columns(self, scene: str, org, dir, maxt, *, tmin=None, active=None, out=None, batch_rays: int = 1 << 20,
                         in_flight: int = 4, tree: str = "auto", kernel: str = "front-to-back", layout: str = "default",
                         precision: str = "default", alpha: str = "default", stats: str = "default", transport: Optional[str] = None,
                         skip_unsendable: bool = False, info: Optional[dict] = None) -> np.ndarray:
        """Occlusion of rays given as columns, as srdh.LocalTracer.occluded takes them: org and
        dir as (x, y, z) (three arrays, an object with .x .y .z such as Mitsuba's Point3f, or a
        (3, N) array), maxt an array (or one number for all), tmin an array or None (0), active
        a uint8 or bool mask or None. Every array is read where it lies (numpy, or Dr.Jit after
        dr.eval), float32 and contiguous, else a ValueError naming it.

        Only the active lanes are sent, packed by the native extension straight where they go:
        into the shared-memory region (transport shm or auto on this host; the doorbell, no call
        per batch), or into the request's bytes (one copy of the rays, into the message). Their
        answers are written into `out` (uint8 or bool, N elements, default a new bool array;
        inactive lanes False), read straight from the region or the response. A bad active ray
        is a ValueError naming its lane, before anything is sent; with skip_unsendable, it is not
        sent and answers False (as a renderer's NaN or degenerate rays). Past batch_rays active
        rays, an OccludedStream of batches (in_flight outstanding), each packed as it is sent
        into its slot of the region or its request's bytes. Query options as occluded's.
        info: a dict given "rays" (the rays sent), "transport", and the seconds of "pack" (the
        rays packed), "call" (sent, answered) and "unpack" (the answers written)."""
        query_fields(tree, kernel, layout, precision, alpha, stats)
        native = _need_native()
        ox, oy, oz = _columns(org, "org")
        dx, dy, dz = _columns(dir, "dir")
        n = _length(ox)
        cols = (ox, oy, oz, dx, dy, dz, tmin, _maxt(maxt, n), active)
        out = np.empty(n, np.bool_) if out is None else out
        if skip_unsendable:
            # The lanes to send marked in `out` itself, then read from it as the mask (the
            # answers overwrite it lane by lane, each after its mark is read).
            m = native.mark_sendable(*cols, out)
            cols = cols[:-1] + (out,)
            active = out
        else:
            m = native.count_active(active, n, out)
        t = [time.perf_counter()]
        q = {"tree": tree, "kernel": kernel, "layout": layout, "precision": precision, "alpha": alpha, "stats": stats}
        if m == 0:
            t += [t[0], t[0]]
            native.unpack_answers(np.zeros(0, np.uint8), 0, 0, active, out)
        elif m > batch_rays:
            self._columns_stream(scene, cols, m, out, batch_rays, in_flight, transport, q, t)
        elif not self._columns_by_shm(scene, cols, m, out, transport, q, t):
            self._columns_by_bytes(scene, cols, m, out, q, t)
        t.append(time.perf_counter())
        if info is not None:
            info.update(rays=m, transport=self.last_transport if m else None, pack=t[1] - t[0], call=t[2] - t[1], unpack=t[3] - t[2])
        return out

    def _columns_by_shm(self, scene, cols, m, out, transport, q, t) -> bool:
        """occluded_columns' one batch through the region, if there is one: packed into it,
        the doorbell rung (or Occluded called without one), the answers read from it."""
        native = _need_native()
        with self._shm_lock:
            region = self._region_for(BATCH_OFFSET + batch_bytes(m), transport)
            if region is None:
                return False
            native.pack_rays(*cols, region.view, BATCH_OFFSET)
            t.append(time.perf_counter())
            req = self._occluded_request(scene, b"", want_steps=False, **q)
            if region.has_doorbell:
                region.bind(req)
                r = region.ring(BATCH_OFFSET, m, self.timeout)
            else:
                req.shm.CopyFrom(pb.SharedBatch(region_id=region.id, rays_offset=BATCH_OFFSET, ray_count=m,
                                                answers_offset=BATCH_OFFSET + 32 * m))
                r = _call(self._stub.Occluded, req, **self._kw())
            t.append(time.perf_counter())
            if r.ray_count != m:
                raise Error(grpc.StatusCode.INTERNAL, f"shm: the server answered {r.ray_count} rays of {m}")
            native.unpack_answers(region.view, BATCH_OFFSET + 32 * m, m, cols[-1], out)
            self.last_transport = "shm"
        return True

    def _columns_stream(self, scene, cols, m, out, batch_rays, in_flight, transport, q, t):
        """occluded_columns past batch_rays: an OccludedStream of batches of batch_rays active
        lanes (the last the rest), each packed as it is sent straight into its slot of the region
        (one per batch in flight) or into its request's bytes, each answer spread into `out`
        as it comes; up to in_flight outstanding. t gains the time to the first batch's packing
        ("pack") and the rest ("call")."""
        native = _need_native()
        active, n = cols[-1], _length(cols[0])
        marks = np.empty(n, np.uint8)
        if native.mark_sendable(*cols, marks) != m:
            # A bad ray is refused here, naming its lane, before the stream opens (the batches
            # are packed on gRPC's thread, where an error would only cancel the call).
            lane = int(np.flatnonzero((marks == 0) & (np.ones(n, bool) if active is None else np.asarray(active, dtype=bool)))[0])
            native.pack_rays(*cols, np.empty(32, np.uint8), 0, lane, lane + 1)
        bounds = native.batch_bounds(active, n, batch_rays)
        batches = len(bounds) - 1
        window = threading.Semaphore(max(1, in_flight))
        slots = max(1, min(in_flight, batches))
        slot_bytes = batch_bytes(batch_rays)
        with self._shm_lock:
            region = self._region_for(BATCH_OFFSET + slots * slot_bytes, transport)
            self.last_transport = "shm" if region is not None else "bytes"

            def requests():
                for b in range(batches):
                    window.acquire()
                    req = self._occluded_request(scene if b == 0 else "", b"", want_steps=False, batch=b, **q)
                    if region is None:
                        message, _ = native.request_bytes(req.SerializeToString(), *cols, bounds[b], bounds[b + 1])
                    else:
                        at = BATCH_OFFSET + (b % slots) * slot_bytes
                        k = native.pack_rays(*cols, region.view, at, bounds[b], bounds[b + 1])
                        req.shm.CopyFrom(pb.SharedBatch(region_id=region.id, rays_offset=at, ray_count=k, answers_offset=at + 32 * k))
                        message = req.SerializeToString()
                    if b == 0:
                        t.append(time.perf_counter())
                    yield message

            got = 0
            for r in _call(self._occluded_stream_raw, requests(), **self._kw()):
                if not 0 <= r.batch < batches:
                    raise Error(grpc.StatusCode.INTERNAL, f"stream: an answer for batch {r.batch} of {batches}")
                lo, hi = bounds[r.batch], bounds[r.batch + 1]
                if region is not None:
                    at = BATCH_OFFSET + (r.batch % slots) * slot_bytes
                    native.unpack_answers(region.view, at + 32 * r.ray_count, r.ray_count, active, out, lo, hi)
                else:
                    native.unpack_answers(np.frombuffer(r.occluded, dtype=np.uint8), 0, r.ray_count, active, out, lo, hi)
                got += 1
                window.release()
        if got != batches:
            raise Error(grpc.StatusCode.INTERNAL, f"stream ended after {got} of {batches} batches")
        t.append(time.perf_counter())

    def _columns_by_bytes(self, scene, cols, m, out, q, t):
        """occluded_columns' one batch in the messages: the request serialized once with its
        rays packed into it natively, the answer bits spread from the response."""
        native = _need_native()
        prefix = self._occluded_request(scene, b"", want_steps=False, **q).SerializeToString()
        message, _ = native.request_bytes(prefix, *cols)
        t.append(time.perf_counter())
        r = _call(self._occluded_raw, message, **self._kw())
        t.append(time.perf_counter())
        if r.ray_count != m or len(r.occluded) < (m + 7) // 8:
            raise Error(grpc.StatusCode.INTERNAL, f"the server answered {r.ray_count} rays of {m}")
        native.unpack_answers(np.frombuffer(r.occluded, dtype=np.uint8), 0, m, cols[-1], out)
        self.last_transport = "bytes"

    def occluded_stream(self, scene: str, rays, batch_rays: int = 65536, in_flight: int = 4, tree: str = "auto",
                        kernel: str = "front-to-back", layout: str = "default", precision: str = "default",
                        alpha: str = "default", stats: str = "default", transport: Optional[str] = None) -> np.ndarray:
        """Many batches on one OccludedStream with up to `in_flight` outstanding; answers in
        order, as one bool array. tree, kernel, layout, precision, alpha and stats: as
        occluded's, checked before anything is sent and set on every batch of the stream (on
        both transports). transport: as occluded's (through shared memory, one slot of the
        region per batch in flight)."""
        if batch_rays < 1:
            raise ValueError(f"batch_rays must be at least 1, not {batch_rays!r}")
        query_fields(tree, kernel, layout, precision, alpha, stats)  # a bad value: ValueError before the stream opens
        a = _rays_array(rays)
        n = len(a)
        batches = max(1, (n + batch_rays - 1) // batch_rays) if n else 0
        out = np.zeros(n, dtype=bool)
        in_flight = max(1, in_flight)
        window = threading.Semaphore(in_flight)
        slots = max(1, min(in_flight, batches))
        slot_bytes = batch_bytes(min(batch_rays, n))
        with self._shm_lock:
            region = self._region_for(BATCH_OFFSET + slots * slot_bytes, transport) if n else None
            self.last_transport = "shm" if region is not None else "bytes"

            def requests():
                for b in range(batches):
                    window.acquire()
                    part = a[b * batch_rays:(b + 1) * batch_rays]
                    req = self._occluded_request(scene if b == 0 else "", b"" if region else part.tobytes(), tree, kernel, layout, False,
                                                 batch=b, precision=precision, alpha=alpha, stats=stats)
                    if region is not None:
                        req.shm.CopyFrom(region.fill(BATCH_OFFSET + (b % slots) * slot_bytes, part))
                    yield req

            got = 0
            for r in _call(self._stub.OccludedStream, requests(), **self._kw()):
                begin = r.batch * batch_rays
                if region is not None:
                    out[begin:begin + r.ray_count] = region.answers(BATCH_OFFSET + (r.batch % slots) * slot_bytes, r.ray_count)
                else:
                    bits = np.unpackbits(np.frombuffer(r.occluded, dtype=np.uint8), bitorder="little")[: r.ray_count]
                    out[begin:begin + r.ray_count] = bits.astype(bool)
                got += 1
                window.release()
        if got != batches:
            raise Error(grpc.StatusCode.INTERNAL, f"stream ended after {got} of {batches} batches")
        return out

    def intersect(self, scene: str, rays) -> dict:
        """Closest hits: a dict of arrays, t (float32, inf for a miss), triangle (uint32,
        0xffffffff for a miss), uv (N, 2) float32, normal (N, 3) float32."""
        r = _call(self._stub.Intersect, pb.IntersectRequest(scene_id=scene, rays=_rays_bytes(rays), packed_only=True), **self._kw())
        return {"t": np.frombuffer(r.t, dtype="<f4"), "triangle": np.frombuffer(r.triangle, dtype="<u4"),
                "uv": np.frombuffer(r.uv, dtype="<f4").reshape(-1, 2), "normal": np.frombuffer(r.normal, dtype="<f4").reshape(-1, 3)}

    # --- ray sets, rebuilds, statistics --------------------------------------------------

    def submit_rays(self, scene: str, rays, chunk_rays: int = 65536) -> pb.SubmitRaysResponse:
        data = _rays_bytes(rays)

        def requests():
            yield pb.SubmitRaysRequest(scene_id=scene, rays=data[: chunk_rays * 32])
            for off in range(chunk_rays * 32, len(data), chunk_rays * 32):
                yield pb.SubmitRaysRequest(rays=data[off:off + chunk_rays * 32])

        return _call(self._stub.SubmitRays, requests(), **self._kw())

    def rebuild(self, scene: str, wait: bool = True, on_status: Optional[Callable[[pb.RebuildStatus], None]] = None):
        """Starts a rebuild; returns its job id, or with wait=True its final RebuildStatus
        (Error if it failed or was cancelled)."""
        job = _call(self._stub.Rebuild, pb.RebuildRequest(scene_id=scene), **self._kw()).job_id
        if not wait:
            return job
        last = None
        for s in _call(self._stub.WatchRebuild, pb.WatchRebuildRequest(job_id=job), **self._kw()):
            last = s
            if on_status:
                on_status(s)
        if last is None or last.phase != pb.PHASE_DONE:
            raise Error(grpc.StatusCode.ABORTED, f"rebuild {job}: {pb.Phase.Name(last.phase) if last else 'no status'}"
                        f"{': ' + last.error if last and last.error else ''}")
        return last

    def stats(self, scene: str = "") -> pb.GetStatsResponse:
        return _call(self._stub.GetStats, pb.GetStatsRequest(scene_id=scene), **self._kw())


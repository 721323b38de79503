"""srdh for Mitsuba 3: Mitsuba rays answered by srdh's engine, either in this process
("embedded": a srdh.LocalTracer made from the scene's world-space triangles, kept per scene),
by srdh-server ("service": the triangles uploaded, the rays sent), or in this process on the
server's trees ("attached": a srdh.AttachedTracer over the uploaded triangles, kept per scene,
the server's versions streamed in, the traffic reported), and a direct-lighting integrator,
`srdh_direct`, whose shadow rays all go to one of them.

    import mitsuba as mi, srdh, srdh.mitsuba as smi
    mi.set_variant("llvm_ad_rgb")          # embedded: a CPU (llvm or scalar) variant; service: any
    scene = mi.load_file("scene.xml")
    occluded = smi.ray_test(scene, rays)                  # embedded: mi.Bool, as scene.ray_test(rays)
    image = mi.render(scene, integrator=smi.integrator(emitter_samples=4), spp=16)   # embedded
    client = srdh.Client("127.0.0.1:50051")
    sid = smi.upload(client, scene)        # world-space triangles of every mesh and instance
    occluded = smi.ray_test(client, sid, rays)            # mi.Bool, as scene.ray_test(rays)
    integrator = smi.integrator(client, sid)              # or {"type": "srdh_direct", ...}
    image = mi.render(scene, integrator=integrator, spp=16)
    occluded = smi.ray_test(scene, rays, mode="attached", client=client)   # uploads, attaches, keeps it
    image = mi.render(scene, integrator=smi.integrator(client, mode="attached"), spp=16)

Mitsuba is imported when a function here is first called (install it with the package's
`mitsuba` extra), so `import srdh` never needs it. What is modelled and what is not:
docs/clients.md, "Mitsuba 3".
"""
from __future__ import annotations

import sys
import time
import weakref
from typing import Callable, Optional

import numpy as np

from .client import _TRANSPORTS, Client, query_fields
from .attached import AttachedTracer
from .local import LocalTracer, _need_native, _pool_library, default_threads

# Past this magnitude the server refuses a ray (docs/design.md: Embree's FLT_LARGE); such rays,
# and rays with a NaN, no direction or a negative maxt, are answered "not occluded" here without
# being sent, which is what Mitsuba's own traversal answers for them in practice.
_LARGE = 1.844e18
# What srdh_transport passes on: the options Client.occluded and Client.occluded_stream both take.
_STREAM_QUERY = ("tree", "kernel", "layout", "precision", "alpha", "stats", "transport")
# Where the rays are answered: "embedded" (srdh.LocalTracer in this process), "service"
# (srdh-server through a srdh.Client), "attached" (srdh.AttachedTracer in this process, on the
# server's trees).
MODES = ("embedded", "service", "attached")
# What LocalTracer.occluded takes per call in embedded mode.
_EMBEDDED_QUERY = ("tree", "precision", "alpha", "threads", "sample", "info")


def _modules():
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        raise ImportError(f"srdh.mitsuba needs Mitsuba 3 ({e}); install the package's extra: "
                          "pip install \"./client/python[mitsuba]\"") from None
    if mi.variant() is None:
        raise RuntimeError("srdh.mitsuba: no Mitsuba variant is set; call mi.set_variant(...) first")
    return mi, dr


# --- the scene's triangles -----------------------------------------------------------------


def _children(obj):
    """The objects `obj.traverse` reports, as (name, object) pairs."""
    mi, _ = _modules()
    found = []

    class Callback(mi.TraversalCallback):
        def put(self, name, value, *rest):  # (name, value, flags[, ...]) across Mitsuba releases
            if isinstance(value, mi.Object):
                found.append((name, value))

    obj.traverse(Callback())
    return found


def _mesh_arrays(mesh):
    """A mesh's vertex positions (N, 3) float32 and faces (M, 3) uint32, as Mitsuba holds them
    (world space: Mitsuba applies a mesh's to_world when it loads it)."""
    p = np.asarray(mesh.vertex_positions_buffer().numpy(), dtype=np.float32).reshape(-1, 3)
    f = np.asarray(mesh.faces_buffer().numpy(), dtype=np.uint32).reshape(-1, 3)
    return p, f


def _refuse(shape, where: str):
    kind = shape.class_name()
    sid = shape.id() or "(no id)"
    raise ValueError(f"srdh.mitsuba: shape {sid!r}{where} is a {kind}, not a triangle mesh; srdh holds triangles only "
                     "(replace it by a mesh, e.g. an OBJ or PLY of it, or leave it out of the scene)")


def _group_arrays(group):
    """A shapegroup's meshes, in its local space, as one (positions, faces) pair."""
    ps, fs, base = [], [], 0
    for name, child in _children(group):
        if not hasattr(child, "is_mesh"):
            continue
        if not child.is_mesh():
            _refuse(child, f" in shapegroup {group.id()!r}")
        p, f = _mesh_arrays(child)
        ps.append(p)
        fs.append(f + np.uint32(base))
        base += len(p)
    if not ps:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(ps), np.concatenate(fs)


def _bbox(b):
    return np.array([b.min.x, b.min.y, b.min.z], np.float64).ravel(), np.array([b.max.x, b.max.y, b.max.z], np.float64).ravel()


def _transformed_bbox(m, lo, hi):
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    w = corners @ m.T
    w = w[:, :3] / w[:, 3:4]
    return w.min(axis=0), w.max(axis=0)


def _instance_matrix(inst):
    mi, _ = _modules()
    m = mi.traverse(inst)["to_world"].matrix
    return np.array(m, dtype=np.float64).reshape(4, 4)


def _instance_group(inst, groups):
    """The shapegroup an instance draws. Mitsuba's Python API does not name it, so it is found
    by what it must match: the instance's primitive count and its bounding box (the group's box
    under the instance's to_world). Several groups that match with different triangles are
    refused rather than guessed."""
    m = _instance_matrix(inst)
    want_lo, want_hi = _bbox(inst.bbox())
    count = inst.effective_primitive_count()
    matches = []
    for g in groups:
        if g["count"] != count or len(g["faces"]) == 0:
            continue
        lo, hi = _transformed_bbox(m, g["lo"], g["hi"])
        tol = 1e-4 * max(1.0, float(np.abs(np.concatenate([want_lo, want_hi])).max()))
        if np.all(np.abs(lo - want_lo) <= tol) and np.all(np.abs(hi - want_hi) <= tol):
            matches.append(g)
    distinct = {(g["positions"].tobytes(), g["faces"].tobytes()) for g in matches}
    if len(distinct) != 1:
        why = "no shapegroup" if not matches else f"{len(distinct)} different shapegroups"
        raise ValueError(f"srdh.mitsuba: instance {inst.id()!r}: {why} match its box and primitive count; "
                         "cannot tell which triangles it draws")
    return m, matches[0]


def scene_triangles(scene):
    """The scene's world-space triangles: (positions (N, 3) float32, indices (M, 3) uint32).
    Every mesh as Mitsuba holds it (rectangles and cubes are meshes in Mitsuba 3), then every
    instance's shapegroup under its to_world (the product taken in double, rounded once to
    float32). Other shapes (sphere, disk, cylinder, curves, SDF grids, ellipsoids) are refused
    with a ValueError naming them."""
    ps, fs, base = [], [], 0
    groups = None
    for shape in scene.shapes():
        name = shape.class_name()
        if shape.is_mesh():
            p, f = _mesh_arrays(shape)
        elif name == "Instance":
            if groups is None:
                groups = []
                for _, obj in _children(scene):
                    if hasattr(obj, "is_mesh") and "ShapeGroup" in obj.class_name():
                        gp, gf = _group_arrays(obj)
                        lo, hi = _bbox(obj.bbox())
                        groups.append({"positions": gp, "faces": gf, "count": len(gf), "lo": lo, "hi": hi})
            m, g = _instance_group(shape, groups)
            local = g["positions"].astype(np.float64)
            w = local @ m[:3, :3].T + m[:3, 3]
            p, f = w.astype(np.float32), g["faces"]
        else:
            _refuse(shape, "")
        ps.append(p)
        fs.append(f + np.uint32(base))
        base += len(p)
    if not ps:
        raise ValueError("srdh.mitsuba: the scene has no shapes")
    return np.concatenate(ps), np.concatenate(fs)


def upload(client: Client, scene, name: Optional[str] = None, precision: str = "default") -> str:
    """Uploads the world-space triangles of `scene` (a loaded mi.Scene; see scene_triangles) as
    one raw-triangle upload; returns the scene id. Writes no files. Alpha (a `mask` BSDF's
    opacity) is not sent: a raw upload has no alpha, and every triangle is opaque, as
    scene.ray_test also treats it."""
    positions, indices = scene_triangles(scene)
    return client.upload_mesh(positions, indices, name=name or "mitsuba", precision=precision)


# --- rays ----------------------------------------------------------------------------------


def pack_rays(rays, active=True):
    """The rays of a mi.Ray3f that are worth sending, packed as the wire's (M, 8) float32
    records (ox oy oz tmin dx dy dz tmax, tmin 0: Mitsuba's rays start at their origin), and
    their lanes (a mi.UInt32 of M indices). Packed by one Dr.Jit kernel; the numpy array is a
    view of its result. Lanes left out: inactive ones, and those with a NaN or huge coordinate,
    no direction, or a NaN or negative maxt."""
    mi, dr = _modules()
    o, d, maxt = rays.o, rays.d, mi.Float(rays.maxt)
    n = dr.width(rays)
    keep = mi.Bool(active) & (maxt >= 0)
    for v in (o.x, o.y, o.z, d.x, d.y, d.z):
        keep &= dr.abs(v) <= _LARGE  # false for NaN
    keep &= (d.x != 0) | (d.y != 0) | (d.z != 0)
    if dr.width(keep) != n:
        keep = dr.full(mi.Bool, True, n) & keep
    lanes = dr.compress(keep)
    m = dr.width(lanes)
    if m == 0:
        return lanes, np.zeros((0, 8), np.float32)
    packed = dr.zeros(mi.Float, 8 * m)
    at = dr.arange(mi.UInt32, m) * 8
    for k, v in ((0, o.x), (1, o.y), (2, o.z), (4, d.x), (5, d.y), (6, d.z), (7, maxt)):
        dr.scatter(packed, dr.gather(mi.Float, v, lanes), at + k)
    dr.eval(packed)
    return lanes, packed.numpy().reshape(m, 8)


def unpack_answers(lanes, occluded: np.ndarray, n: int):
    """A mi.Bool of n lanes: True at lanes[i] where occluded[i]."""
    mi, dr = _modules()
    out = dr.zeros(mi.Bool, n)
    if len(occluded):
        dr.scatter(out, mi.Bool(np.ascontiguousarray(occluded, dtype=bool)), lanes)
    return out


def srdh_transport(client: Client, scene_id: str, batch_rays: int = 1 << 20, in_flight: int = 4, **query) -> Callable:
    """A transport over the client's channel: one Occluded call for up to batch_rays rays, an
    OccludedStream of batches past that. `query`: the options both carry alike, whatever the
    pass's size: Client.occluded's tree, kernel, layout, precision, alpha, stats, and transport
    ("auto", "shm": the client's shared-memory region, "bytes"). Anything else is a TypeError
    here, and a bad value a ValueError, before any ray is sent. The callable's `options` are
    the same choices as Client.occluded_columns' keywords (ray_test's own path: the columns
    packed natively where they are sent)."""
    unknown = sorted(set(query) - set(_STREAM_QUERY))
    if unknown:
        raise TypeError(f"srdh_transport: unknown query option(s) {', '.join(unknown)}; "
                        f"it takes {', '.join(_STREAM_QUERY)}")
    if batch_rays < 1:
        raise ValueError(f"srdh_transport: batch_rays must be at least 1, not {batch_rays!r}")
    # A bad value fails now, not at the first pass large enough to stream.
    query_fields(**{k: v for k, v in query.items() if k != "transport"})
    if query.get("transport") not in (None, *_TRANSPORTS):
        raise ValueError(f"transport must be one of {_TRANSPORTS}, not {query['transport']!r}")

    def send(packed: np.ndarray) -> np.ndarray:
        if len(packed) <= batch_rays:
            return client.occluded(scene_id, packed, **query)
        return client.occluded_stream(scene_id, packed, batch_rays=batch_rays, in_flight=in_flight, **query)

    send.options = dict(query, batch_rays=batch_rays, in_flight=in_flight)  # what Client.occluded_columns takes
    return send


def _check_mode(mode: str):
    if mode not in MODES:
        raise ValueError(f"srdh.mitsuba: mode must be one of {MODES}, not {mode!r}")


def ray_test(first, *args, mode: Optional[str] = None, **kw):
    """scene.ray_test(rays, active) answered by srdh: a mi.Bool, True where a ray hits a
    triangle within [0, rays.maxt]. Inactive lanes answer False.

    ray_test(scene, rays, active=True, mode="embedded", tracer=None, timings=None, **query):
    in this process, by the scene's srdh.LocalTracer (local_tracer(scene), made at the first
    call and kept; or `tracer`); query: LocalTracer.occluded's tree, precision, alpha, threads,
    sample, info.

    ray_test(scene, rays, active=True, mode="attached", client=None, scene_id=None, tracer=None,
    timings=None, **query): in this process on the server's trees, by the scene's
    srdh.AttachedTracer (attached_tracer(scene, client, scene_id): the scene's triangles uploaded
    through `client` unless scene_id names them, attached at the first call and kept; or
    `tracer`); client: a srdh.Client or a server address (default $SRDH_SERVER); query as
    embedded.

    ray_test(client, scene_id, rays, active=True, transport=None, timings=None, **query)
    (mode "service", the default with a client): by srdh-server (_ray_test_service).

    Mitsuba's shadow rays (Interaction.spawn_ray_to) already end a shadow epsilon short of
    their target, so their maxt is used as it is. Rays with a NaN or huge coordinate, no
    direction, or a NaN or negative maxt are answered False without being traced, which is
    what Mitsuba's own traversal answers for them in practice."""
    mi, _ = _modules()
    if isinstance(first, mi.Scene):
        mode = mode or "embedded"
        _check_mode(mode)
        if mode == "service":
            raise ValueError("srdh.mitsuba.ray_test: mode 'service' takes a client and a scene id: ray_test(client, scene_id, rays)")
        if mode == "attached":
            return _ray_test_attached(first, *args, **kw)
        if "client" in kw or "scene_id" in kw:
            raise TypeError("srdh.mitsuba.ray_test (embedded): client and scene_id are mode 'attached''s (mode='attached')")
        return _ray_test_embedded(first, *args, **kw)
    mode = mode or "service"
    _check_mode(mode)
    if mode != "service":
        raise ValueError(f"srdh.mitsuba.ray_test: mode {mode!r} takes the mi.Scene: ray_test(scene, rays, mode={mode!r})")
    return _ray_test_service(first, *args, **kw)


def _ray_test_service(client: Optional[Client], scene_id: str, rays, active=True, transport=None,
                      timings: Optional[dict] = None, **query):
    """ray_test(client, scene_id, rays, ...): scene.ray_test(rays, active) answered by srdh-server: a mi.Bool, True where a ray hits a
    triangle within [0, rays.maxt]. Mitsuba's shadow rays (Interaction.spawn_ray_to) already
    end a shadow epsilon short of their target, so their maxt is sent as it is. Inactive lanes
    are not sent and answer False.

    transport: None, "auto", "shm" or "bytes": Client.occluded_columns with that transport
    (default the client's). The rays' columns are evaluated (ray_columns: nothing is
    launched for evaluated arrays) and read where Dr.Jit holds them; the native extension
    marks the lanes worth sending and packs them straight into the client's shared-memory
    region (shm) or into the request's bytes, and writes the
    answers into a numpy array that the returned mi.Bool maps without a copy (on a GPU variant,
    whose arrays are not in host memory, the rays go as the hook's, packed by Dr.Jit). Or a
    callable (the hook for other transports) taking the packed (M, 8) float32 rays (pack_rays)
    and returning M bools.
    query: srdh_transport's batch_rays and in_flight, and the query options it carries on every
    request (tree, kernel, layout, precision, alpha, stats), whatever the number of rays.
    timings: a dict to which "pack", "rpc" and "unpack" seconds are added."""
    out, _ = _service_answers(client, scene_id, rays, active, transport, timings, **query)
    return out


def _service_answers(client, scene_id, rays, active, transport, timings, **query):
    """(answers as a mi.Bool, the number of rays sent) for _ray_test_service and srdh_direct."""
    mi, dr = _modules()
    if transport is not None and not isinstance(transport, str):
        return _service_by_hook(rays, active, transport, timings)
    send = srdh_transport(client, scene_id, transport=transport, **query)  # the options checked, as the hook's
    if not _host_variant():  # a GPU variant's arrays: packed by Dr.Jit, read back as numpy
        return _service_by_hook(rays, active, send, timings)
    t0 = time.perf_counter()
    org, dir, maxt, act = ray_columns(rays, active)
    t1 = time.perf_counter()
    out = np.empty(dr.width(rays), np.bool_)
    info = {}
    # Dr.Jit's workers, done with the rays' kernel, would spin for work for milliseconds on the
    # cores a local server answers on: parked asleep for the call (where their pool is found).
    park = _parked_pool()
    try:
        client.occluded_columns(scene_id, org, dir, maxt, active=act, out=out, skip_unsendable=True, info=info, **send.options)
    finally:
        if park is not None:
            park.release()
    t2 = time.perf_counter()
    answers = mi.Bool(out)  # Dr.Jit maps the numpy buffer (it holds a reference): no copy
    t3 = time.perf_counter()
    if timings is not None:
        for k, v in (("pack", t1 - t0 + info["pack"]), ("rpc", info["call"]), ("unpack", info["unpack"] + t3 - t2)):
            timings[k] = timings.get(k, 0.0) + v
    return answers, info["rays"]


def _parked_pool():
    """Dr.Jit's workers parked asleep (srdh._native.PoolPark), or None where its pool is not
    found (a drjit without nanothread beside it): the call then goes as it is."""
    try:
        return _need_native().PoolPark(_pool_library("drjit"))
    except ValueError:
        return None


def _service_by_hook(rays, active, transport, timings):
    """_service_answers through a transport callable: the rays packed as (M, 8) records by Dr.Jit."""
    mi, dr = _modules()
    t0 = time.perf_counter()
    n = dr.width(rays)
    lanes, packed = pack_rays(rays, active)
    t1 = time.perf_counter()
    occluded = transport(packed) if len(packed) else np.zeros(0, bool)
    if len(occluded) != len(packed):
        raise RuntimeError(f"srdh.mitsuba: the transport answered {len(occluded)} rays of {len(packed)}")
    t2 = time.perf_counter()
    out = unpack_answers(lanes, occluded, n)
    dr.eval(out)
    t3 = time.perf_counter()
    if timings is not None:
        for k, v in (("pack", t1 - t0), ("rpc", t2 - t1), ("unpack", t3 - t2)):
            timings[k] = timings.get(k, 0.0) + v
    return out, len(packed)


# --- embedded: the engine in this process --------------------------------------------------

_tracers = {}  # id(scene) -> (weak or strong reference to the scene, {options: LocalTracer})


def _closed_with(k):
    """The weak reference's callback: the scene is gone; its tracers are closed."""
    def gone(_ref):
        entry = _tracers.pop(k, None)
        if entry is not None:
            for t in entry[1].values():
                t.close()
    return gone


def _entry(scene):
    """(reference to the scene, {key: tracer}) kept for `scene`."""
    entry = _tracers.get(id(scene))
    if entry is not None and entry[0]() is not scene:
        entry = None
    if entry is None:
        try:
            ref = weakref.ref(scene, _closed_with(id(scene)))
        except TypeError:  # not weakly referenceable: held until forget(scene)
            ref = (lambda s: (lambda: s))(scene)
        entry = (ref, {})
        _tracers[id(scene)] = entry
    return entry


def local_tracer(scene, **options) -> LocalTracer:
    """The srdh.LocalTracer of `scene` (its world-space triangles, scene_triangles), made at the
    first call with these options and kept for the scene while it lives (forget(scene) drops
    it). options: LocalTracer's (threads: default every core; pool: default "drjit", the calls
    run on Dr.Jit's thread pool; precision "fast"; learn, ...)."""
    options.setdefault("threads", default_threads())
    options.setdefault("pool", "drjit")
    key = tuple(sorted(options.items()))
    entry = _entry(scene)
    tracer = entry[1].get(key)
    if tracer is None:
        positions, indices = scene_triangles(scene)
        tracer = LocalTracer(positions, indices, **options)
        entry[1][key] = tracer
    return tracer


def attached_tracer(scene, client=None, scene_id: Optional[str] = None, **options) -> AttachedTracer:
    """The srdh.AttachedTracer of `scene` on a server (mode "attached"): made at the first call
    with this server, scene id and options, and kept for the scene while it lives (forget(scene)
    closes it). client: a srdh.Client, or a server address (default $SRDH_SERVER); scene_id:
    the server's id of the scene's triangles (scene_triangles), default: uploaded through the
    client (upload: the same arrays, so the same triangles bit for bit). options:
    AttachedTracer's (threads: default every core; pool: default "drjit"; precision "fast";
    learn, sample_share, ...)."""
    if client is None or isinstance(client, str):
        client = Client(client)
    options.setdefault("threads", default_threads())
    options.setdefault("pool", "drjit")
    positions = indices = None
    if not scene_id:
        positions, indices = scene_triangles(scene)
        scene_id = client.upload_mesh(positions, indices, name="mitsuba")
    key = ("attached", client.target, scene_id) + tuple(sorted(options.items()))
    entry = _entry(scene)
    tracer = entry[1].get(key)
    if tracer is None:
        if positions is None:
            positions, indices = scene_triangles(scene)
        tracer = AttachedTracer(client, scene_id, positions, indices, **options)
        entry[1][key] = tracer
    return tracer


def _ray_test_attached(scene, rays, active=True, client=None, scene_id: Optional[str] = None, tracer: Optional[AttachedTracer] = None,
                       timings: Optional[dict] = None, **query):
    if tracer is None:
        tracer = attached_tracer(scene, client, scene_id)
    return _ray_test_embedded(scene, rays, active, tracer=tracer, timings=timings, **query)


def forget(scene):
    """Drops the LocalTracers and AttachedTracers kept for `scene` (local_tracer,
    attached_tracer), closing them."""
    entry = _tracers.pop(id(scene), None)
    if entry is not None:
        for t in entry[1].values():
            t.close()


def _full(mi, dr, v, n):
    """v as an array of n lanes (a width-1 array or a literal broadcast)."""
    return v if dr.width(v) == n else dr.gather(type(v), v, dr.zeros(mi.UInt32, n))


def ray_columns(rays, active=True):
    """The columns a native path reads for a mi.Ray3f (LocalTracer.occluded in embedded and
    attached modes, Client.occluded_columns in service mode): ((o.x, o.y, o.z), (d.x, d.y,
    d.z), maxt, active or None for every lane), evaluated (nothing is launched for arrays that
    are evaluated already, as a renderer's shadow rays are), with no copy and no mask kernel:
    the lanes worth tracing are found natively as the rays are read (LocalTracer's
    skip_invalid, Client.occluded_columns' skip_unsendable: the same rule as pack_rays')."""
    mi, dr = _modules()
    n = dr.width(rays)
    cols = [_full(mi, dr, v, n) for v in (rays.o.x, rays.o.y, rays.o.z, rays.d.x, rays.d.y, rays.d.z, mi.Float(rays.maxt))]
    act = None if active is True else _full(mi, dr, mi.Bool(active), n)
    dr.eval(*cols, *(() if act is None else (act,)))
    # The LLVM backend runs kernels asynchronously: the native path reads this memory next, so
    # this is the one wait a pass needs.
    dr.sync_thread()
    return tuple(cols[0:3]), tuple(cols[3:6]), cols[6], act


def _ray_test_embedded(scene, rays, active=True, tracer: Optional[LocalTracer] = None, timings: Optional[dict] = None, **query):
    mi, dr = _modules()
    unknown = sorted(set(query) - set(_EMBEDDED_QUERY))
    if unknown:
        raise TypeError(f"srdh.mitsuba.ray_test (embedded): unknown option(s) {', '.join(unknown)}; it takes {', '.join(_EMBEDDED_QUERY)}")
    t0 = time.perf_counter()
    tracer = tracer or local_tracer(scene)
    n = dr.width(rays)
    org, dir, maxt, act = ray_columns(rays, active)
    t1 = time.perf_counter()
    out = np.empty(n, np.bool_)
    tracer.occluded(org, dir, maxt, active=act, out=out, skip_invalid=True, **query)
    t2 = time.perf_counter()
    answers = mi.Bool(out)  # Dr.Jit maps the numpy buffer (it holds a reference): no copy
    t3 = time.perf_counter()
    if timings is not None:
        for k, v in (("pack", t1 - t0), ("trace", t2 - t1), ("unpack", t3 - t2)):
            timings[k] = timings.get(k, 0.0) + v
    return answers


# --- the integrator ------------------------------------------------------------------------


def _mis(a, b):
    """The power heuristic, 0 where both are 0."""
    mi, dr = _modules()
    a2, b2 = a * a, b * b
    return dr.select(a2 + b2 > 0, a2 / (a2 + b2), 0)


def _integrator_class():
    mi, _ = _modules()
    from .mitsuba_direct import SrdhDirectBase

    # nanobind types take one base: the methods are copied onto a subclass of Mitsuba's.
    methods = {k: v for k, v in vars(SrdhDirectBase).items() if k not in ("__dict__", "__weakref__")}
    return type("SrdhDirect", (mi.SamplingIntegrator,), methods)


_registered = set()


def _host_variant() -> bool:
    """Whether the variant's arrays are in host memory (scalar, llvm), as the tracers need."""
    return (_modules()[0].variant() or "").startswith(("scalar", "llvm"))


def register():
    """Registers `srdh_direct` for the current Mitsuba variant (done by integrator(); call it
    before loading a scene description that names srdh_direct)."""
    mi, _ = _modules()
    variant = mi.variant()
    if variant not in _registered:
        cls = _integrator_class()
        mi.register_integrator("srdh_direct", lambda props: cls(props))
        _registered.add(variant)


def integrator(client: Optional[Client] = None, scene_id: Optional[str] = None, **props):
    """An srdh_direct integrator: with `client` (and `scene_id`, or the scene uploaded at its
    first render) mode "attached" by default ("service" with a transport named); without, "embedded" (unless $SRDH_SERVER or a
    server property names one). props: the integrator's properties (mode="embedded",
    emitter_samples=4, visibility="mitsuba", ...)."""
    mi, _ = _modules()
    register()
    d = {"type": "srdh_direct", **props}
    if scene_id:
        d["scene_id"] = scene_id
    it = mi.load_dict(d)
    if client is not None:
        it.client = client
    return it


# A scene description may name srdh_direct once the variant is set: registered on import when
# Mitsuba is already imported with a variant.
if "mitsuba" in sys.modules:
    try:
        register()
    except (ImportError, RuntimeError):
        pass

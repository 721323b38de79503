"""srdh.LocalTracer: the engine in Python's own process ("embedded" mode), no server.

    import numpy as np, srdh
    t = srdh.LocalTracer(positions, indices, threads=4)      # (N, 3) float32, (M, 3) integers
    out = np.empty(n, np.bool_)
    t.occluded((ox, oy, oz), (dx, dy, dz), maxt, active=mask, out=out)   # columns, written into out
    t.occluded(rays)                                         # or (N, 8) float32 rays, the wire's order
    t.wait_for_rebuild(60); print(t.stats()["version"])

It is client/local_tracer.h's srdh::LocalTracer (the native module srdh._native, built with
the package): the server's engine, its checks and its trees, answering on the caller's threads
bit for bit as srdh-server answers, and learning by itself (a share of each call's rays sampled
into a reservoir, an SRDH tree rebuilt in a background thread and swapped in).

Rays are read where they lie, never copied on the way in: every array (numpy, Dr.Jit after
dr.eval, anything speaking DLPack or the buffer protocol, on the CPU) must be float32 (active
and out: uint8 or bool) and contiguous; anything else is refused with a ValueError naming the
argument and saying what it must be. The answers are written into `out`, the caller's array.
The GIL is released while the engine traces. A bad ray is a ValueError naming its index.
"""
from __future__ import annotations

import glob
import os
import sys
from typing import Optional

import numpy as np

try:
    from . import _native
except ImportError as e:  # the package was built without its extension
    _native = None
    _NATIVE_ERROR = e

TREES = ("auto", "srdh", "sah", "embree")
PRECISIONS = ("fast", "robust")
POOLS = ("tbb", "drjit")


def _pool_library(pool: str) -> str:
    """The native engine's pool argument: "" for its own TBB threads, or the path of the
    nanothread library that the imported drjit loaded (Dr.Jit's thread pool)."""
    if pool == "tbb":
        return ""
    if pool != "drjit":
        raise ValueError(f"pool must be one of {POOLS}, not {pool!r}")
    dr = sys.modules.get("drjit")
    if dr is None:
        raise ValueError("pool 'drjit': drjit is not imported in this process (import drjit, or pool='tbb')")
    found = sorted(glob.glob(os.path.join(os.path.dirname(dr.__file__), "libnanothread.*")))
    if not found:
        raise ValueError(f"pool 'drjit': no libnanothread beside {dr.__file__} (pool='tbb' runs on the engine's own threads)")
    return found[0]


def _need_native():
    if _native is None:
        raise ImportError(f"srdh.LocalTracer needs the package's native extension srdh._native, which did not import "
                          f"({_NATIVE_ERROR}); reinstall the package from the repository (pip install ./client/python)")
    return _native


def _length(a) -> int:
    shape = getattr(a, "shape", None)
    if shape is not None and len(shape) >= 1:
        return int(shape[0])
    return len(a)


def _columns(v, name: str):
    """(x, y, z) of `v`: an object with .x, .y, .z (Mitsuba's Point3f, Vector3f), a sequence of
    three columns, or a (3, N) array (its rows are contiguous). An (N, 3) array is refused:
    its columns are strided, and srdh reads memory as it lies."""
    if hasattr(v, "x") and hasattr(v, "y") and hasattr(v, "z"):
        return v.x, v.y, v.z
    if isinstance(v, np.ndarray):
        if v.ndim == 2 and v.shape[0] == 3:
            return v[0], v[1], v[2]
        raise ValueError(f"{name}: a numpy array of shape {v.shape}; pass three columns (x, y, z), a (3, N) array, "
                         "or all the rays as one (N, 8) array (for an (N, 3) array: tuple(np.ascontiguousarray(a.T)))")
    if isinstance(v, (tuple, list)) and len(v) == 3:
        return tuple(v)
    raise ValueError(f"{name}: not three columns (x, y, z); got {type(v).__name__}")


def _maxt(maxt, n: int):
    if isinstance(maxt, (int, float)):
        return np.full(n, maxt, np.float32)  # one value for every ray: the only array made here
    return maxt


def _scene_arrays(positions, indices):
    """positions as contiguous float32 and indices as contiguous uint32, checked: integers,
    none negative, each fitting 32 bits (the engine checks the rest, naming it)."""
    p = np.ascontiguousarray(positions, dtype=np.float32)
    i = np.asarray(indices)
    if i.dtype.kind not in "iu":
        raise ValueError(f"indices: {i.dtype} values; they must be integers")
    if i.dtype.kind == "i" and i.size and i.min() < 0:
        raise ValueError(f"indices: index {int(i.min())} at position {int(np.argmin(i.ravel()))} is negative")
    if i.size and i.max() > 0xFFFFFFFF:
        raise ValueError(f"indices: index {int(i.max())} does not fit 32 bits")
    return p, np.ascontiguousarray(i, dtype=np.uint32)


class _Queries:
    """The queries LocalTracer and AttachedTracer (srdh/attached.py) share, on the native
    engine in self._t (srdh._native.Engine)."""

    _t = None

    def _engine(self):
        t = self._t
        if t is None:
            raise ValueError(f"{type(self).__name__} is closed")
        return t

    def occluded(self, org, dir=None, maxt=None, *, tmin=None, active=None, out=None, steps=None, tree: str = "auto",
                 precision: Optional[str] = None, alpha: Optional[str] = None, threads: int = 0, sample: bool = True,
                 skip_invalid: bool = False, info: Optional[dict] = None):
        """Occlusion of each ray: True (1) where a triangle is hit with t in [tmin, maxt].

        Either columns, occluded(org, dir, maxt, tmin=None, active=None): org and dir as (x, y, z)
        (three arrays, an object with .x .y .z such as Mitsuba's Point3f, or a (3, N) array),
        maxt an array (or one number for all), tmin an array or None (0), active a uint8 or
        bool mask or None (an inactive ray answers False and is not traced, not checked); or
        occluded(rays) with rays an (N, 8) float32 array (ox oy oz tmin dx dy dz tmax).

        out: a uint8 or bool array of N elements, written in place and returned (default: a new
        bool array). steps: a uint32 array of N, given each ray's exact traversal steps.
        tree: auto (Embree until a rebuild has timed the trees, then the fastest), srdh, sah,
        embree. precision, alpha, threads (0): this call's, else the tracer's. sample: False
        keeps this call out of the learning. skip_invalid: a ray the checks refuse (a NaN or
        huge coordinate, no direction, a NaN or negative maxt) answers False untraced, as an
        inactive one, instead of a ValueError. info: a dict given the tree, kind and version
        that answered, and the steps' sum with `steps`."""
        t = self._engine()
        if dir is None:
            if maxt is not None or tmin is not None or active is not None:
                raise TypeError("occluded(rays) takes no maxt, tmin or active: they are the (N, 8) array's columns")
            n = _length(org)
            out = np.empty(n, np.bool_) if out is None else out
            got = t.occluded_rays(org, out, steps, tree, precision, alpha, int(threads), bool(sample), bool(skip_invalid))
        else:
            if maxt is None:
                raise TypeError("occluded(org, dir, maxt): maxt is missing")
            ox, oy, oz = _columns(org, "org")
            dx, dy, dz = _columns(dir, "dir")
            n = _length(ox)
            out = np.empty(n, np.bool_) if out is None else out
            got = t.occluded_columns(ox, oy, oz, dx, dy, dz, tmin, _maxt(maxt, n), active, out, steps, tree, precision, alpha,
                                     int(threads), bool(sample), bool(skip_invalid))
        if info is not None:
            info.update(zip(("tree", "kind", "version", "traversal_steps"), got))
        return out

    def intersect(self, rays, threads: int = 0) -> dict:
        """Closest hits of (N, 8) float32 rays, on the wide SAH tree, as the server's Intersect:
        a dict of t (float32, inf for a miss), triangle (uint32, 0xffffffff for a miss) and uv
        (N, 2) float32, views of one array filled in place. Teaches nothing."""
        n = _length(rays)
        hits = np.empty((n, 4), np.float32)
        self._engine().intersect(rays, hits, int(threads))
        return {"t": hits[:, 0], "triangle": hits[:, 1].view(np.uint32), "uv": hits[:, 2:4]}

    @property
    def version(self) -> int:
        """The version of the snapshot answering now."""
        return self._engine().version


class LocalTracer(_Queries):
    """One scene's trees and Embree scene in this process (srdh::LocalTracer).

    positions: (V, 3) float32 (or anything numpy turns into it); indices: (T, 3) non-negative
    integers. Both are copied once into the tracer's scene. Options (docs/clients.md, "The
    embedded library"): threads per call (the calling thread is one of them), precision of
    our trees' triangle test ("fast" or "robust"; Embree's scene is always robust), alpha,
    learn (sample each call's rays and rebuild in the background), sample_share,
    max_sampled_rays, min_rebuild_rays, rebuild_drift (0: drift never rebuilds),
    build_threads (0: every core), rotate_passes, refine; pool: where a call's blocks run when
    threads > 1, "tbb" (the engine's own threads) or "drjit" (Dr.Jit's thread pool, drjit
    imported: a renderer's calls run on the threads that ran its last kernel, which otherwise
    spin beside the engine's). ValueError for a bad scene or option, naming it."""

    def __init__(self, positions, indices, *, threads: int = 1, precision: str = "fast", alpha: str = "exact",
                 learn: bool = True, sample_share: float = 1.0 / 32, max_sampled_rays: int = 65536,
                 min_rebuild_rays: int = 4096, rebuild_drift: float = 0.10, build_threads: int = 0,
                 rotate_passes: int = 4, refine: bool = True, pool: str = "tbb"):
        native = _need_native()
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, not {precision!r}")
        p, i = _scene_arrays(positions, indices)
        self._t = native.Tracer(p, i, int(threads), precision, alpha, bool(learn), float(sample_share), int(max_sampled_rays),
                                int(min_rebuild_rays), float(rebuild_drift), int(build_threads), int(rotate_passes), bool(refine),
                                _pool_library(pool))
        self.threads = int(threads)

    def submit_rays(self, rays):
        """Adds (N, 8) float32 rays to the reservoir whole (a pre-render's shadow rays), and
        starts a rebuild when the policy says so (with learn)."""
        self._t.submit_rays(rays)

    def rebuild(self, wait: bool = False, timeout_s: float = 600.0) -> bool:
        """Starts a rebuild from the reservoir now (or after the one running); with wait, waits
        for it (wait_for_rebuild's answer). RuntimeError (FAILED_PRECONDITION) with fewer than
        16 rays held."""
        self._t.rebuild()
        return self.wait_for_rebuild(timeout_s) if wait else True

    def wait_for_rebuild(self, timeout_s: float = 600.0) -> bool:
        """Waits, without the GIL, until no rebuild is asked or running; False if timeout_s
        passed first."""
        return self._t.wait_for_rebuild(float(timeout_s))

    def stats(self) -> dict:
        """version (1, then one more per rebuild), tree and kind that auto answers on, layout,
        auto_reason, rays_answered, rays_sampled, reservoir_rays, fresh_rays, rebuilds_done,
        rebuilds_failed, last_error, last_build_ms, last_all_hits_ms,
        last_predicted_step_reduction, rebuilding, bytes_held."""
        return self._t.stats()

    def close(self):
        """Cancels a running build and frees the scene (also when the tracer is collected)."""
        self._t = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def default_threads() -> int:
    """Threads for a renderer's calls: every core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)

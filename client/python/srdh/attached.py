"""srdh.AttachedTracer: the engine in Python's process on a server's trees ("attached" mode).

    import numpy as np, srdh
    sid = srdh.Client("127.0.0.1:50051").upload_mesh(positions, indices)
    with srdh.AttachedTracer("127.0.0.1:50051", sid, positions, indices, threads=4) as t:
        out = np.empty(n, np.bool_)
        t.occluded((ox, oy, oz), (dx, dy, dz), maxt, active=mask, out=out)   # as srdh.LocalTracer
        t.wait_for_version(2, 60); print(t.stats()["version"], t.stats()["connected"])

Between srdh.LocalTracer (no server) and srdh.Client (every ray to the server): the rays are
answered here, on the caller's threads, by the engine srdh.LocalTracer runs (srdh._native), but
on the trees srdh-server keeps for the scene; the server learns from this process's traffic and
rebuilds. It is client/attached_tracer.h's protocol (docs/service.md, "Attached clients") with
the transport kept in Python:

- a watch thread holds a WatchTree stream on the package's own grpcio channel (srdh.Client's:
  the same target forms, TLS credentials and token), puts each version's chunks together and
  hands the whole bundle to the native side, which decodes and checks it with the server's own
  code (server/engine/tree_bundle.h: checksums, every tree and wide layout validated over this
  process's copy of the scene, the scene digest) and swaps it in, or refuses it (the last good
  version keeps answering; stats() says why);
- the native side samples `sample_share` of each call's rays into a bounded queue, and a report
  thread sends them with the rays answered and calls made through ReportTraffic every
  `report_every` seconds (a failed report puts its rays back in the queue);
- with the server gone it keeps answering on its last version, `connected` turns false, and it
  opens a new watch after `backoff_min`, doubling to `backoff_max` (asking only for versions
  above the one it holds).

No gRPC is linked into the native module: why, docs/clients.md ("srdh.AttachedTracer").
"""
from __future__ import annotations

import atexit
import logging
import threading
import weakref
from typing import Optional

import grpc
import numpy as np

from ._errors import Error
from .client import Client
from .local import PRECISIONS, _need_native, _pool_library, _Queries, _scene_arrays
from .v1 import srdh_pb2 as pb

_log = logging.getLogger("srdh.attached")

# absl status codes (the native side's) are gRPC's.
_CODES = {c.value[0]: c for c in grpc.StatusCode}
# Before the first version is in: errors another try would meet again (as client/attached_tracer.cc).
_FATAL = (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.PERMISSION_DENIED, grpc.StatusCode.UNAUTHENTICATED,
          grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.UNIMPLEMENTED)
_open = weakref.WeakSet()  # closed at exit, so that no watch thread outlives the interpreter's gRPC


@atexit.register
def _close_all():
    for t in list(_open):
        try:
            t.close()
        except Exception:  # noqa: BLE001 - exiting anyway
            pass


class _Assembler:
    """One version's TreeUpdate chunks put back together, each checked against the ones before
    (client/attached_tracer.cc's BundleAssembler): a chunk out of order or past the bundle's
    size, a bundle over max_bytes, or a version that ends without its last chunk drops the
    version (take's error says why) until the next one begins."""

    def __init__(self, max_bytes: int):
        self.max = max_bytes
        self.buf = None
        self.filled = 0
        self.version = 0
        self.skipping = True

    def take(self, m):
        """(the whole bundle once m is its last chunk, else None; an error, or "")."""
        error = ""
        if m.offset == 0:
            if not self.skipping:  # the version before never sent its last chunk
                error = f"version {self.version}: truncated, {self.filled} bytes and no last chunk before version {m.version}"
            self.buf, self.filled, self.version = None, 0, m.version
            self.skipping = m.bundle_bytes > self.max
            if self.skipping:
                error += f"version {m.version}: a tree bundle of {m.bundle_bytes} bytes is over max_bundle_bytes {self.max}"
            else:
                self.buf = bytearray(m.bundle_bytes)
        if self.skipping:
            return None, error
        if (m.version != self.version or m.offset != self.filled or m.bundle_bytes != len(self.buf)
                or m.bundle_bytes < self.filled + len(m.data)):
            self.skipping, self.buf = True, None
            return None, f"version {m.version}: chunk at {m.offset} out of order or past the bundle's {m.bundle_bytes} bytes"
        self.buf[self.filled:self.filled + len(m.data)] = m.data
        self.filled += len(m.data)
        if not m.last:
            return None, error
        out, self.buf, self.skipping = self.buf, None, True  # the next version starts at offset 0
        if self.filled != len(out):
            return None, f"version {m.version}: truncated, {self.filled} of {len(out)} bytes"
        return out, error

    def held(self) -> int:
        return len(self.buf) if self.buf is not None else 0


class AttachedTracer(_Queries):
    """The engine in this process on the trees srdh-server keeps for scene `scene_id`.

    target: the server (host:port, unix:PATH, a comma-separated list: srdh.Client's forms), or
    a srdh.Client (its target, credentials and token; the tracer opens its own channel).
    scene_id: the scene on it. positions (V, 3) float32 and indices (T, 3) integers: this
    process's copy of that scene, the arrays it was uploaded from (Client.upload_mesh), copied
    once; checked against the server's by digest at attach (another copy is srdh.Error
    FAILED_PRECONDITION). credentials, token: as srdh.Client takes them (token default
    $SRDH_TOKEN; the query role suffices).

    Options: threads per call, precision ("fast", "robust") and alpha ("exact", "opaque") of
    the answers (this process's: set them to the server's defaults, or the scene's, as
    docs/clients.md says), learn (False: nothing sampled for the server), sample_share (0.01:
    the server's --sample-traffic default), max_queued_rays (the oldest dropped beyond it),
    max_report_rays (per ReportTraffic), report_every, backoff_min, backoff_max (seconds),
    first_tree_timeout (seconds the constructor waits for the first version: srdh.Error
    UNAVAILABLE past it), max_bundle_bytes, client_name (in the server's log), pool (where a
    call's blocks run: "tbb" or "drjit", as srdh.LocalTracer's).

    The constructor returns once the first version answers. The queries are srdh.LocalTracer's
    (occluded, intersect, submit_rays: the same columns and arrays, read where they lie, answers
    into the caller's array, the GIL released); Rebuild is the server's (Client.rebuild)."""

    def __init__(self, target: str, scene_id: str, positions, indices, *, credentials: Optional[grpc.ChannelCredentials] = None,
                 token: Optional[str] = None, threads: int = 1, precision: str = "fast", alpha: str = "exact", learn: bool = True,
                 sample_share: float = 0.01, max_queued_rays: int = 65536, max_report_rays: int = 65536,
                 report_every: float = 0.25, backoff_min: float = 0.1, backoff_max: float = 5.0,
                 first_tree_timeout: float = 120.0, max_bundle_bytes: int = 1 << 32, client_name: str = "srdh-attached-python",
                 pool: str = "tbb"):
        native = _need_native()
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, not {precision!r}")
        if max_report_rays < 1:
            raise ValueError(f"max_report_rays must be at least 1, not {max_report_rays!r}")
        if not (0 < backoff_min <= backoff_max):
            raise ValueError(f"backoff_min ({backoff_min!r}) and backoff_max ({backoff_max!r}): want 0 < min <= max")
        if isinstance(target, Client):
            credentials = credentials if credentials is not None else target.credentials
            token = token if token is not None else target.token
            target = target.target
        p, i = _scene_arrays(positions, indices)
        core = native.Attached(p, i, str(scene_id), int(threads), precision, alpha, bool(learn), float(sample_share),
                               int(max_queued_rays), _pool_library(pool))
        self.scene_id = str(scene_id)
        self.target = target
        self.threads = int(threads)
        self._core = core
        self._max_report = int(max_report_rays)
        self._report_every = float(report_every)
        self._backoff = (float(backoff_min), float(backoff_max))
        self._max_bundle = int(max_bundle_bytes)
        self._name = client_name.encode()[:128].decode(errors="ignore")
        # The channel's own reconnect backoff follows ours: a watch tried after backoff_max finds
        # the channel trying too, not waiting out grpc's default (up to 120 s).
        ms = (int(backoff_min * 1000), int(backoff_max * 1000))
        self._client = Client(target, credentials=credentials, token=token,
                              channel_options=[("grpc.initial_reconnect_backoff_ms", ms[0]), ("grpc.min_reconnect_backoff_ms", ms[0]),
                                               ("grpc.max_reconnect_backoff_ms", ms[1])])
        self._lock = threading.Condition()
        self._stop = threading.Event()
        self._report_lock = threading.Lock()
        self._call = None  # the open WatchTree call, to cancel it
        self._connected = False
        self._fatal = None
        self._reconnects = self._refused = self._server_version = self._receiving = 0
        self._last_error = ""
        self._reported_answered = self._reported_calls = self._sent = self._reports = self._reports_failed = 0
        self._reporter = None
        self._watcher = threading.Thread(target=self._watch_loop, name=f"srdh-attached-watch {self.scene_id[:12]}", daemon=True)
        self._watcher.start()
        _open.add(self)
        with self._lock:
            self._lock.wait_for(lambda: core.has_tree() or self._fatal is not None, timeout=first_tree_timeout)
            failed = None if core.has_tree() else (self._fatal or Error(
                grpc.StatusCode.UNAVAILABLE, f"no tree version of scene {self.scene_id} from {target} within {first_tree_timeout:g} s: "
                f"{self._last_error}"))
        if failed is not None:
            self.close()
            raise failed
        self._t = core  # the queries (_Queries) answer from here on
        self._reporter = threading.Thread(target=self._report_loop, name=f"srdh-attached-report {self.scene_id[:12]}", daemon=True)
        self._reporter.start()

    # --- the watch -------------------------------------------------------------------------

    def _watch_loop(self):
        backoff = self._backoff[0]
        first = True
        while not self._stop.is_set():
            if not first:
                with self._lock:
                    self._reconnects += 1
            first = False
            code, details, was_connected = self._read_stream()
            with self._lock:
                self._connected = False
                if self._stop.is_set():
                    return
                if code != grpc.StatusCode.OK:
                    self._last_error = f"watch: {code.name}: {details}"
                if not self._core.has_tree() and code in _FATAL:
                    self._fatal = Error(code, details)
                    self._lock.notify_all()
                    return
            if was_connected:
                backoff = self._backoff[0]
            if self._stop.wait(backoff):
                return
            backoff = min(backoff * 2, self._backoff[1])

    def _read_stream(self):
        """One WatchTree stream, its bundles applied as they complete: (its status code, details,
        whether the server took the watch)."""
        core = self._core
        req = pb.WatchTreeRequest(scene_id=self.scene_id, after_version=core.version if core.has_tree() else 0)
        call = self._client._stub.WatchTree(req, metadata=self._client._metadata)
        with self._lock:
            if self._stop.is_set():
                call.cancel()
                return grpc.StatusCode.CANCELLED, "closed", False
            self._call = call
        was_connected = False
        fatal = None
        try:
            if any(k == "srdh-watch" for k, _ in (call.initial_metadata() or ())):  # the server took the watch
                with self._lock:
                    self._connected = was_connected = True
            assembler = _Assembler(self._max_bundle)
            for m in call:
                bundle, error = assembler.take(m)
                with self._lock:
                    self._receiving = assembler.held()
                    self._server_version = max(self._server_version, m.version)
                    if error:
                        self._refused += 1
                        self._last_error = f"refused: {error}"
                        _log.warning("srdh attached: scene %s: %s", self.scene_id, self._last_error)
                if bundle is None:
                    continue
                code, message = self._apply(bundle, assembler.version)
                del bundle
                if code != grpc.StatusCode.OK and not core.has_tree() and code in _FATAL:
                    fatal = (code, message)
                    call.cancel()
                    break
            code, details = call.code(), call.details() or ""
        except grpc.RpcError as e:
            code, details = e.code(), e.details() or ""
        finally:
            with self._lock:
                self._call = None
                self._receiving = 0
        if fatal is not None:
            return fatal[0], fatal[1], was_connected
        return code, details, was_connected

    def _apply(self, bundle: bytearray, version: int):
        """Decodes, checks and swaps in one bundle (the native side), or counts its refusal."""
        core = self._core
        before = core.version if core.has_tree() else None
        code, message = core.apply(np.frombuffer(bundle, np.uint8), int(version))
        code = _CODES.get(code, grpc.StatusCode.UNKNOWN)
        with self._lock:
            if code != grpc.StatusCode.OK:
                self._refused += 1
                answers = f"version {before} answers on" if before is not None else "none yet"
                self._last_error = f"version {version} refused, {answers}: {message}"
                _log.warning("srdh attached: scene %s: %s", self.scene_id, self._last_error)
            self._lock.notify_all()
        return code, message

    # --- the reports -----------------------------------------------------------------------

    def _report_loop(self):
        while not self._stop.wait(self._report_every):
            self._report_once(5.0)

    def _report_once(self, timeout: float) -> Optional[Error]:
        """One ReportTraffic: the rays answered and calls made since the last, and up to
        max_report_rays queued rays. None when sent (or nothing to send), else the error (the
        rays back in the queue)."""
        core = self._core
        with self._report_lock:
            answered = core.stats()["rays_answered"] - self._reported_answered
            calls = core.calls - self._reported_calls
            rays = core.take_rays(self._max_report)
            if answered == 0 and not rays:
                return None
            req = pb.ReportTrafficRequest(scene_id=self.scene_id, version=core.version, rays_answered=answered, batches=calls,
                                          sampled_rays=rays, client=self._name)
            try:
                resp = self._client._stub.ReportTraffic(req, timeout=timeout, metadata=self._client._metadata)
            except grpc.RpcError as e:
                core.put_back(rays)
                err = Error(e.code(), e.details() or "")
                with self._lock:
                    self._reports_failed += 1
                    self._last_error = f"report: {e.code().name}: {e.details() or ''}"
                return err
            with self._lock:
                self._reported_answered += answered
                self._reported_calls += calls
                self._sent += resp.rays_accepted
                self._reports += 1
            return None

    def flush(self):
        """Sends a report now (the rays answered since the last, and up to max_report_rays
        queued rays); srdh.Error if it failed (its rays stay queued)."""
        self._engine()
        err = self._report_once(5.0)
        if err is not None:
            raise err

    # --- the rest --------------------------------------------------------------------------

    def submit_rays(self, rays):
        """Queues (N, 8) float32 rays whole for the server's ray set (sent with the next report;
        below the write role the server takes at most --sample-traffic of the rays reported
        answered)."""
        self._engine().submit_rays(rays)

    def wait_for_version(self, version: int, timeout: float = 600.0) -> bool:
        """Waits, without the GIL, until a version of at least `version` answers; False if
        `timeout` seconds passed first (or the tracer was closed)."""
        return self._engine().wait_for_version(int(version), float(timeout))

    def stats(self) -> dict:
        """srdh.LocalTracer's (version answering, tree and kind auto answers on, layout,
        auto_reason, rays_answered, rays_sampled, ...), and connected (the watch is open now),
        reconnects (watches opened after the first), versions_received, bundles_refused,
        server_version (the newest the server sent: above version only after a refusal),
        last_error (of the last refused bundle, lost watch or failed report), queued_rays,
        dropped_rays, rays_reported, rays_sent (taken into the server's ray set), reports,
        reports_failed, calls, bytes_held (the snapshot's scene and trees, the queue and a
        bundle being received)."""
        d = self._engine().stats()
        with self._lock:
            d.update(connected=self._connected, reconnects=self._reconnects, bundles_refused=self._refused, server_version=max(self._server_version, d["version"]),
                     last_error=self._last_error, rays_reported=self._reported_answered, rays_sent=self._sent,
                     reports=self._reports, reports_failed=self._reports_failed)
            d["bytes_held"] += self._receiving
        return d

    def close(self):
        """Ends the watch, sends a last report (briefly), joins the threads and frees the scene
        and trees. Queries after it are a ValueError."""
        if self._stop.is_set() and self._watcher is None:
            return
        self._stop.set()
        with self._lock:
            call = self._call
        if call is not None:
            call.cancel()
        self._core.wake()
        for th in (self._watcher, self._reporter):
            if th is not None and th is not threading.current_thread():
                th.join()
        self._watcher = self._reporter = None
        if self._t is not None:
            self._report_once(0.5)  # what was answered since the last report
        self._t = None
        self._client.close()
        _open.discard(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

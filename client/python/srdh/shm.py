"""Shared-memory batches for a client on the server's host (srdh.v1 RegisterRegion,
OccludedRequest.shm and DoorbellBind; docs/clients.md, "Shared memory").

A region is a sealed memfd mapped here and registered with the server while its RegisterRegion
stream is open. Its first BATCH_OFFSET bytes are a doorbell's control block (the layout of
srdh/v1/doorbell.h beside the proto): once bound to a query, each batch costs a futex wake
instead of a gRPC call.
"""
from __future__ import annotations

import ctypes
import fcntl
import itertools
import mmap
import os
import platform
import queue
import time
from typing import Optional

import grpc
import numpy as np

from ._errors import Error, _call
from .v1 import srdh_pb2 as pb

_REGION_SERIAL = itertools.count()

DOORBELL_BYTES = 4096  # kDoorbellBytes: the control block at the region's start
BATCH_OFFSET = DOORBELL_BYTES  # batches start after it

# Control block fields (srdh/v1/doorbell.h): u32 words, then u64 words.
_RING, _DONE, _CLOSED, _PAYLOAD_SIZE, _CODE = 0, 1, 2, 3, 4  # u32 index
_RAYS_OFFSET, _RAY_COUNT, _ANSWERS_OFFSET, _BATCH = 3, 4, 5, 6  # u64 index
_PAYLOAD = 64

_FUTEX_WAIT, _FUTEX_WAKE = 0, 1
_SYS_FUTEX = {"x86_64": 202, "aarch64": 98}.get(platform.machine())
_libc = ctypes.CDLL(None, use_errno=True)
_CODES = {c.value[0]: c for c in grpc.StatusCode}


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _futex(addr: int, op: int, value: int, timeout: Optional[float] = None):
    ts = None
    if timeout is not None:
        ts = ctypes.byref(_Timespec(int(timeout), int((timeout % 1) * 1e9)))
    _libc.syscall(ctypes.c_long(_SYS_FUTEX), ctypes.c_void_p(addr), ctypes.c_int(op), ctypes.c_uint32(value), ts, None,
                  ctypes.c_int(0))


def is_local_target(target: str) -> bool:
    """Whether `target` is this host: unix:PATH, localhost, 127.x.y.z or [::1] (with a port)."""
    if target.startswith(("unix:", "unix-abstract:")):
        return True
    for scheme in ("dns:///", "ipv4:", "ipv6:"):
        if target.startswith(scheme):
            target = target[len(scheme):]
    if "," in target:
        return False
    return target.startswith(("127.", "localhost:", "[::1]:")) or target == "localhost"


def batch_bytes(n: int) -> int:
    """Bytes one batch of n rays takes in a region: its rays, then its answer bits, 64-aligned."""
    return (32 * n + (n + 7) // 8 + 63) // 64 * 64


def hand_over(socket_name: str, nonce: str, fd: int):
    """Sends the memfd `fd` with `nonce` to the server's abstract handoff socket `socket_name`
    ("@name", from RegisterRegionResponse.handoff_socket) and checks its one-line answer;
    srdh.Error naming the refusal otherwise."""
    import socket
    if not socket_name.startswith("@") or not nonce:
        raise Error(grpc.StatusCode.UNAVAILABLE, "shm: the server named no descriptor handoff socket")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        try:
            s.connect("\0" + socket_name[1:])
        except OSError as e:
            raise Error(grpc.StatusCode.UNAVAILABLE, f"shm: cannot hand the memfd to {socket_name}: {e}") from None
        sent = None
        try:
            socket.send_fds(s, [nonce.encode()], [fd])
        except OSError as e:
            # A server that refuses the peer answers and closes before reading: its answer is
            # still there to read, and says why.
            sent = e
        try:
            answer = s.recv(512, socket.MSG_DONTWAIT if sent else 0).decode(errors="replace").strip()
        except OSError as e:
            answer = ""
            sent = sent or e
        if sent and answer in ("", "ok"):
            raise Error(grpc.StatusCode.UNAVAILABLE, f"shm: cannot hand the memfd to {socket_name}: {sent}")
    if answer != "ok":
        raise Error(grpc.StatusCode.FAILED_PRECONDITION, f"shm: the server refused the memfd: {answer or 'no answer'}")


class SharedRegion:
    """A sealed memfd of `size` bytes (sealed against shrinking and growing), mapped here and
    registered with the server while its RegisterRegion stream is open; close() ends the stream
    (the server unmaps it). `name` is the memfd's name, as /proc/PID/maps shows it."""

    def __init__(self, stub, metadata, size: int):
        self.size = size
        self.name = f"srdh-shm-{os.getpid()}-{next(_REGION_SERIAL)}"
        self.fd = os.memfd_create(self.name, os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
        self.map = self.view = self._call = self._u32 = self._u64 = None
        self._outbox = queue.Queue()
        self._bound = None  # the serialized request the doorbell is bound to
        self._ring = 0
        try:
            os.ftruncate(self.fd, size)
            fcntl.fcntl(self.fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_SEAL)
            self.map = mmap.mmap(self.fd, size)
            self.view = np.frombuffer(self.map, dtype=np.uint8)
            self._u32 = np.frombuffer(self.map, dtype="<u4", count=16)
            self._u64 = np.frombuffer(self.map, dtype="<u8", count=8)
            # The mapping's address for the futex calls (the ctypes object is let go at once: it
            # would keep the map from closing; the address stays valid while the map is open).
            self._addr = ctypes.addressof(ctypes.c_char.from_buffer(self.map))
            first = pb.RegisterRegionRequest(size=size)
            outbox = self._outbox

            def requests():
                yield first
                # Later messages are doorbell binds; None ends the stream (the unregister).
                while (m := outbox.get()) is not None:
                    yield m

            self._call = stub.RegisterRegion(requests(), metadata=metadata)
            offer = _call(next, self._call)
            hand_over(offer.handoff_socket, offer.handoff_nonce, self.fd)
            registered = _call(next, self._call)
            self.id = registered.region_id
            self.server_pid = registered.server_pid
        except BaseException:
            if self._call is not None:
                self._call.cancel()  # the server may still wait for the memfd
            self.close()
            raise

    def close(self):
        self._outbox.put(None)
        if self._call is not None:
            try:
                for _ in self._call:
                    pass
            except grpc.RpcError:
                pass
            self._call = None
        self.view = self._u32 = self._u64 = None
        if self.map is not None:
            self.map.close()
            self.map = None
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def fill(self, offset: int, rays: np.ndarray) -> pb.SharedBatch:
        """Copies the (n, 8) float32 rays to byte `offset`; the batch naming them, answers right after."""
        n = len(rays)
        self.view[offset:offset + 32 * n] = rays.view(np.uint8).reshape(-1)
        return pb.SharedBatch(region_id=self.id, rays_offset=offset, ray_count=n, answers_offset=offset + 32 * n)

    def answers(self, offset: int, n: int) -> np.ndarray:
        """The n answers of the batch fill() placed at `offset`, as bools."""
        at = offset + 32 * n
        return np.unpackbits(self.view[at:at + (n + 7) // 8], bitorder="little")[:n].astype(bool)

    @property
    def has_doorbell(self) -> bool:
        """Whether this machine's futex call is known here (x86-64, aarch64)."""
        return _SYS_FUTEX is not None and self.size >= DOORBELL_BYTES

    def bind(self, request: pb.OccludedRequest):
        """Binds the doorbell to `request` (no rays, shm, want_steps or want_timing), unless it
        is bound to it already; srdh.Error with the server's refusal."""
        wanted = request.SerializeToString()
        if wanted == self._bound:
            return
        self._bound = None
        self._outbox.put(pb.RegisterRegionRequest(doorbell=pb.DoorbellBind(control_offset=0, request=request)))
        try:
            r = _call(next, self._call)
        except StopIteration:
            raise Error(grpc.StatusCode.UNAVAILABLE, "shm: the server ended the region's stream") from None
        if not r.doorbell_bound:
            raise Error(_CODES.get(r.error_code, grpc.StatusCode.UNKNOWN), r.error_message)
        self._ring = int(self._u32[_DONE])
        self._bound = wanted

    def ring(self, offset: int, n: int, timeout: Optional[float] = None, batch: int = 0) -> pb.OccludedResponse:
        """Rings the bound doorbell for the n rays fill() placed at `offset` and waits for the
        answer (spinning briefly, then asleep on the block's futex, checking every 50 ms that
        the server lives and still serves the block). srdh.Error as Occluded's; UNAVAILABLE
        ("shm: ...") when the server closed the block or is gone."""
        # No local names for the views: a raised Error's traceback would keep them, and the map open.
        self._u64[_RAYS_OFFSET], self._u64[_RAY_COUNT], self._u64[_ANSWERS_OFFSET], self._u64[_BATCH] = offset, n, offset + 32 * n, batch
        self._ring = ring = (self._ring + 1) & 0xFFFFFFFF
        self._u32[_RING] = ring  # one aligned store, after the fields (x86 keeps store order)
        _futex(self._addr, _FUTEX_WAKE, 1)
        start = time.perf_counter()
        while self._u32[_DONE] != ring and time.perf_counter() - start < 50e-6:
            pass
        while (seen := int(self._u32[_DONE])) != ring:
            if self._u32[_CLOSED]:
                self._bound = None
                raise Error(grpc.StatusCode.UNAVAILABLE, "shm: the server closed the doorbell (its region was unregistered)")
            if self.server_pid and not os.path.exists(f"/proc/{self.server_pid}"):
                self._bound = None
                raise Error(grpc.StatusCode.UNAVAILABLE, f"shm: the server (pid {self.server_pid}) is gone")
            if timeout and time.perf_counter() - start > timeout:
                self._bound = None
                raise Error(grpc.StatusCode.DEADLINE_EXCEEDED, f"shm: no answer to the doorbell within {timeout} s")
            _futex(self._addr + 4 * _DONE, _FUTEX_WAIT, seen, 0.05)
        code, size = int(self._u32[_CODE]), min(int(self._u32[_PAYLOAD_SIZE]), DOORBELL_BYTES - _PAYLOAD)
        payload = self.map[_PAYLOAD:_PAYLOAD + size]
        if code != 0:
            raise Error(_CODES.get(code, grpc.StatusCode.UNKNOWN), payload.decode("utf-8", "replace"))
        return pb.OccludedResponse.FromString(payload)

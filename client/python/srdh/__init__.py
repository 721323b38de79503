"""Client of srdh-server, the srdh.v1 visibility service, with a numpy API.

Rays are (N, 8) float32 arrays: ox, oy, oz, tmin, dx, dy, dz, tmax (the wire's 32-byte
record). Answers are numpy arrays. Errors are srdh.Error with the server's status code and
message.

srdh.LocalTracer is the engine in this process instead (no server; srdh/local.py): columns or
(N, 8) rays read where they lie, answers written into the caller's array. srdh.AttachedTracer
is the same engine here on a server's trees (srdh/attached.py): streamed in, traffic reported.
"""
from .client import Client, Error, scene_id_of, upload_plan
from .client import mesh_arrays, raw_scene_id_of
from .local import LocalTracer
from .attached import AttachedTracer

__all__ = ["Client", "Error", "scene_id_of", "upload_plan", "mesh_arrays", "raw_scene_id_of", "LocalTracer", "AttachedTracer"]

#!/usr/bin/env python3
"""Renders a scene through srdh-server with the srdh package: primary hits from intersect(),
one shadow ray per pixel to each point or directional light of view.json through
occluded_stream(), Lambertian shading, written as an 8-bit PNG (no image library needed).

    python3 client/python/examples/render.py build/bundled-scenes/room room.png --res 256
"""
import argparse
import json
import os
import struct
import zlib

import numpy as np

import srdh


def write_png(path, rgb):
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="scene directory with view.json (or a scene file beside one)")
    ap.add_argument("out", help="output PNG")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--server", default=None, help="host:port or unix:PATH (default $SRDH_SERVER, else 127.0.0.1:50051)")
    ap.add_argument("--transport", default="auto", choices=("auto", "shm", "bytes"),
                    help="shadow rays through shared memory when the server is on this host (auto), always (shm), or in the messages (bytes)")
    a = ap.parse_args()
    scene_dir = a.scene if os.path.isdir(a.scene) else os.path.dirname(a.scene)
    with open(os.path.join(scene_dir, "view.json")) as f:
        view = json.load(f)
    cam = view["camera"]
    eye, target, up = (np.array(cam[k], dtype=np.float32) for k in ("eye", "target", "up"))
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, up); right /= np.linalg.norm(right)
    upv = np.cross(right, fwd)
    tan_half = np.tan(np.radians(cam.get("vfov_deg", 45.0)) / 2)
    n = a.res
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float32)
    sx = (2 * (xs + 0.5) / n - 1) * tan_half
    sy = (1 - 2 * (ys + 0.5) / n) * tan_half
    dirs = fwd + sx[..., None] * right + sy[..., None] * upv
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    rays = np.zeros((n * n, 8), dtype=np.float32)
    rays[:, 0:3] = eye
    rays[:, 4:7] = dirs.reshape(-1, 3)
    rays[:, 7] = np.inf
    with srdh.Client(a.server, transport=a.transport) as c:
        sid = c.upload(a.scene)
        hits = c.intersect(sid, rays)
        hit = hits["triangle"] != 0xFFFFFFFF
        p = rays[:, 0:3] + rays[:, 4:7] * np.where(hit, hits["t"], 0)[:, None]
        nrm = hits["normal"].copy()
        nrm[np.sum(nrm * rays[:, 4:7], axis=1) > 0] *= -1
        diag = np.linalg.norm(np.ptp(p[hit], axis=0)) if hit.any() else 1.0
        origin = p + nrm * (1e-4 * diag)
        img = np.zeros(n * n, dtype=np.float32)
        for light in view["lights"]:
            if light["type"] == "point":
                to = np.array(light["position"], dtype=np.float32) - origin
                dist = np.linalg.norm(to, axis=1)
                d = to / np.maximum(dist, 1e-12)[:, None]
                tmax = dist * (1 - 1e-4)
            elif light["type"] == "directional":
                d = np.broadcast_to(np.array(light["direction"], dtype=np.float32), origin.shape)
                d = d / np.linalg.norm(d[0])
                tmax = np.full(len(origin), np.inf, dtype=np.float32)
            else:
                continue  # quad and environment lights: see srdh-render
            cos = np.sum(nrm * d, axis=1)
            lit = hit & (cos > 0)
            shadow = np.zeros((int(lit.sum()), 8), dtype=np.float32)
            shadow[:, 0:3] = origin[lit]
            shadow[:, 4:7] = d[lit]
            shadow[:, 7] = tmax[lit]
            occluded = c.occluded_stream(sid, shadow) if len(shadow) else np.zeros(0, dtype=bool)
            contrib = np.zeros(n * n, dtype=np.float32)
            contrib[np.flatnonzero(lit)] = np.where(occluded, 0.0, cos[lit])
            img += contrib
    img = img.reshape(n, n)
    scale = np.percentile(img[img > 0], 95) if (img > 0).any() else 1.0
    v = np.clip(img / max(scale, 1e-6), 0, 1) ** (1 / 2.2)
    write_png(a.out, np.repeat((v * 255).astype(np.uint8)[..., None], 3, axis=2))
    print(f"{n}x{n}, {int(hit.sum())} primary hits, shadow rays {'through shared memory' if c.last_transport == 'shm' else 'in messages'} -> {a.out}")


if __name__ == "__main__":
    main()

"""What the tests of the in-process tracers share: the server fixture module, a triangle soup
and the segments through it, and for Mitsuba a scene of boxes and the rays through it."""
import importlib.util
import os

import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
SERVER = os.environ.get("SRDH_SERVER_BIN", os.path.join(ROOT, "build", "server", "srdh-server"))


def server_module():
    """tests/fixtures/server.py (or $SRDH_FIXTURES'), the one way the tests start a server."""
    path = os.path.join(os.environ.get("SRDH_FIXTURES") or os.path.join(ROOT, "tests", "fixtures"), "server.py")
    spec = importlib.util.spec_from_file_location("srdh_fixtures_server", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def soup(n=3000, seed=7):
    """A floor and n small random triangles in the box [-4, 4] x [0, 4] x [-4, 4]."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform([-4, 0, -4], [4, 4, 4], (n, 3))
    corners = centres[:, None, :] + rng.normal(0, 0.25, (n, 3, 3))
    floor = np.array([[-6, 0, -6], [6, 0, -6], [6, 0, 6], [-6, 0, 6]], np.float64)
    positions = np.concatenate([corners.reshape(-1, 3), floor]).astype(np.float32)
    base = 3 * n
    indices = np.concatenate([np.arange(3 * n).reshape(-1, 3), [[base, base + 1, base + 2], [base, base + 2, base + 3]]]).astype(np.uint32)
    return positions, indices


def segments(n=20000, seed=3):
    """(N, 8) rays between random points above the soup and points near the floor, ending short."""
    rng = np.random.default_rng(seed)
    a = rng.uniform([-5, 3, -5], [5, 6, 5], (n, 3))
    b = rng.uniform([-5, -0.5, -5], [5, 2, 5], (n, 3))
    rays = np.zeros((n, 8), np.float32)
    rays[:, 0:3] = a
    rays[:, 4:7] = b - a
    rays[:, 7] = rng.uniform(0.2, 1.0, n)
    return rays


def columns(rays):
    """The rays as contiguous columns: (org, dir, maxt)."""
    c = np.ascontiguousarray(rays.T)
    return (c[0], c[1], c[2]), (c[4], c[5], c[6]), c[7]


def boxes_scene(mi):
    """Two cubes, a rectangle and a floor under a point light (Mitsuba, the variant set)."""
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "a": {"type": "cube", "to_world": T().translate([1.5, 0, 0]) @ T().scale(0.6)},
        "b": {"type": "cube", "to_world": T().translate([-1.5, 0.5, 0.5]) @ T().rotate([0, 1, 1], 30) @ T().scale(0.8)},
        "c": {"type": "rectangle", "to_world": T().translate([0, 1.5, -1]) @ T().scale(1.2)},
        "floor": {"type": "rectangle", "to_world": T().translate([0, -1, 0]) @ T().rotate([1, 0, 0], -90) @ T().scale(5)},
        "light": {"type": "point", "position": [0, 4, 0]},
    })


def rays_through(mi, n=6000, seed=2):
    """A mi.Ray3f of n segments from above the boxes towards the floor, ending short."""
    rng = np.random.default_rng(seed)
    a = rng.uniform([-4, 2, -3], [4, 4, 3], (n, 3))
    b = rng.uniform([-4, -2, -3], [4, 0.5, 3], (n, 3))
    d = b - a
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    r = mi.Ray3f(mi.Point3f(*a.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    r.maxt = mi.Float((dist * rng.uniform(0.3, 1.0, n)).astype(np.float32))
    return r

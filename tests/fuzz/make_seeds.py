#!/usr/bin/env python3
"""Writes the fuzz targets' seed corpora into OUT/<target>/: the bundled scenes (from the
build's bundled-scenes directory) framed as fuzz_util.h expects, and small hand-made inputs,
with protobuf messages encoded by hand (no protobuf module needed)."""
import math, os, struct, sys

SEP = b"\xff\x00\xff\x00--srdh-file--"
out, bundled = sys.argv[1], sys.argv[2]


def put(target, name, data):
    d = os.path.join(out, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def varint(n):
    b = bytearray()
    while True:
        x = n & 0x7F
        n >>= 7
        b.append(x | (0x80 if n else 0))
        if not n:
            return bytes(b)


def field(num, data):  # length-delimited
    return varint(num << 3 | 2) + varint(len(data)) + data


def vfield(num, n):
    return varint(num << 3) + varint(n)


def ray(ox, oy, oz, dx, dy, dz, tmin=0.0, tmax=math.inf):
    return struct.pack("<8f", ox, oy, oz, tmin, dx, dy, dz, tmax)


quad_pos = struct.pack("<12f", 0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0)
quad_idx32 = struct.pack("<6I", 0, 1, 2, 0, 2, 3)

# glTF: every bundled scene, with its buffer and textures.
for scene in sorted(os.listdir(bundled)):
    d = os.path.join(bundled, scene)
    if not os.path.isfile(os.path.join(d, "scene.gltf")):
        continue
    parts = [open(os.path.join(d, "scene.gltf"), "rb").read(), open(os.path.join(d, "scene.bin"), "rb").read()]
    leaf = os.path.join(d, "textures", "leaf.png")
    if os.path.exists(leaf):
        parts.append(open(leaf, "rb").read())
    put("fuzz_gltf", scene, SEP.join(parts))

# glTF node graphs: DAGs (a node listing its child twice, many levels deep), deep chains,
# cycles, shared meshes, many roots, transforms, and a POINTS primitive at the leaf (a
# warning at every visit), so that the instancing class is searched, not one file.
def node_graph_gltf(nodes, roots, points=False):
    import json
    bin_ = quad_pos + quad_idx32
    prims = [{"attributes": {"POSITION": 0}, "indices": 1}]
    if points:
        prims.append({"attributes": {"POSITION": 0}, "mode": 0})
    doc = {"asset": {"version": "2.0"},
           "buffers": [{"uri": "scene.bin", "byteLength": len(bin_)}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 48},
                           {"buffer": 0, "byteOffset": 48, "byteLength": 24}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"},
                         {"bufferView": 1, "componentType": 5125, "count": 6, "type": "SCALAR"}],
           "meshes": [{"primitives": prims}],
           "nodes": nodes, "scenes": [{"nodes": roots}], "scene": 0}
    return SEP.join([json.dumps(doc).encode(), bin_])


def dag(levels, fanout, leaf_extra=None):
    nodes = [{"children": [i + 1] * fanout} for i in range(levels - 1)]
    nodes.append(dict({"mesh": 0}, **(leaf_extra or {})))
    return nodes


put("fuzz_gltf", "graph-dag-60x2-points", node_graph_gltf(dag(60, 2), [0], points=True))
put("fuzz_gltf", "graph-dag-30x3", node_graph_gltf(dag(30, 3), [0]))
put("fuzz_gltf", "graph-dag-10x2-fits", node_graph_gltf(dag(10, 2), [0], points=True))
put("fuzz_gltf", "graph-dag-mesh-everywhere", node_graph_gltf([dict(n, mesh=0) for n in dag(20, 2)], [0]))
put("fuzz_gltf", "graph-chain-1000", node_graph_gltf(dag(1000, 1), [0]))
put("fuzz_gltf", "graph-chain-1030", node_graph_gltf(dag(1030, 1), [0]))
put("fuzz_gltf", "graph-cycle", node_graph_gltf([{"children": [1]}, {"children": [2], "mesh": 0}, {"children": [0]}], [0]))
put("fuzz_gltf", "graph-self", node_graph_gltf([{"children": [0], "mesh": 0}], [0]))
put("fuzz_gltf", "graph-diamond", node_graph_gltf([{"children": [1, 2]}, {"children": [3]}, {"children": [3]}, {"mesh": 0}], [0]))
put("fuzz_gltf", "graph-roots-repeated", node_graph_gltf([{"mesh": 0}], [0] * 5000))
put("fuzz_gltf", "graph-no-scene-shared", node_graph_gltf([{"children": [2, 2]}, {"children": [2]}, {"mesh": 0}], [0, 1]))
put("fuzz_gltf", "graph-bad-child", node_graph_gltf([{"children": [7, -1], "mesh": 0}], [0]))
put("fuzz_gltf", "graph-transforms", node_graph_gltf(
    [{"children": [1, 1], "translation": [1, 0, 0], "scale": [2, 2, 2]},
     {"children": [2, 2], "rotation": [0, 0.7071068, 0, 0.7071068]},
     {"mesh": 0, "matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 5, 1]}], [0]))

# GLB: the room's JSON and buffer in one binary file.
room = os.path.join(bundled, "room")
if os.path.isdir(room):
    import json
    doc = json.load(open(os.path.join(room, "scene.gltf")))
    binary = open(os.path.join(room, "scene.bin"), "rb").read()
    for b in doc.get("buffers", []):
        b.pop("uri", None)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(binary), b"BIN\0") + binary
    put("fuzz_glb", "room.glb", b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)

# OBJ with a material library and an alpha map name.
obj = b"mtllib scene.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl leaf\nf 1/1 2/2 3/3 4/4\no second\nf -1 -2 -3\n"
mtl = b"newmtl leaf\nKd 1 1 1\nmap_d -clamp on alpha.png\n"
put("fuzz_obj", "quad", SEP.join([obj, mtl]))
put("fuzz_obj", "plain", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")

# Rays: good ones, then each kind of bad one.
put("fuzz_rays", "good", ray(0, 0, 1, 0, 0, -1) + ray(0.5, 0.5, 1, 0, 0, -1, 0.0, 2.0))
put("fuzz_rays", "bad", ray(math.nan, 0, 0, 0, 0, 1) + ray(0, 0, 0, 0, 0, 0) + ray(0, 0, 0, 1, 0, 0, 2.0, 1.0) + b"\0" * 7)

# Manifests.
put("fuzz_manifest", "good", b'{"id":"abc","name":"room","main_file":"scene.gltf","files":[{"path":"scene.gltf","size":10},{"path":"scene.bin","size":4}]}')
put("fuzz_manifest", "bad", b'{"id":5,"files":[{"path":"../x","size":-1}]}')


def chunks(*msgs):
    return b"".join(struct.pack("<H", len(m)) + m for m in msgs)


# Uploads: a raw quad; a glTF with its buffer in two files; a header that lies about sizes.
put("fuzz_upload", "raw", chunks(field(1, field(3, quad_pos) + field(4, quad_idx32) + field(5, b"quad"))))
gltf = (b'{"asset":{"version":"2.0"},"buffers":[{"uri":"q.bin","byteLength":72}],"bufferViews":[{"buffer":0,"byteLength":48},'
        b'{"buffer":0,"byteOffset":48,"byteLength":24}],"accessors":[{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3"},'
        b'{"bufferView":1,"componentType":5125,"count":6,"type":"SCALAR"}],"meshes":[{"primitives":[{"attributes":{"POSITION":0},'
        b'"indices":1}]}],"nodes":[{"mesh":0}],"scenes":[{"nodes":[0]}]}')
header = field(1, b"q.gltf") + field(2, field(1, b"q.gltf") + vfield(2, len(gltf))) + field(2, field(1, b"q.bin") + vfield(2, 72))
put("fuzz_upload", "gltf", chunks(field(1, header), field(2, field(1, b"q.gltf") + field(2, gltf)),
                                  field(2, field(1, b"q.bin") + field(2, quad_pos + quad_idx32))))
put("fuzz_upload", "evil", chunks(field(1, field(1, b"q.gltf") + field(2, field(1, b"../q.gltf") + vfield(2, 1 << 63)))))

# Committed regression inputs (past findings) are seeds too.
here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "corpus")
for target in os.listdir(here) if os.path.isdir(here) else []:
    for name in os.listdir(os.path.join(here, target)):
        put(target, name, open(os.path.join(here, target, name), "rb").read())

# RPCs: selector byte, then the request. Even selectors aim at the stored scene.
rays = ray(0.5, 0.5, 1, 0, 0, -1) + ray(2, 2, 1, 0, 0, -1)
put("fuzz_rpc", "occluded", bytes([0]) + field(1, b"x") + field(2, rays) + vfield(3, 2) + vfield(5, 1))
put("fuzz_rpc", "occluded-embree", bytes([0]) + field(1, b"x") + field(2, rays) + vfield(3, 3) + vfield(6, 7))
put("fuzz_rpc", "intersect", bytes([2]) + field(1, b"x") + field(2, rays))
put("fuzz_rpc", "getscene", bytes([5]) + field(1, b"nope"))
put("fuzz_rpc", "stats", bytes([6]))
put("fuzz_rpc", "rebuild", bytes([8]) + field(1, b"x"))

#!/usr/bin/env python3
"""A Python gRPC client (stubs generated from proto/ with grpcio-tools) against a real
srdh-server on loopback over TLS with bearer tokens: the right token works, a missing or wrong
one is UNAUTHENTICATED, a query token cannot upload or delete. Run by ctest with .venv's python
(deploy/install-python.sh); certificates are made here with openssl."""
import math
import os
import struct
import subprocess
import sys
import tempfile
import unittest

import grpc
from grpc_tools import protoc

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "tests"))
from fixtures.server import ServerProcess  # noqa: E402

SERVER = os.environ["SRDH_SERVER_BIN"]
QUERY, WRITE, ADMIN = "query-token-python-0001", "write-token-python-0001", "admin-token-python-0001"


class PythonClientOverTls(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="srdh-py-")
        d = cls.tmp.name
        out = os.path.join(d, "stubs")
        os.makedirs(out)
        rc = protoc.main(["protoc", f"-I{ROOT}/proto", f"--python_out={out}", f"--grpc_python_out={out}",
                          f"{ROOT}/proto/srdh/v1/srdh.proto"])
        assert rc == 0, "protoc failed"
        sys.path.insert(0, out)
        global srdh_pb2, srdh_pb2_grpc
        from srdh.v1 import srdh_pb2, srdh_pb2_grpc  # noqa: E402
        with open(os.path.join(d, "san.ext"), "w") as f:
            f.write("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
        subprocess.run(
            "set -e; openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days 2 -subj /CN=py-ca;"
            "openssl req -newkey rsa:2048 -nodes -keyout server.key -out server.csr -subj /CN=localhost;"
            "openssl x509 -req -in server.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out server.pem -days 2 -extfile san.ext",
            shell=True, cwd=d, check=True, capture_output=True)
        with open(os.path.join(d, "tokens"), "w") as f:
            f.write(f"{QUERY} query\n{WRITE} write\n{ADMIN} admin\n")
        cls.ca = os.path.join(d, "ca.pem")
        cls.server = ServerProcess(["--tls-cert", os.path.join(d, "server.pem"), "--tls-key", os.path.join(d, "server.key"),
                                    "--auth-tokens", os.path.join(d, "tokens")], directory=d, bin=SERVER, http=True)
        cls.address = cls.server.address
        creds = grpc.ssl_channel_credentials(root_certificates=open(os.path.join(d, "ca.pem"), "rb").read())
        cls.channel = grpc.secure_channel(cls.address, creds)
        cls.stub = srdh_pb2_grpc.SrdhStub(cls.channel)

    @classmethod
    def tearDownClass(cls):
        cls.channel.close()
        assert cls.server.stop() == 0
        cls.tmp.cleanup()

    def call(self, method, request, token=None):
        md = [("authorization", "Bearer " + token)] if token else []
        return method(request, metadata=md, timeout=30)

    def test_dashboard_over_https_with_a_query_token(self):
        # The HTTP side speaks HTTPS with the gRPC side's certificate and asks for a token of
        # the query role.
        import json
        import ssl
        import urllib.error
        import urllib.request
        base = f"https://localhost:{self.server.http_port}"
        ctx = ssl.create_default_context(cafile=self.ca)

        def get(path, token=None):
            req = urllib.request.Request(base + path, headers={"Authorization": "Bearer " + token} if token else {})
            with urllib.request.urlopen(req, context=ctx, timeout=10) as r:
                return r.status, r.read().decode()

        for path in ("/", "/api/stats", "/metrics"):
            for token in (None, "wrong-token-0000000000"):
                with self.assertRaises(urllib.error.HTTPError) as e:
                    get(path, token)
                self.assertEqual(e.exception.code, 401, path)
        status, body = get("/api/stats", QUERY)
        self.assertEqual(status, 200)
        self.assertIn("scenes", json.loads(body))
        status, body = get("/?token=" + QUERY)  # the page's own address carries it
        self.assertEqual(status, 200)
        self.assertIn("srdh dashboard", body)
        status, body = get("/metrics", QUERY)
        self.assertIn("srdh_scenes", body)
        # Plain HTTP to the HTTPS port gets no answer.
        with self.assertRaises(Exception):
            urllib.request.urlopen(base.replace("https://", "http://") + "/api/stats", timeout=5).read()

    def test_tokens_and_roles(self):
        with self.assertRaises(grpc.RpcError) as e:
            self.call(self.stub.ListScenes, srdh_pb2.ListScenesRequest())
        self.assertEqual(e.exception.code(), grpc.StatusCode.UNAUTHENTICATED)
        with self.assertRaises(grpc.RpcError) as e:
            self.call(self.stub.ListScenes, srdh_pb2.ListScenesRequest(), "wrong-token-0000000000")
        self.assertEqual(e.exception.code(), grpc.StatusCode.UNAUTHENTICATED)

        pos = struct.pack("<12f", 0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0)
        idx = struct.pack("<6I", 0, 1, 2, 0, 2, 3)
        chunk = srdh_pb2.UploadSceneChunk(header=srdh_pb2.UploadHeader(positions=pos, indices=idx, name="quad"))
        with self.assertRaises(grpc.RpcError) as e:
            self.stub.UploadScene(iter([chunk]), metadata=[("authorization", "Bearer " + QUERY)], timeout=30)
        self.assertEqual(e.exception.code(), grpc.StatusCode.PERMISSION_DENIED)
        info = self.stub.UploadScene(iter([chunk]), metadata=[("authorization", "Bearer " + WRITE)], timeout=30)
        self.assertEqual(info.triangles, 2)

        rays = struct.pack("<8f", 0.5, 0.5, 1, 0, 0, 0, -1, math.inf) + struct.pack("<8f", 2, 2, 1, 0, 0, 0, -1, math.inf)
        r = self.call(self.stub.Occluded, srdh_pb2.OccludedRequest(scene_id=info.scene_id, rays=rays, tree=srdh_pb2.TREE_EMBREE), QUERY)
        self.assertEqual(r.ray_count, 2)
        self.assertEqual(r.occluded[0] & 3, 1)  # the first ray hits the quad, the second misses
        with self.assertRaises(grpc.RpcError) as e:
            self.call(self.stub.DeleteScene, srdh_pb2.DeleteSceneRequest(scene_id=info.scene_id), QUERY)
        self.assertEqual(e.exception.code(), grpc.StatusCode.PERMISSION_DENIED)
        self.assertIn("needs the admin role", e.exception.details())
        self.call(self.stub.DeleteScene, srdh_pb2.DeleteSceneRequest(scene_id=info.scene_id), ADMIN)
        self.assertEqual(len(self.call(self.stub.ListScenes, srdh_pb2.ListScenesRequest(), QUERY).scenes), 0)

    def test_plaintext_is_refused(self):
        with grpc.insecure_channel(self.address) as ch:
            with self.assertRaises(grpc.RpcError) as e:
                srdh_pb2_grpc.SrdhStub(ch).ListScenes(srdh_pb2.ListScenesRequest(), timeout=5,
                                                       metadata=[("authorization", "Bearer " + QUERY)])
            self.assertEqual(e.exception.code(), grpc.StatusCode.UNAVAILABLE)


if __name__ == "__main__":
    unittest.main(verbosity=2)

"""Builds the srdh package; the gRPC stubs are generated from the repository's proto/ here,
at build time, never committed. SRDH_PROTO_DIR overrides where proto/ is found."""
import os

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))


def proto_dir():
    for d in (os.environ.get("SRDH_PROTO_DIR"), os.path.join(HERE, "..", "..", "proto"), os.path.join(HERE, "proto")):
        if d and os.path.isfile(os.path.join(d, "srdh", "v1", "srdh.proto")):
            return os.path.abspath(d)
    raise SystemExit("srdh: proto/srdh/v1/srdh.proto not found (build from the repository, or set SRDH_PROTO_DIR)")


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        from grpc_tools import protoc

        src = proto_dir()
        out = os.path.abspath(self.build_lib)
        rc = protoc.main(["protoc", f"-I{src}", f"--python_out={out}", f"--grpc_python_out={out}",
                          os.path.join(src, "srdh", "v1", "srdh.proto")])
        if rc != 0:
            raise SystemExit("srdh: protoc failed on srdh.proto")
        init = os.path.join(out, "srdh", "v1", "__init__.py")
        if not os.path.exists(init):
            open(init, "w").close()


setup(cmdclass={"build_py": BuildWithStubs})

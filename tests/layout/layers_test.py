#!/usr/bin/env python3
"""The source layout's rules, checked on the checkout:

- no folder under server/ includes another that includes it back, directly or around a loop
  (every folder is a layer: core's subfolders, engine, store, replica, rebuild, rpc, http);
- the layers of docs/design.md hold: nothing below rpc/ includes gRPC or the proto, and
  http/ includes nothing of rpc/;
- no source file under server/ or client/ is over 700 lines.

Exits non-zero and names every violation.
"""
import os
import re
import subprocess
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
MAX_LINES = 700
SOURCE = (".cc", ".h", ".py")
INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.M)
# Folders that must not see gRPC or the proto (everything under server/ but rpc/ and the
# server's main, which wires rpc/ in).
NO_GRPC = ("server/core", "server/engine", "server/store", "server/replica", "server/rebuild", "server/http")


def tracked(prefix):
    out = subprocess.run(["git", "ls-files", prefix], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [f for f in out.split() if f.endswith(SOURCE)]


def resolve(src, inc):
    for cand in (os.path.join("server", inc), os.path.join(os.path.dirname(src), inc)):
        if os.path.exists(os.path.join(ROOT, cand)):
            return os.path.normpath(cand)
    return None


def main():
    errors = []
    edges = {}
    for f in tracked("server"):
        if not f.endswith((".cc", ".h")):
            continue
        text = open(os.path.join(ROOT, f), encoding="utf-8").read()
        src = os.path.dirname(f)
        for inc in INCLUDE.findall(text):
            if src.startswith(NO_GRPC) and (inc.startswith(("grpc", "srdh/v1/", "rpc/")) or ".pb.h" in inc):
                errors.append(f"{f} includes {inc}: gRPC and the proto live in server/rpc/ only")
            dst = resolve(f, inc)
            if dst is None:
                continue
            d = os.path.dirname(dst)
            if d != src:
                edges.setdefault(src, {}).setdefault(d, (f, inc))

    def reach(a):
        seen, stack = set(), [a]
        while stack:
            for b in edges.get(stack.pop(), {}):
                if b not in seen:
                    seen.add(b)
                    stack.append(b)
        return seen

    for a, outs in sorted(edges.items()):
        for b, (f, inc) in sorted(outs.items()):
            if a in reach(b):
                errors.append(f"include loop: {a} -> {b} ({f} includes {inc}), and {b} reaches {a} back")

    for f in tracked("server") + tracked("client"):
        n = sum(1 for _ in open(os.path.join(ROOT, f), encoding="utf-8", errors="replace"))
        if n > MAX_LINES:
            errors.append(f"{f}: {n} lines, over {MAX_LINES}")

    for e in errors:
        print("FAIL:", e)
    folders = len(edges)
    print(f"{folders} folders under server/ with includes, {sum(len(v) for v in edges.values())} folder edges, "
          f"{len(errors)} violation(s)")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())

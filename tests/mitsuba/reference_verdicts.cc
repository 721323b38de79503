// srdh-reference-verdicts: the double-precision reference (tests/reference_tracer.h) for a
// raw-triangle scene, as a command for tests in other languages.
//
//   srdh-reference-verdicts POSITIONS INDICES RAYS OUT [--edge-margin M] [--threads N]
//
// POSITIONS: float32 xyz little-endian, INDICES: uint32 little-endian, three per triangle (the
// raw upload's two arrays, world space); RAYS: packed 32-byte rays, as on the wire. OUT gets one
// byte per ray: 0 free, 1 occluded, 2 ambiguous (rounding could decide either way, so either
// float answer is right). --edge-margin: the barycentric margin a FAST test adds (2^-20 =
// 9.5367431640625e-07); 0, the default, for ROBUST and for tracers without one.
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include "core/rays/ray_io.h"
#include "core/scene/scene.h"
#include "reference_tracer.h"

namespace {

int Fail(const std::string& msg) {
  std::fprintf(stderr, "srdh-reference-verdicts: %s\n", msg.c_str());
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  std::vector<std::string> pos;
  srdh::testing::ReferenceOptions options;
  unsigned threads = std::thread::hardware_concurrency();
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    if ((a == "--edge-margin" || a == "--threads") && i + 1 < argc) {
      char* end = nullptr;
      double v = std::strtod(argv[++i], &end);
      if (!end || *end || v < 0) return Fail(a + ": not a non-negative number: " + argv[i]);
      if (a == "--edge-margin") options.edge_margin = v;
      else threads = static_cast<unsigned>(v);
    } else if (a.rfind("--", 0) == 0) {
      return Fail("unknown option " + a);
    } else {
      pos.push_back(a);
    }
  }
  if (pos.size() != 4) return Fail("usage: srdh-reference-verdicts POSITIONS INDICES RAYS OUT [--edge-margin M] [--threads N]");
  auto p = srdh::ReadFileBytes(pos[0]);
  auto t = srdh::ReadFileBytes(pos[1]);
  auto r = srdh::ReadFileBytes(pos[2]);
  if (!p.ok()) return Fail(std::string(p.status().message()));
  if (!t.ok()) return Fail(std::string(t.status().message()));
  if (!r.ok()) return Fail(std::string(r.status().message()));
  if (p->size() % 12 || t->size() % 12) return Fail("positions or indices: not whole vertices and triangles");
  srdh::Scene scene;
  scene.source = pos[0];
  scene.positions.resize(p->size() / 12);
  scene.indices.resize(t->size() / 4);
  if (!p->empty()) std::memcpy(scene.positions.data(), p->data(), p->size());
  if (!t->empty()) std::memcpy(scene.indices.data(), t->data(), t->size());
  if (absl::Status s = scene.Validate(); !s.ok()) return Fail(std::string(s.message()));
  auto rays = srdh::ParseRays(*r, pos[2]);
  if (!rays.ok()) return Fail(std::string(rays.status().message()));

  std::vector<uint8_t> out(rays->size());
  threads = std::max(1u, std::min<unsigned>(threads, 64));
  std::vector<std::thread> pool;
  for (unsigned w = 0; w < threads; ++w) {
    pool.emplace_back([&, w] {
      for (size_t i = w; i < rays->size(); i += threads) {
        srdh::testing::Verdict v = srdh::testing::ReferenceOccluded(scene, (*rays)[i], options);
        out[i] = v == srdh::testing::Verdict::kFree ? 0 : v == srdh::testing::Verdict::kOccluded ? 1 : 2;
      }
    });
  }
  for (auto& th : pool) th.join();
  if (absl::Status s = srdh::WriteFileAtomically(pos[3], out); !s.ok()) return Fail(std::string(s.message()));
  return 0;
}

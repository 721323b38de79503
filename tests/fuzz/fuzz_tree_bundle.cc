// The attached client's tree bundle decoder (engine/tree_bundle.h: what WatchTree sends), over
// a small fixed scene. The first byte picks a mode: bit 0 set, the bundle's checksum and its
// tree files' are made to fit the bytes before decoding, so that the structural checks behind
// them (sizes, links, boxes, triangle ids, depth) meet mutated trees, not only a checksum
// mismatch. With SRDH_FUZZ_WRITE_SEEDS=DIR the binary writes its seeds there (the bundles of
// the scene's first and learned versions, in both modes) and exits: deploy/fuzz.sh runs it so.
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include "core/util/sha256.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "engine/tree_bundle.h"

namespace {

using namespace srdh;

constexpr char kId[] = "fuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzzfuzz";

/// Two facing grids of 6 x 6 quads: 144 triangles, enough for inner nodes and several leaves.
std::shared_ptr<const Scene> TheScene() {
  static const std::shared_ptr<const Scene> scene = [] {
    Scene s;
    s.source = "fuzz";
    for (int plane = 0; plane < 2; ++plane)
      for (int y = 0; y <= 6; ++y)
        for (int x = 0; x <= 6; ++x) s.positions.push_back(Vec3{float(x), float(y), float(plane * 3)});
    for (uint32_t plane = 0; plane < 2; ++plane)
      for (uint32_t y = 0; y < 6; ++y)
        for (uint32_t x = 0; x < 6; ++x) {
          uint32_t a = plane * 49 + y * 7 + x;
          s.indices.insert(s.indices.end(), {a, a + 1, a + 8, a, a + 8, a + 7});
        }
    return std::make_shared<const Scene>(std::move(s));
  }();
  return scene;
}

void Resign(uint8_t* p, size_t n) {
  if (n < 64) return;
  Sha256 h;
  h.Update(p, n - 64);
  std::string d = h.HexDigest();
  std::memcpy(p + n - 64, d.data(), 64);
}

/// Every checksum in `b` made to fit: the tree files' (parts SAHT, SRDT) and the bundle's.
void ResignAll(std::vector<uint8_t>& b) {
  size_t at = 16;
  uint32_t count = 0;
  if (b.size() >= 16) std::memcpy(&count, b.data() + 12, 4);
  for (uint32_t i = 0; i < count && i < 8 && at + 16 <= b.size(); ++i) {
    uint64_t length;
    std::memcpy(&length, b.data() + at + 8, 8);
    if (length > b.size() - at - 16) break;
    if (i == 1 || i == 3) Resign(b.data() + at + 16, length);
    at += 16 + length;
  }
  Resign(b.data(), b.size());
}

void WriteSeeds(const char* dir) {
  auto first = service::MakeFirstSnapshot(TheScene());
  if (!first.ok()) std::abort();
  std::vector<Ray> rays;
  for (int i = 0; i < 256; ++i) rays.push_back(Ray{{0.1f + (i % 16) * 0.37f, 0.2f + (i / 16) * 0.35f, -1}, 0, {0.01f * (i % 7), 0.02f, 1}, 10});
  auto next = service::BuildNextSnapshot(**first, rays, {.threads = 1}, nullptr);
  if (!next.ok()) std::abort();
  service::SetVersion(**next, 2);
  int k = 0;
  for (const auto& snap : {*first, *next}) {
    std::vector<uint8_t> b = service::EncodeTreeBundle(*snap, kId);
    for (uint8_t mode : {0, 1}) {
      std::ofstream out(std::string(dir) + "/bundle" + std::to_string(k++), std::ios::binary);
      out.put(static_cast<char>(mode));
      out.write(reinterpret_cast<const char*>(b.data()), b.size());
    }
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  if (const char* dir = std::getenv("SRDH_FUZZ_WRITE_SEEDS")) {
    WriteSeeds(dir);
    std::exit(0);
  }
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return 0;
  std::vector<uint8_t> b(data + 1, data + size);
  if (data[0] & 1) ResignAll(b);
  absl::StatusOr<service::DecodedBundle> d = service::DecodeTreeBundle(b, *TheScene(), kId);
  if (d.ok()) {
    // What decodes must be whole: a snapshot is made of it (Embree's scene is built) and answers.
    auto snap = service::SnapshotFromBundle(std::move(*d), TheScene(), nullptr, "");
    if (!snap.ok()) std::abort();
    static const std::vector<Ray> rays = [] {
      std::vector<Ray> r;
      for (int i = 0; i < 64; ++i) r.push_back(Ray{{0.3f + (i % 8) * 0.7f, 0.4f + (i / 8) * 0.7f, -1}, 0, {0.05f * (i % 5), -0.03f, 1}, 10});
      return r;
    }();
    for (const service::TreeKind& k : service::TreeKinds()) {
      if (!k.available(**snap)) continue;
      service::QueryOptions o;
      o.tree = k.tree;
      o.layout = k.layout;
      o.want_steps = k.counted;
      (void)service::AnswerOccluded(**snap, rays, o, std::chrono::steady_clock::now());
    }
  }
  return 0;
}

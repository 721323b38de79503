#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <atomic>

#include "absl/strings/str_cat.h"
#include "core/bvh/traverse.h"
#include "core/device/embree_device.h"
#include "core/srdh/ray_set.h"

namespace srdh {
namespace {

constexpr size_t kChunk = 2048;

/// Runs `hits_of(ray, out)` for every ray in parallel chunks, then concatenates in ray order.
template <class HitsOf>
absl::StatusOr<RayHits> Collect(std::span<const Ray> rays, const AllHitsOptions& o, HitsOf hits_of) {
  size_t chunks = (rays.size() + kChunk - 1) / kChunk;
  std::vector<std::vector<uint32_t>> chunk_hits(chunks);
  std::vector<uint32_t> counts(rays.size());
  std::atomic<uint64_t> total{0};
  std::atomic<bool> over{false};
  tbb::task_arena arena(o.threads > 0 ? o.threads : tbb::task_arena::automatic);
  arena.execute([&] {
    tbb::parallel_for(size_t{0}, chunks, [&](size_t c) {
      FlushToZeroScope flush_to_zero;
      std::vector<uint32_t>& out = chunk_hits[c];
      std::vector<uint32_t> one;
      for (size_t i = c * kChunk; i < std::min(rays.size(), (c + 1) * kChunk) && !over; ++i) {
        one.clear();
        hits_of(rays[i], one);
        std::sort(one.begin(), one.end());  // a triangle split across leaves is reported once
        one.erase(std::unique(one.begin(), one.end()), one.end());
        counts[i] = static_cast<uint32_t>(one.size());
        out.insert(out.end(), one.begin(), one.end());
        if ((total += one.size()) > o.max_hits) over = true;
      }
    });
  });
  if (over)
    return absl::ResourceExhaustedError(absl::StrCat("all-hits pass: more than ", o.max_hits,
                                                     " hits (the memory bound); use fewer rays"));
  RayHits hits;
  hits.offsets.resize(rays.size() + 1);
  hits.offsets[0] = 0;
  for (size_t i = 0; i < rays.size(); ++i) hits.offsets[i + 1] = hits.offsets[i] + counts[i];
  hits.triangles.reserve(hits.offsets.back());
  for (auto& c : chunk_hits) hits.triangles.insert(hits.triangles.end(), c.begin(), c.end());
  return hits;
}

}  // namespace

absl::StatusOr<RayHits> AllHits(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                                const AllHitsOptions& options) {
  return Collect(rays, options, [&](const Ray& ray, std::vector<uint32_t>& out) {
    ForEachHit(bvh, scene, ray, [&](uint32_t triangle) { out.push_back(triangle); });
  });
}

absl::StatusOr<RayHits> AllHitsEmbree(const EmbreeScene& embree, std::span<const Ray> rays,
                                      const AllHitsOptions& options) {
  if (!embree.has_context_filter())
    return absl::FailedPreconditionError("Embree scene was not created with context_filter");
  return Collect(rays, options, [&](const Ray& ray, std::vector<uint32_t>& out) { embree.AllHits1(ray, &out); });
}

}  // namespace srdh

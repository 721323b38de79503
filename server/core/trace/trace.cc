#include "core/trace/trace.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <atomic>
#include <mutex>
#include <chrono>

#include "core/device/embree_device.h"

namespace srdh {
namespace {

constexpr size_t kChunk = 1024;

/// A batch's figures once its answers are in: wall time since `start`, rays, occluded.
TraceStats Finished(std::chrono::steady_clock::time_point start, size_t rays, const uint8_t* occluded) {
  TraceStats stats;
  stats.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  stats.rays = rays;
  for (size_t i = 0; i < rays; ++i) stats.occluded += occluded[i];
  return stats;
}

template <class KernelT, class MakeKernel>
TraversalCounters TraceRange(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                             size_t begin, size_t end, MakeKernel make, uint8_t* occluded,
                             uint32_t* steps, Precision precision) {
  TraversalCounters total;
  for (size_t i = begin; i < end; ++i) {
    KernelT kernel = make(i);
    TraversalCounters c;
    occluded[i] = precision == Precision::kRobust ? OccludedRobust(bvh, scene, rays[i], kernel, c)
                                                  : Occluded(bvh, scene, rays[i], kernel, c);
    if (steps) steps[i] = static_cast<uint32_t>(c.traversal_steps);
    total += c;
  }
  return total;
}

/// Runs `body(begin, end)` over chunks of [0, n) on `threads` threads (1: inline) and
/// returns the sum of what the chunks return.
template <class Body>
TraversalCounters ParallelChunks(size_t n, int threads, Body body, size_t chunk = kChunk) {
  if (threads == 1 || n <= chunk) {
    FlushToZeroScope flush_to_zero;
    return body(size_t{0}, n);
  }
  std::atomic<uint64_t> steps{0}, leaves{0}, tests{0};
  tbb::task_arena arena(threads > 0 ? threads : tbb::task_arena::automatic);
  arena.execute([&] {
    tbb::parallel_for(tbb::blocked_range<size_t>(0, n, chunk), [&](const tbb::blocked_range<size_t>& r) {
      FlushToZeroScope flush_to_zero;
      TraversalCounters c = body(r.begin(), r.end());
      steps += c.traversal_steps;
      leaves += c.leaves_visited;
      tests += c.triangles_tested;
    });
  });
  return {steps.load(), leaves.load(), tests.load()};
}

template <class KernelT>
TraversalCounters TraceWith(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                            const TraceOptions& o, uint8_t* occ, uint32_t* steps) {
  return ParallelChunks(rays.size(), o.threads, [&](size_t b, size_t e) {
    return TraceRange<KernelT>(bvh, scene, rays, b, e, [](size_t) { return KernelT{}; }, occ, steps, o.precision);
  });
}

}  // namespace

/// The scene the kernels consult for alpha: the kernels read vertices from the tree and the
/// scene only through Scene::AlphaPasses, so AlphaMode::kOpaque hands them a scene without
/// alpha data, where every hit passes. Nothing changes on the path of opaque triangles.
static const Scene& AlphaSceneFor(const Scene& scene, AlphaMode alpha) {
  static const Scene kNoAlpha;
  return alpha == AlphaMode::kOpaque ? kNoAlpha : scene;
}

TraceStats TraceOccluded(const Bvh& bvh, const Scene& real_scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, uint32_t* steps) {
  auto start = std::chrono::steady_clock::now();
  const Scene& scene = AlphaSceneFor(real_scene, options.alpha);
  TraversalCounters counters;
  switch (options.kernel) {
    case Kernel::kLeftFirst: counters = TraceWith<LeftFirstKernel>(bvh, scene, rays, options, occluded, steps); break;
    case Kernel::kRightFirst: counters = TraceWith<RightFirstKernel>(bvh, scene, rays, options, occluded, steps); break;
    case Kernel::kFrontToBack: counters = TraceWith<FrontToBackKernel>(bvh, scene, rays, options, occluded, steps); break;
    case Kernel::kBackToFront: counters = TraceWith<BackToFrontKernel>(bvh, scene, rays, options, occluded, steps); break;
    case Kernel::kStored: counters = TraceWith<StoredKernel>(bvh, scene, rays, options, occluded, steps); break;
    case Kernel::kRandom:
      counters = ParallelChunks(rays.size(), options.threads, [&](size_t b, size_t e) {
        uint64_t seed = options.seed;
        return TraceRange<RandomKernel>(bvh, scene, rays, b, e,
                                        [seed](size_t i) { return RandomKernel(seed, i); }, occluded, steps, options.precision);
      });
      break;
  }
  TraceStats stats = Finished(start, rays.size(), occluded);
  stats.counters = counters;
  return stats;
}

TraceStats TraceOccludedEmbree(const EmbreeScene& embree, std::span<const Ray> rays,
                               EmbreeVariant variant, int threads, uint8_t* occluded, AlphaMode alpha,
                               std::optional<Precision> precision) {
  auto start = std::chrono::steady_clock::now();
  ParallelChunks(rays.size(), threads, [&](size_t b, size_t e) {
    embree.Occluded(rays.subspan(b, e - b), variant, occluded + b, alpha == AlphaMode::kOpaque, precision);
    return TraversalCounters{};
  });
  return Finished(start, rays.size(), occluded);
}

}  // namespace srdh

namespace srdh {
namespace {

template <int W>
WideView<W> ViewOf(const WideBvh<W>& w) {
  return {w.nodes.data(), w.packs.data(), w.hot.data(), w.hot_count};
}

/// Rays per task of the stream kernel: enough for full octant buckets.
constexpr size_t kStreamChunk = 16384;

template <int W>
TraceStats TraceStream(const WideBvh<W>& wide, const Scene& real_scene, std::span<const Ray> rays,
                       const TraceOptions& o, uint8_t* occluded, StreamCounters* counted) {
  auto start = std::chrono::steady_clock::now();
  const Scene& scene = AlphaSceneFor(real_scene, o.alpha);
  const WidthKernels<W>& kw = KernelsFor(o.simd.value_or(ActiveSimdPath())).template Width<W>();
  WideView<W> view = ViewOf(wide);
  const StreamParams params = o.stream.value_or(StreamParams{});
  std::mutex mu;
  ParallelChunks(rays.size(), o.threads, [&](size_t b, size_t e) {
    StreamCounters c;
    kw.occluded(view, scene, rays.data() + b, e - b, occluded + b,
                {.precision = o.precision, .stream = &params, .stream_counters = counted ? &c : nullptr});
    if (counted) {
      std::lock_guard<std::mutex> lock(mu);
      *counted += c;
    }
    return TraversalCounters{};
  }, kStreamChunk);
  return Finished(start, rays.size(), occluded);
}

template <int W>
TraceStats TraceWide(const WideBvh<W>& wide, const Scene& real_scene, std::span<const Ray> rays,
                     const TraceOptions& o, uint8_t* occluded, WideCounters* counted) {
  if (o.stream) {
    StreamCounters sc;
    TraceStats st = TraceStream(wide, real_scene, rays, o, occluded, counted ? &sc : nullptr);
    if (counted) *counted += sc.wide;
    return st;
  }
  auto start = std::chrono::steady_clock::now();
  const Scene& scene = AlphaSceneFor(real_scene, o.alpha);
  const WidthKernels<W>& kw = KernelsFor(o.simd.value_or(ActiveSimdPath())).template Width<W>();
  WideView<W> view = ViewOf(wide);
  std::mutex mu;
  ParallelChunks(rays.size(), o.threads, [&](size_t b, size_t e) {
    if (counted) {
      WideCounters c;
      kw.occluded(view, scene, rays.data() + b, e - b, occluded + b, {.precision = o.precision, .counters = &c});
      std::lock_guard<std::mutex> lock(mu);
      *counted += c;
    } else {
      kw.occluded(view, scene, rays.data() + b, e - b, occluded + b, {.precision = o.precision});
    }
    return TraversalCounters{};
  });
  return Finished(start, rays.size(), occluded);
}

template <int W>
void IntersectWide(const WideBvh<W>& wide, const Scene& scene, std::span<const Ray> rays, const TraceOptions& o, Hit* hits) {
  const WideKernels& k = KernelsFor(o.simd.value_or(ActiveSimdPath()));
  WideView<W> view = ViewOf(wide);
  ParallelChunks(rays.size(), o.threads, [&](size_t b, size_t e) {
    k.template Width<W>().intersect(view, scene, rays.data() + b, e - b, hits + b);
    return TraversalCounters{};
  });
}

struct LeafRecorder {
  const TrianglePack* packs;
  std::vector<uint32_t>* out;
  static void Visit(void* ctx, uint32_t first_pack, uint32_t) {
    auto* self = static_cast<LeafRecorder*>(ctx);
    self->out->push_back(self->packs[first_pack].id[0] & ~LeafTriangle::kAlphaBit);
  }
};

struct BinaryLeafRecorder : NoTraversalVisit {
  const Bvh* bvh;
  std::vector<uint32_t>* out;
  void Leaf(const Node& n) { out->push_back(bvh->triangles[n.offset].SceneId()); }
};

template <class KernelT>
std::vector<uint32_t> BinaryLeaves(const Bvh& bvh, const Scene& scene, const Ray& ray) {
  std::vector<uint32_t> out;
  BinaryLeafRecorder rec;
  rec.bvh = &bvh;
  rec.out = &out;
  KernelT kernel;
  OccludedVisit(bvh, scene, ray, kernel, rec);
  return out;
}

}  // namespace

TraceStats TraceOccluded(const Wide4Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, WideCounters* counted) {
  return TraceWide(wide, scene, rays, options, occluded, counted);
}
TraceStats TraceOccluded(const Wide8Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, WideCounters* counted) {
  return TraceWide(wide, scene, rays, options, occluded, counted);
}
TraceStats TraceOccludedStream(const Wide4Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                               const TraceOptions& options, uint8_t* occluded, StreamCounters* counted) {
  return TraceStream(wide, scene, rays, options, occluded, counted);
}
TraceStats TraceOccludedStream(const Wide8Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                               const TraceOptions& options, uint8_t* occluded, StreamCounters* counted) {
  return TraceStream(wide, scene, rays, options, occluded, counted);
}
void TraceIntersect(const Wide4Bvh& wide, const Scene& scene, std::span<const Ray> rays, const TraceOptions& options, Hit* hits) {
  IntersectWide(wide, scene, rays, options, hits);
}
void TraceIntersect(const Wide8Bvh& wide, const Scene& scene, std::span<const Ray> rays, const TraceOptions& options, Hit* hits) {
  IntersectWide(wide, scene, rays, options, hits);
}

std::vector<uint32_t> LeafSequence(const Bvh& bvh, const Scene& scene, const Ray& ray, Kernel kernel) {
  switch (kernel) {
    case Kernel::kLeftFirst: return BinaryLeaves<LeftFirstKernel>(bvh, scene, ray);
    case Kernel::kRightFirst: return BinaryLeaves<RightFirstKernel>(bvh, scene, ray);
    case Kernel::kFrontToBack: return BinaryLeaves<FrontToBackKernel>(bvh, scene, ray);
    case Kernel::kBackToFront: return BinaryLeaves<BackToFrontKernel>(bvh, scene, ray);
    default: return BinaryLeaves<StoredKernel>(bvh, scene, ray);
  }
}

std::vector<uint32_t> LeafSequence(const Wide4Bvh& wide, const Scene& scene, const Ray& ray, SimdPath simd) {
  std::vector<uint32_t> out;
  LeafRecorder rec{wide.packs.data(), &out};
  uint8_t occluded;
  KernelsFor(simd).w4.occluded(ViewOf(wide), scene, &ray, 1, &occluded, {.leaf_visit = &LeafRecorder::Visit, .leaf_ctx = &rec});
  return out;
}
std::vector<uint32_t> LeafSequence(const Wide8Bvh& wide, const Scene& scene, const Ray& ray, SimdPath simd) {
  std::vector<uint32_t> out;
  LeafRecorder rec{wide.packs.data(), &out};
  uint8_t occluded;
  KernelsFor(simd).w8.occluded(ViewOf(wide), scene, &ray, 1, &occluded, {.leaf_visit = &LeafRecorder::Visit, .leaf_ctx = &rec});
  return out;
}

Layout DefaultWideLayout() { return ActiveSimdPath() == SimdPath::kSse ? Layout::kWide4 : Layout::kWide8; }

absl::StatusOr<WideTree> WideTree::Build(const Bvh& bvh, Kernel kernel, Layout layout) {
  WideTree t;
  t.layout = layout;
  if (layout == Layout::kWide4) {
    absl::StatusOr<Wide4Bvh> w = CollapseBvh<4>(bvh, kernel);
    if (!w.ok()) return w.status();
    t.w4 = std::move(*w);
  } else if (layout == Layout::kWide8) {
    absl::StatusOr<Wide8Bvh> w = CollapseBvh<8>(bvh, kernel);
    if (!w.ok()) return w.status();
    t.w8 = std::move(*w);
  } else {
    return absl::InvalidArgumentError("a wide tree is wide4 or wide8");
  }
  return t;
}

absl::StatusOr<WideTree> WideTree::BuildForRays(const Bvh& bvh, Kernel kernel, const Scene& scene, std::span<const Ray> rays,
                                                 Layout layout) {
  if (rays.empty()) return Build(bvh, kernel, layout);
  std::vector<Ray> strided;
  if (rays.size() > kCollapseRays) {
    strided.reserve(kCollapseRays);
    for (size_t i = 0; i < kCollapseRays; ++i) strided.push_back(rays[i * rays.size() / kCollapseRays]);
    rays = strided;
  }
  WideTree t;
  t.layout = layout;
  if (layout == Layout::kWide4) {
    absl::StatusOr<Wide4Bvh> w = CollapseBvhForRays<4>(bvh, kernel, scene, rays);
    if (!w.ok()) return w.status();
    t.w4 = std::move(*w);
  } else if (layout == Layout::kWide8) {
    absl::StatusOr<Wide8Bvh> w = CollapseBvhForRays<8>(bvh, kernel, scene, rays);
    if (!w.ok()) return w.status();
    t.w8 = std::move(*w);
  } else {
    return absl::InvalidArgumentError("a wide tree is wide4 or wide8");
  }
  return t;
}

TraceStats WideTree::Occluded(const Scene& scene, std::span<const Ray> rays, const TraceOptions& o, uint8_t* occluded,
                              WideCounters* counted) const {
  return w8 ? TraceOccluded(*w8, scene, rays, o, occluded, counted) : TraceOccluded(*w4, scene, rays, o, occluded, counted);
}

void WideTree::Intersect(const Scene& scene, std::span<const Ray> rays, const TraceOptions& o, Hit* hits) const {
  if (w8) TraceIntersect(*w8, scene, rays, o, hits);
  else TraceIntersect(*w4, scene, rays, o, hits);
}

size_t WideTree::MemoryBytes() const { return w8 ? w8->MemoryBytes() : w4 ? w4->MemoryBytes() : 0; }
double WideTree::BuildMs() const { return w8 ? w8->build_ms : w4 ? w4->build_ms : 0; }

}  // namespace srdh

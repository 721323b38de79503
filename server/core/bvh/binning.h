// Binning of triangle centroids, shared by our top-down builders (the SRDH builder and its
// SAH fallback): they differ only in the cost they evaluate over the same candidate splits.
#pragma once

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>
#include <memory>
#include <mutex>
#include <cstdint>
#include <vector>

#include "core/geometry.h"

namespace srdh {

inline constexpr int kMaxBins = 64;

/// Per-triangle data the builders read: its box and centroid.
struct TriangleRefs {
  std::vector<Bounds3> box;
  std::vector<Vec3> centroid;
};

/// A box without a constructor, so that bin arrays cost nothing until written (builders
/// make one set per node, hundreds of thousands of times).
struct RawBox {
  float v[6];  ///< min x y z, max x y z
  void Set(const Bounds3& b) {
    for (int a = 0; a < 3; ++a) v[a] = b.min[a], v[3 + a] = b.max[a];
  }
  Bounds3 Get() const { return {{v[0], v[1], v[2]}, {v[3], v[4], v[5]}}; }
};

/// The bins of one axis over a node's triangles, with the boxes and counts of every
/// candidate split "bins 0..i left, i+1.. right", i in [0, bins - 2]. Entries past
/// bins - 2 are not written.
struct AxisBins {
  int bins;
  float lo, scale;   ///< bin(c) = (c - lo) * scale, clamped
  bool usable;       ///< false when every centroid is equal on this axis
  RawBox left_raw[kMaxBins], right_raw[kMaxBins];
  uint32_t left_count[kMaxBins], right_count[kMaxBins];

  Bounds3 LeftBox(int split) const { return left_raw[split].Get(); }
  Bounds3 RightBox(int split) const { return right_raw[split].Get(); }

  int Bin(float c) const {
    int b = static_cast<int>((c - lo) * scale);
    return std::clamp(b, 0, bins - 1);
  }
};

/// Bins ids[0, count) on all three axes: one pass for the centroid bounds, one for the
/// bins, both split over threads for large nodes.
inline void FillBins(const TriangleRefs& refs, const uint32_t* ids, uint32_t count, int bins,
                     AxisBins out[3]) {
  constexpr uint32_t kGrain = 16384;
  Bounds3 cb;
  if (count < 2 * kGrain) {
    for (uint32_t i = 0; i < count; ++i) cb.Extend(refs.centroid[ids[i]]);
  } else {
    cb = tbb::parallel_reduce(
      tbb::blocked_range<uint32_t>(0, count, kGrain), Bounds3(),
      [&](const tbb::blocked_range<uint32_t>& r, Bounds3 b) {
        for (uint32_t i = r.begin(); i < r.end(); ++i) b.Extend(refs.centroid[ids[i]]);
        return b;
      },
      [](Bounds3 a, const Bounds3& b) { a.Extend(b); return a; });
  }
  for (int a = 0; a < 3; ++a) {
    AxisBins& ab = out[a];
    ab.bins = bins;
    float extent = cb.max[a] - cb.min[a];
    ab.usable = extent > 0;
    ab.lo = cb.min[a];
    ab.scale = ab.usable ? bins / extent * (1.0f - 1e-6f) : 0.0f;
  }
  struct Partial {
    Bounds3 box[3][kMaxBins];
    uint32_t n[3][kMaxBins];
  };
  auto fill = [&](uint32_t begin, uint32_t end, Partial& p) {
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < bins; ++b) p.box[a][b] = Bounds3(), p.n[a][b] = 0;
    for (uint32_t i = begin; i < end; ++i) {
      uint32_t t = ids[i];
      const Vec3& c = refs.centroid[t];
      for (int a = 0; a < 3; ++a) {
        int b = out[a].Bin(c[a]);
        p.box[a][b].Extend(refs.box[t]);
        ++p.n[a][b];
      }
    }
  };
  std::unique_ptr<Partial> total(new Partial);  // not value-initialized: fill() sets what it uses
  if (count < 2 * kGrain) {
    fill(0, count, *total);
  } else {
    fill(0, 0, *total);
    std::mutex m;
    tbb::parallel_for(tbb::blocked_range<uint32_t>(0, count, kGrain), [&](const tbb::blocked_range<uint32_t>& r) {
      std::unique_ptr<Partial> p(new Partial);
      fill(r.begin(), r.end(), *p);
      std::lock_guard<std::mutex> lock(m);
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < bins; ++b) {
          total->box[a][b].Extend(p->box[a][b]);
          total->n[a][b] += p->n[a][b];
        }
    });
  }
  for (int a = 0; a < 3; ++a) {
    AxisBins& ab = out[a];
    if (!ab.usable) continue;
    Bounds3 acc;
    uint32_t c = 0;
    for (int i = 0; i < bins - 1; ++i) {
      acc.Extend(total->box[a][i]);
      c += total->n[a][i];
      ab.left_raw[i].Set(acc);
      ab.left_count[i] = c;
    }
    acc = Bounds3();
    c = 0;
    for (int i = bins - 1; i >= 1; --i) {
      acc.Extend(total->box[a][i]);
      c += total->n[a][i];
      ab.right_raw[i - 1].Set(acc);
      ab.right_count[i - 1] = c;
    }
  }
}

/// Reorders ids[0, count) so that triangles in bins <= split come first; returns how many
/// (left_count[split], by construction).
inline uint32_t PartitionByBin(const TriangleRefs& refs, uint32_t* ids, uint32_t count,
                               const AxisBins& ab, int axis, int split) {
  uint32_t* mid = std::partition(ids, ids + count, [&](uint32_t t) {
    return ab.Bin(refs.centroid[t][axis]) <= split;
  });
  return static_cast<uint32_t>(mid - ids);
}

}  // namespace srdh

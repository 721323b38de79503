// The SRDH builder: greedy, top-down, binned. See srdh_builder.h and docs/design.md for the
// cost; the choices the talk leaves open are documented on SrdhBuildOptions.
#include "core/srdh/srdh_builder.h"

#include <tbb/concurrent_vector.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>
#include <tbb/parallel_invoke.h>
#include <tbb/task_arena.h>

#include <atomic>
#include <chrono>
#include <limits>
#include <mutex>

#include "absl/strings/str_cat.h"
#include "core/bvh/binning.h"
#include "core/bvh/flatten.h"
#include "core/bvh/intersect.h"
#include "core/bvh/oracle.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/traverse.h"
#include "core/device/embree_device.h"
#include "core/srdh/occluders.h"
#include "core/srdh/sah_subset.h"
#include "core/srdh/refine.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr size_t kParallelRays = 8192;        // split a node's ray loop above this
constexpr uint32_t kParallelTriangles = 2048; // build children concurrently above this
constexpr uint32_t kEmbreeSubtreeTriangles = 1024;  // SAH subtrees this big go to Embree

/// Counts over a node's rays, per axis and per direction sign on that axis (group 0:
/// non-negative, 1: negative), as histograms over candidate split indices. With
/// S = bins - 1 candidates ("bins 0..i left"), for each ray:
///   t_left  in [0, S]: first i whose left box the ray enters (S: none)
///   t_right in [0, S]: the ray enters the right box of every i < t_right
///   min_bin in [0, bins]: smallest bin of a triangle it hits in the node (bins: none)
///   max_bin + 1 in [0, bins]: one past the largest (0: none)
///   m1 = min(min_bin, t_right): no hit on the left and enters the right, for i < m1
///   m2 = max(max_bin, t_left): no hit on the right and enters the left, for i >= m2
struct RayCounts {
  uint32_t t_left[3][2][kMaxBins + 1];
  uint32_t t_right[3][2][kMaxBins + 1];
  uint32_t min_bin[3][2][kMaxBins + 1];
  uint32_t max_bin1[3][2][kMaxBins + 1];
  uint32_t m1[3][2][kMaxBins + 1];
  uint32_t m2[3][2][kMaxBins + 1];
  uint32_t rays[3][2];
  uint32_t hit_rays[3][2];

  RayCounts() { std::memset(this, 0, sizeof(*this)); }
  void Add(const RayCounts& o) {
    const uint32_t* src = reinterpret_cast<const uint32_t*>(&o);
    uint32_t* dst = reinterpret_cast<uint32_t*>(this);
    for (size_t i = 0; i < sizeof(*this) / 4; ++i) dst[i] += src[i];
  }
};

struct Choice {
  float cost = kInf;
  int axis = -1;
  int split = -1;
  Kernel kernel = Kernel::kLeftFirst;
};

/// Prefix sums turned into per-candidate queries.
struct Cumulative {
  uint32_t at_most[kMaxBins + 1];  ///< #values <= i
  void From(const uint32_t* h, int n) {
    uint32_t c = 0;
    for (int i = 0; i < n; ++i) at_most[i] = (c += h[i]);
  }
};

class SrdhBuilder {
 public:
  SrdhBuilder(const Scene& scene, const RaySet& set, const SrdhBuildOptions& o)
      : scene_(scene), set_(set), o_(o), bins_(std::clamp(o.bins, 2, kMaxBins)) {}

  absl::StatusOr<Bvh> Build(SrdhBuildStats* stats) {
    uint32_t n = static_cast<uint32_t>(scene_.TriangleCount());
    refs_.box.resize(n);
    refs_.centroid.resize(n);
    const Bounds3 root_box = tbb::parallel_reduce(
        tbb::blocked_range<uint32_t>(0, n, 16384), Bounds3{},
        [&](const tbb::blocked_range<uint32_t>& range, Bounds3 box) {
          for (uint32_t t = range.begin(); t < range.end(); ++t) {
            refs_.box[t] = scene_.TriangleBounds(t);
            refs_.centroid[t] = refs_.box[t].Center();
            box.Extend(refs_.box[t]);
          }
          return box;
        },
        [](Bounds3 a, const Bounds3& b) {
          a.Extend(b);
          return a;
        });
    if (o_.sah_tree) subsets_ = SahSubsets::Of(*o_.sah_tree, n);
    ids_.resize(n);
    pos_.resize(n);
    for (uint32_t t = 0; t < n; ++t) ids_[t] = pos_[t] = t;
    pre_.reserve(set_.rays.size());
    std::vector<uint32_t> rays;
    for (uint32_t i = 0; i < set_.rays.size(); ++i) {
      pre_.emplace_back(set_.rays[i]);
      if (IntersectBox(root_box, pre_.back())) rays.push_back(i);
    }
    BuildNode* root = BuildForRays(0, n, root_box, std::move(rays), 1);
    absl::StatusOr<Bvh> bvh = FlattenBuildTree(root, root_box, scene_);
    if (stats) {
      stats->inner_nodes = inner_;
      stats->sah_fallback_nodes = fallback_;
      stats->restricted_subtrees = restricted_;
      stats->occluder_nodes = occluder_nodes_;
      stats->occluder_triangles = occluder_triangles_;
      for (int k = 0; k < 4; ++k) stats->kernel_count[k] = kernel_count_[k];
    }
    return bvh;
  }

 private:
  uint32_t Pos(uint32_t t) const { return std::atomic_ref<const uint32_t>(pos_[t]).load(std::memory_order_relaxed); }
  void SetPos(uint32_t t, uint32_t p) { std::atomic_ref<uint32_t>(pos_[t]).store(p, std::memory_order_relaxed); }

  BuildNode* NewNode() { return &*nodes_.grow_by(1); }

  /// Fewer candidate planes for small nodes: n triangles have at most n centroids.
  int BinsFor(uint32_t n) const { return static_cast<int>(std::min<uint32_t>(bins_, std::max<uint32_t>(4, 2 * n))); }

  bool Cancelled() const { return o_.cancel && o_.cancel->load(std::memory_order_relaxed); }

  BuildNode* Leaf(uint32_t begin, uint32_t end) {
    if (o_.triangles_done) o_.triangles_done->fetch_add(end - begin, std::memory_order_relaxed);
    BuildNode* n = NewNode();
    n->triangles = ids_.data() + begin;
    n->count = end - begin;
    return n;
  }

  Bounds3 RangeBox(uint32_t begin, uint32_t end) const {
    Bounds3 b;
    for (uint32_t i = begin; i < end; ++i) b.Extend(refs_.box[ids_[i]]);
    return b;
  }

  /// Splits [begin, end) at the median centroid of its largest axis (all centroids may
  /// coincide; then any split is as good).
  uint32_t MedianSplit(uint32_t begin, uint32_t end, int* axis) {
    Bounds3 cb;
    for (uint32_t i = begin; i < end; ++i) cb.Extend(refs_.centroid[ids_[i]]);
    *axis = cb.LargestAxis();
    uint32_t mid = begin + (end - begin) / 2;
    std::nth_element(ids_.begin() + begin, ids_.begin() + mid, ids_.begin() + end,
                     [&](uint32_t a, uint32_t b) { return refs_.centroid[a][*axis] < refs_.centroid[b][*axis]; });
    return mid;
  }

  /// An inner node over [begin, mid) and [mid, end); the child boxes come from the bins
  /// when the split did (`ab`, exact unions), otherwise from the triangles.
  BuildNode* Inner(uint32_t begin, uint32_t mid, uint32_t end, int axis, Kernel kernel,
                   const AxisBins* ab, int split, bool track_positions) {
    if (!track_positions) {
      // SAH subtrees see no rays, so nobody asks where their triangles are.
    } else if (end - begin >= kParallelTriangles)
      tbb::parallel_for(begin, end, [&](uint32_t i) { SetPos(ids_[i], i); });
    else
      for (uint32_t i = begin; i < end; ++i) SetPos(ids_[i], i);
    BuildNode* n = NewNode();
    n->axis = static_cast<int8_t>(axis);
    n->order = static_cast<uint8_t>(kernel);
    n->child_box[0] = ab ? ab->LeftBox(split) : RangeBox(begin, mid);
    n->child_box[1] = ab ? ab->RightBox(split) : RangeBox(mid, end);
    ++inner_;
    ++kernel_count_[static_cast<int>(kernel)];
    return n;
  }

  /// The fallback order of an SAH-built node: the fixed kernel (left/right-first meaning
  /// lower/upper side, as on the SAH tree), or the child with the larger box first.
  void SetFallbackOrder(BuildNode* n) const {
    if (o_.fallback_larger_area_first) {
      n->order = static_cast<uint8_t>(n->child_box[0].Area() >= n->child_box[1].Area() ? Kernel::kLeftFirst : Kernel::kRightFirst);
      n->geometric_order = false;  // child[0] / child[1], whichever side they flatten to
    } else {
      n->order = static_cast<uint8_t>(o_.fallback_kernel);
      n->geometric_order = true;
    }
  }

  /// Marks an Embree-built subtree with the fallback kernel, counts it, reports progress.
  void AdoptSubtree(BuildNode* n) {
    if (n->count > 0) {
      if (o_.triangles_done) o_.triangles_done->fetch_add(n->count, std::memory_order_relaxed);
      return;
    }
    ++fallback_;
    SetFallbackOrder(n);
    AdoptSubtree(n->child[0]);
    AdoptSubtree(n->child[1]);
  }

  /// The binned SAH over [begin, end), for subtrees the rays do not reach: the SAH tree
  /// restricted to them where the options name it; else large ones go to Embree's SAH
  /// builder (several times faster than ours), small ones stay here.
  BuildNode* BuildSahSubtree(uint32_t begin, uint32_t end, const Bounds3& box, int depth) {
    uint32_t n = end - begin;
    if (subsets_ && depth + subsets_->depth() < kMaxTreeDepth && !Cancelled()) {
      const SahSubsets::Sink sink{[this] { return NewNode(); },
                                  [this](BuildNode* node) {
                                    ++fallback_;
                                    SetFallbackOrder(node);
                                  },
                                  [this](BuildNode* leaf) {
                                    if (o_.triangles_done) o_.triangles_done->fetch_add(leaf->count, std::memory_order_relaxed);
                                  }};
      ++restricted_;
      const SahSubsets::LeafRule rule{o_.max_leaf_size, o_.cost_box, o_.cost_triangle};
      return subsets_->Restrict({ids_.data() + begin, n}, refs_.box, rule, sink);
    }
    if (n >= kEmbreeSubtreeTriangles && !Cancelled()) {
      SahBuildOptions so;
      so.max_leaf_size = o_.max_leaf_size;
      so.traversal_cost = o_.cost_box;
      so.intersection_cost = o_.cost_triangle;
      absl::StatusOr<BuildNode*> sub = embree_.Build(scene_, {ids_.data() + begin, n}, so, kMaxTreeDepth - depth - 1, &refs_.box);
      if (sub.ok()) {
        AdoptSubtree(*sub);
        return *sub;
      }
    }
    ++fallback_;
    if (n == 1 || ((depth >= kMaxTreeDepth - 1 || Cancelled()) && n <= 0xffff)) return Leaf(begin, end);
    std::unique_ptr<AxisBins[]> bins(new AxisBins[3]);  // uninitialized; FillBins writes what is read
    AxisBins* ab = bins.get();
    FillBins(refs_, ids_.data() + begin, n, BinsFor(n), ab);
    Choice best;
    float inv_area = box.Area() > 0 ? 1.0f / box.Area() : 0.0f;
    for (int a = 0; a < 3; ++a) {
      if (!ab[a].usable) continue;
      for (int i = 0; i < ab[a].bins - 1; ++i) {
        if (!ab[a].left_count[i] || !ab[a].right_count[i]) continue;
        float c = o_.cost_box + o_.cost_triangle * inv_area *
                                    (ab[a].LeftBox(i).Area() * ab[a].left_count[i] +
                                     ab[a].RightBox(i).Area() * ab[a].right_count[i]);
        if (c < best.cost) best = {c, a, i, o_.fallback_kernel};
      }
    }
    if (n <= static_cast<uint32_t>(o_.max_leaf_size) && o_.cost_triangle * n <= best.cost) return Leaf(begin, end);
    int axis;
    uint32_t mid = best.axis >= 0
                       ? begin + PartitionByBin(refs_, ids_.data() + begin, n, ab[best.axis], best.axis, best.split)
                       : MedianSplit(begin, end, &axis);
    if (best.axis >= 0) axis = best.axis;
    BuildNode* node = Inner(begin, mid, end, axis, o_.fallback_kernel, best.axis >= 0 ? &ab[best.axis] : nullptr,
                            best.split, /*track_positions=*/false);
    if (o_.fallback_larger_area_first) {
      --kernel_count_[static_cast<int>(o_.fallback_kernel)];
      SetFallbackOrder(node);
      ++kernel_count_[node->order];
    }
    bins.reset();
    Recurse(node, begin, mid, end, {}, {}, depth, /*sah=*/true);
    return node;
  }

  /// Per-ray histogram entries at a node (the loop the build spends its time in).
  void CountRay(uint32_t ray, uint32_t begin, uint32_t end, const AxisBins ab[3], RayCounts& c) const {
    const int nb = ab[0].bins;
    int mn[3] = {nb, nb, nb}, mx[3] = {-1, -1, -1};
    for (uint32_t t : set_.hits.Of(ray)) {
      uint32_t p = Pos(t);
      if (p < begin || p >= end) continue;
      for (int a = 0; a < 3; ++a) {
        if (!ab[a].usable) continue;
        int b = ab[a].Bin(refs_.centroid[t][a]);
        mn[a] = std::min(mn[a], b);
        mx[a] = std::max(mx[a], b);
      }
    }
    const RayPrecomp& r = pre_[ray];
    const int s = nb - 1;
    for (int a = 0; a < 3; ++a) {
      if (!ab[a].usable) continue;
      int g = r.dir_neg[a];
      int t_left = s, t_right = 0;
      if (o_.miss_weight == SrdhBuildOptions::MissWeight::kExact) {
        int lo = 0, hi = s;  // smallest i whose (growing) left box the ray enters
        while (lo < hi) {
          int mid = (lo + hi) / 2;
          if (IntersectBox(ab[a].left_raw[mid].v, r)) hi = mid; else lo = mid + 1;
        }
        t_left = lo;
        lo = 0, hi = s;  // smallest i whose (shrinking) right box it misses
        while (lo < hi) {
          int mid = (lo + hi) / 2;
          if (!IntersectBox(ab[a].right_raw[mid].v, r)) hi = mid; else lo = mid + 1;
        }
        t_right = lo;
        // A hit inside a box means the ray enters it, whatever rounding says.
        t_left = std::min(t_left, std::min(mn[a], s));
        t_right = std::max(t_right, std::min(mx[a], s));
      }
      ++c.rays[a][g];
      c.hit_rays[a][g] += mn[a] < nb;
      ++c.t_left[a][g][t_left];
      ++c.t_right[a][g][t_right];
      ++c.min_bin[a][g][mn[a]];
      ++c.max_bin1[a][g][mx[a] + 1];
      ++c.m1[a][g][std::min(mn[a], t_right)];
      ++c.m2[a][g][std::min(std::max(mx[a], t_left), s)];
    }
  }

  RayCounts Count(const std::vector<uint32_t>& rays, uint32_t begin, uint32_t end, const AxisBins ab[3]) const {
    RayCounts total;  // returned by value: the caller keeps it on the heap
    if (rays.size() < kParallelRays) {
      for (uint32_t r : rays) CountRay(r, begin, end, ab, total);
      return total;
    }
    std::mutex m;
    tbb::parallel_for(tbb::blocked_range<size_t>(0, rays.size(), 4096), [&](const tbb::blocked_range<size_t>& range) {
      auto local = std::make_unique<RayCounts>();
      for (size_t i = range.begin(); i < range.end(); ++i) CountRay(rays[i], begin, end, ab, *local);
      std::lock_guard<std::mutex> lock(m);
      total.Add(*local);
    });
    return total;
  }

  /// The SRDH cost of every candidate and allowed kernel; the cheapest.
  Choice Evaluate(const RayCounts& c, const AxisBins ab[3], const Bounds3& box, int bins) const {
    Choice best;
    const float cb = o_.cost_box, cp = o_.cost_triangle;
    const bool exact = o_.miss_weight == SrdhBuildOptions::MissWeight::kExact;
    const bool hit_aware = o_.subtree_cost == SrdhBuildOptions::SubtreeCost::kHitAware;
    float inv_area = box.Area() > 0 ? 1.0f / box.Area() : 0.0f;
    for (int a = 0; a < 3; ++a) {
      if (!ab[a].usable) continue;
      Cumulative t_left[2], t_right[2], min_bin[2], max_bin1[2], m1[2], m2[2];
      for (int g = 0; g < 2; ++g) {
        t_left[g].From(c.t_left[a][g], bins + 1);
        t_right[g].From(c.t_right[a][g], bins + 1);
        min_bin[g].From(c.min_bin[a][g], bins + 1);
        max_bin1[g].From(c.max_bin1[a][g], bins + 1);
        m1[g].From(c.m1[a][g], bins + 1);
        m2[g].From(c.m2[a][g], bins + 1);
      }
      for (int i = 0; i < bins - 1; ++i) {
        float nl = static_cast<float>(ab[a].left_count[i]), nr = static_cast<float>(ab[a].right_count[i]);
        if (nl == 0 || nr == 0) continue;
        float pl = ab[a].LeftBox(i).Area() * inv_area, pr = ab[a].RightBox(i).Area() * inv_area;
        float hit_l = hit_aware ? 2.0f * std::log2(nl) + 1.0f : nl;
        float hit_r = hit_aware ? 2.0f * std::log2(nr) + 1.0f : nr;
        float left_first[2], right_first[2];  // cost of each order, per direction group
        for (int g = 0; g < 2; ++g) {
          float rays = static_cast<float>(c.rays[a][g]);
          float hit = static_cast<float>(c.hit_rays[a][g]);
          float h_left = static_cast<float>(min_bin[g].at_most[i]);              // #H(L)
          float h_right = rays - static_cast<float>(max_bin1[g].at_most[i + 1]); // #H(R): max_bin > i
          float i_left, i_right, no_left_hit_enter_right, no_right_hit_enter_left;
          if (exact) {
            i_left = static_cast<float>(t_left[g].at_most[i]);
            i_right = rays - static_cast<float>(t_right[g].at_most[i]);
            no_left_hit_enter_right = rays - static_cast<float>(m1[g].at_most[i]);
            no_right_hit_enter_left = static_cast<float>(m2[g].at_most[i]);
          } else {
            i_left = h_left + (rays - h_left) * pl;
            i_right = h_right + (rays - h_right) * pr;
            no_left_hit_enter_right = (hit - h_left) + (rays - hit) * pr;
            no_right_hit_enter_left = (hit - h_right) + (rays - hit) * pl;
          }
          // Entering rays split into those that hit in the child (cost hit_*) and the rest
          // (cost n): a ray with no hit on one side that enters the other either hits there
          // (hit - h_side of them) or nowhere in the node.
          float l_hit_enter = h_left, l_miss_enter = i_left - h_left;
          float r_hit_enter = h_right, r_miss_enter = i_right - h_right;
          float r_after_l_hit = hit - h_left, r_after_l_miss = no_left_hit_enter_right - (hit - h_left);
          float l_after_r_hit = hit - h_right, l_after_r_miss = no_right_hit_enter_left - (hit - h_right);
          left_first[g] = cb * rays + cp * (hit_l * l_hit_enter + nl * l_miss_enter) + cb * (rays - h_left) +
                  cp * (hit_r * r_after_l_hit + nr * r_after_l_miss);
          right_first[g] = cb * rays + cp * (hit_r * r_hit_enter + nr * r_miss_enter) + cb * (rays - h_right) +
                  cp * (hit_l * l_after_r_hit + nl * l_after_r_miss);
        }
        // The SAH's estimate for a ray entering the node, blended in where rays are few.
        float total_rays = static_cast<float>(c.rays[a][0] + c.rays[a][1]);
        float w = o_.prior_rays > 0 ? total_rays / (total_rays + o_.prior_rays) : 1.0f;
        float sah = cb + cp * (pl * nl + pr * nr);
        auto consider = [&](float cost, Kernel k) {
          if (w < 1.0f) cost = total_rays * (w * cost / std::max(total_rays, 1.0f) + (1 - w) * sah);
          if (cost < best.cost) best = {cost, a, i, k};
        };
        if (o_.kernels != SrdhBuildOptions::KernelSet::kFrontBack) {
          consider(left_first[0] + left_first[1], Kernel::kLeftFirst);
          consider(right_first[0] + right_first[1], Kernel::kRightFirst);
        }
        if (o_.kernels != SrdhBuildOptions::KernelSet::kLeftRight) {
          consider(left_first[0] + right_first[1], Kernel::kFrontToBack);  // non-negative direction: lower side first
          consider(right_first[0] + left_first[1], Kernel::kBackToFront);
        }
      }
    }
    return best;
  }

  /// The subtree over [begin, end) by the SRDH cost of `rays`, the training rays that reach
  /// it (a leaf, or the best split and kernel, each child built for the rays that reach it);
  /// with fewer than min_rays of them, BuildSahSubtree's.
  BuildNode* BuildForRays(uint32_t begin, uint32_t end, const Bounds3& box, std::vector<uint32_t> rays, int depth) {
    uint32_t n = end - begin;
    if (rays.size() < static_cast<size_t>(std::max(o_.min_rays, 1)) || Cancelled()) return BuildSahSubtree(begin, end, box, depth);
    if (n == 1 || (depth >= kMaxTreeDepth - 1 && n <= 0xffff)) return Leaf(begin, end);
    if (o_.occluders && depth + 8 < kMaxTreeDepth)
      if (BuildNode* node = OccluderSplit(begin, end, rays, depth)) return node;
    std::unique_ptr<AxisBins[]> bins(new AxisBins[3]);  // uninitialized; FillBins writes what is read
    AxisBins* ab = bins.get();
    FillBins(refs_, ids_.data() + begin, n, BinsFor(n), ab);
    Choice best = Evaluate(*std::make_unique<RayCounts>(Count(rays, begin, end, ab)), ab, box, ab[0].bins);
    float leaf_cost = o_.cost_triangle * n * rays.size();
    if (n <= static_cast<uint32_t>(o_.max_leaf_size) && leaf_cost <= best.cost) return Leaf(begin, end);
    int axis;
    uint32_t mid = best.axis >= 0
                       ? begin + PartitionByBin(refs_, ids_.data() + begin, n, ab[best.axis], best.axis, best.split)
                       : MedianSplit(begin, end, &axis);
    if (best.axis >= 0) axis = best.axis;
    BuildNode* node = Inner(begin, mid, end, axis, best.axis >= 0 ? best.kernel : Kernel::kLeftFirst,
                            best.axis >= 0 ? &ab[best.axis] : nullptr, best.split, /*track_positions=*/true);
    bins.reset();
    RouteAndRecurse(node, begin, mid, end, std::move(rays), depth);
    return node;
  }

  /// The occluder split at [begin, end) when it pays (occluders.h): the chosen triangles moved
  /// to the front of the range, their child first (built for the rays that enter it, like
  /// any child); null when none pays.
  BuildNode* OccluderSplit(uint32_t begin, uint32_t end, std::vector<uint32_t>& rays, int depth) {
    const OccluderCosts costs{o_.cost_box, o_.cost_triangle, o_.max_leaf_size, o_.occluder_min_rays};
    const OccluderPick pick = PickOccluders(rays, set_.hits, end - begin, [&](uint32_t t) {
      const uint32_t p = Pos(t);
      return p >= begin && p < end;
    }, costs);
    if (pick.triangles.empty()) return nullptr;
    const uint32_t mid = begin + static_cast<uint32_t>(pick.triangles.size());
    for (uint32_t q = begin; q < mid; ++q) {
      const uint32_t p = Pos(pick.triangles[q - begin]);
      std::swap(ids_[p], ids_[q]);
      SetPos(ids_[p], p);
      SetPos(ids_[q], q);
    }
    BuildNode* node = Inner(begin, mid, end, /*axis=*/-1, Kernel::kLeftFirst, nullptr, -1, /*track_positions=*/true);
    ++occluder_nodes_;
    occluder_triangles_ += mid - begin;
    RouteAndRecurse(node, begin, mid, end, std::move(rays), depth);
    return node;
  }

  /// The rays each child of `node` sees (the first child every ray that enters it; the second
  /// only those that found no hit in the first: the traversal stops at the first hit), and
  /// the children built for them.
  void RouteAndRecurse(BuildNode* node, uint32_t begin, uint32_t mid, uint32_t end, std::vector<uint32_t> rays, int depth) {
    std::vector<uint8_t> to(rays.size());
    auto route = [&](size_t k) {
      uint32_t r = rays[k];
      bool hit_l = false, hit_r = false;
      for (uint32_t t : set_.hits.Of(r)) {
        uint32_t p = Pos(t);
        hit_l |= p >= begin && p < mid;
        hit_r |= p >= mid && p < end;
      }
      bool in_l = hit_l || IntersectBox(node->child_box[0], pre_[r]);
      bool in_r = hit_r || IntersectBox(node->child_box[1], pre_[r]);
      bool left_first = StoredLeftFirst(static_cast<Kernel>(node->order), node->axis, pre_[r]);
      bool go_l = left_first ? in_l : in_l && !hit_r;
      bool go_r = left_first ? in_r && !hit_l : in_r;
      to[k] = static_cast<uint8_t>(go_l | (go_r << 1));
    };
    if (rays.size() >= kParallelRays) tbb::parallel_for(size_t{0}, rays.size(), route);
    else for (size_t k = 0; k < rays.size(); ++k) route(k);
    std::vector<uint32_t> left_rays, right_rays;
    for (size_t k = 0; k < rays.size(); ++k) {
      if (to[k] & 1) left_rays.push_back(rays[k]);
      if (to[k] & 2) right_rays.push_back(rays[k]);
    }
    std::vector<uint32_t>().swap(rays);
    Recurse(node, begin, mid, end, std::move(left_rays), std::move(right_rays), depth, false);
  }

  void Recurse(BuildNode* node, uint32_t begin, uint32_t mid, uint32_t end, std::vector<uint32_t> left_rays,
               std::vector<uint32_t> right_rays, int depth, bool sah) {
    auto left = [&] {
      node->child[0] = sah ? BuildSahSubtree(begin, mid, node->child_box[0], depth + 1)
                           : BuildForRays(begin, mid, node->child_box[0], std::move(left_rays), depth + 1);
    };
    auto right = [&] {
      node->child[1] = sah ? BuildSahSubtree(mid, end, node->child_box[1], depth + 1)
                           : BuildForRays(mid, end, node->child_box[1], std::move(right_rays), depth + 1);
    };
    if (end - begin >= kParallelTriangles) tbb::parallel_invoke(left, right);
    else left(), right();
  }

  const Scene& scene_;
  const RaySet& set_;
  const SrdhBuildOptions o_;
  const int bins_;
  TriangleRefs refs_;
  std::vector<uint32_t> ids_, pos_;
  std::vector<RayPrecomp> pre_;
  tbb::concurrent_vector<BuildNode> nodes_;
  EmbreeSubtrees embree_;  // owns the Embree-built subtrees until the builder is gone
  std::unique_ptr<SahSubsets> subsets_;  // o_.sah_tree, restricted to silent subtrees
  std::atomic<uint64_t> inner_{0}, fallback_{0}, restricted_{0}, occluder_nodes_{0}, occluder_triangles_{0};
  std::atomic<uint64_t> kernel_count_[4] = {};
};

}  // namespace

namespace {

struct FixedKernelSteps {
  Kernel kernel = Kernel::kFrontToBack;
  uint64_t steps = std::numeric_limits<uint64_t>::max();
};

/// The fixed kernel with the fewest traversal steps on `rays` (front-to-back, back-to-front,
/// left-first, right-first: the first of equals) and its steps.
FixedKernelSteps CheapestFixedKernel(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads) {
  FixedKernelSteps best;
  std::vector<uint8_t> occ(rays.size());
  for (Kernel k : {Kernel::kFrontToBack, Kernel::kBackToFront, Kernel::kLeftFirst, Kernel::kRightFirst}) {
    uint64_t steps = TraceOccluded(bvh, scene, rays, {.kernel = k, .threads = threads}, occ.data()).counters.traversal_steps;
    if (steps < best.steps) best = {k, steps};
  }
  return best;
}

}  // namespace

Kernel BestSahKernel(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads) {
  return CheapestFixedKernel(bvh, scene, rays, threads).kernel;
}

uint64_t ChooseFallbackOrder(const Bvh& sah, const Scene& scene, std::span<const Ray> rays, SrdhBuildOptions* o,
                             int threads) {
  const FixedKernelSteps fixed = CheapestFixedKernel(sah, scene, rays, threads);
  o->fallback_kernel = fixed.kernel;
  o->fallback_larger_area_first = false;
  uint64_t best = fixed.steps;
  uint64_t larger = StoredSteps(LargerAreaFirst(sah), scene, rays, threads);
  if (larger < best) best = larger, o->fallback_larger_area_first = true;
  return best;
}

absl::StatusOr<Bvh> BuildSrdhBvh(const Scene& scene, const RaySet& ray_set, const SrdhBuildOptions& options,
                                 SrdhBuildStats* stats) {
  if (scene.TriangleCount() == 0) return absl::InvalidArgumentError("cannot build a BVH over no triangles");
  if (ray_set.hits.RayCount() != ray_set.rays.size())
    return absl::InvalidArgumentError(absl::StrCat("ray set has ", ray_set.rays.size(), " rays but hits for ",
                                                   ray_set.hits.RayCount()));
  for (uint32_t t : ray_set.hits.triangles)
    if (t >= scene.TriangleCount()) return absl::InvalidArgumentError(absl::StrCat("hit names triangle ", t));
  auto start = std::chrono::steady_clock::now();
  absl::StatusOr<Bvh> bvh;
  tbb::task_arena arena(options.threads > 0 ? options.threads : tbb::task_arena::automatic);
  arena.execute([&] {
    SrdhBuilder builder(scene, ray_set, options);
    bvh = builder.Build(stats);
  });
  if (options.cancel && options.cancel->load()) return absl::CancelledError("SRDH build cancelled");
  if (bvh.ok() && !ray_set.rays.empty() && (options.rotate || options.refine)) {
    auto refine_start = std::chrono::steady_clock::now();
    uint64_t before = 0, rotations = 0;
    if (options.rotate) {
      absl::StatusOr<RefineStats> r = RotateByExactCost(*bvh, scene, ray_set.rays,
                                                        {.max_passes = options.rotate_passes, .min_rays = std::max(1, options.min_rays),
                                                         .time_budget_ms = options.refine_budget_ms, .threads = options.threads,
                                                         .cancel = options.cancel});
      if (!r.ok()) return r.status();
      before = r->steps_before;
      rotations = r->nodes_changed;
    }
    uint64_t after = before;
    if (options.refine) {
      double left = options.refine_budget_ms > 0 ? std::max(1.0, options.refine_budget_ms - MsSince(refine_start)) : 0;
      absl::StatusOr<RefineStats> r = RefineOrders(*bvh, scene, ray_set.rays,
                                                   {.time_budget_ms = left, .threads = options.threads, .cancel = options.cancel});
      if (!r.ok()) return r.status();
      if (!options.rotate) before = r->steps_before;
      after = r->steps_after;
    } else {
      after = StoredSteps(*bvh, scene, ray_set.rays, options.threads);
    }
    if (stats) {
      stats->refine_ms = MsSince(refine_start);
      stats->steps_built = before;
      stats->steps_refined = after;
      stats->rotations = rotations;
      for (uint64_t& k : stats->kernel_count) k = 0;
      for (const Node& n : bvh->nodes)
        if (!n.IsLeaf()) ++stats->kernel_count[n.order];
    }
  }
  if (stats) stats->build_ms = MsSince(start);
  return bvh;
}

}  // namespace srdh

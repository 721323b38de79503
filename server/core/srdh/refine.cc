#include "core/srdh/refine.h"

#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_invoke.h>
#include <tbb/parallel_reduce.h>
#include <tbb/task_arena.h>

#include <array>
#include <chrono>
#include <vector>

#include "absl/strings/str_cat.h"
#include "core/bvh/kernel.h"
#include "core/bvh/traverse.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

constexpr size_t kParallelRays = 2048;
constexpr int kParallelDepth = 10;  // the top levels in parallel, whatever their ray counts

/// Steps of one ray popped at `start`, under the stored orders, and whether it found a hit
/// in that subtree: the counted any-hit traversal begun at an inner node.
struct SubtreeResult {
  uint32_t steps = 0;
  bool found = false;
};

SubtreeResult SubtreeCost(const Bvh& bvh, const Scene& scene, uint32_t start, const RayPrecomp& r) {
  AnyHitLeaf leaf{bvh, scene, r.tmax};
  StoredKernel stored;
  StepCountVisit steps;
  SubtreeResult out;
  out.found = TraverseFrom(FlatTree{bvh.nodes.data()}, start, r, stored, leaf, steps);
  out.steps = steps.steps;
  return out;
}

class Refiner {
 public:
  Refiner(Bvh& bvh, const Scene& scene, std::span<const Ray> rays, const RefineOptions& o)
      : bvh_(bvh), scene_(scene), o_(o), start_(std::chrono::steady_clock::now()) {
    pre_.reserve(rays.size());
    for (const Ray& r : rays) pre_.emplace_back(r);
  }

  /// One top-down pass; the nodes whose order changed.
  uint64_t Pass() {
    changed_ = 0;
    std::vector<uint32_t> all(pre_.size());
    for (uint32_t i = 0; i < all.size(); ++i) all[i] = i;
    Visit(0, std::move(all), 0);
    return changed_;
  }

  bool OutOfTime() const {
    if (o_.cancel && o_.cancel->load(std::memory_order_relaxed)) return true;
    return o_.time_budget_ms > 0 && MsSince(start_) > o_.time_budget_ms;
  }

 private:
  void Visit(uint32_t index, std::vector<uint32_t> rays, int depth) {
    Node& node = bvh_.nodes[index];
    if (node.IsLeaf() || rays.empty() || OutOfTime()) return;
    // The rays that pass this node's box reach both children's box tests in some order.
    std::vector<uint32_t> inside;
    inside.reserve(rays.size());
    for (uint32_t r : rays) {
      float t;
      if (IntersectBox(node, pre_[r], pre_[r].tmax, &t)) inside.push_back(r);
    }
    std::vector<uint32_t>().swap(rays);
    const uint32_t left = index + 1, right = node.offset;
    std::vector<SubtreeResult> in_left(inside.size()), in_right(inside.size());
    auto measure = [&](size_t k) {
      in_left[k] = SubtreeCost(bvh_, scene_, left, pre_[inside[k]]);
      in_right[k] = SubtreeCost(bvh_, scene_, right, pre_[inside[k]]);
    };
    if (inside.size() >= kParallelRays) tbb::parallel_for(size_t{0}, inside.size(), measure);
    else for (size_t k = 0; k < inside.size(); ++k) measure(k);
    auto cost_of = [&](Kernel kernel) {
      uint64_t c = 0;
      for (size_t k = 0; k < inside.size(); ++k) {
        bool lf = StoredLeftFirst(kernel, node.axis, pre_[inside[k]]);
        const SubtreeResult& first = lf ? in_left[k] : in_right[k];
        const SubtreeResult& second = lf ? in_right[k] : in_left[k];
        c += first.steps + (first.found ? 0 : second.steps);
      }
      return c;
    };
    Kernel current = static_cast<Kernel>(node.order);
    Kernel best = current;
    uint64_t best_cost = cost_of(current);
    std::array<Kernel, 4> candidates = {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront};
    for (int i = 0; i < (o_.all_kernels ? 4 : 2); ++i) {
      if (candidates[i] == current) continue;
      uint64_t c = cost_of(candidates[i]);
      if (c < best_cost) best_cost = c, best = candidates[i];
    }
    if (best != current) {
      node.order = static_cast<uint8_t>(best);
      ++changed_;
    }
    std::vector<uint32_t> to_left, to_right;
    for (size_t k = 0; k < inside.size(); ++k) {
      bool lf = StoredLeftFirst(best, node.axis, pre_[inside[k]]);
      bool first_found = lf ? in_left[k].found : in_right[k].found;
      (lf ? to_left : to_right).push_back(inside[k]);
      if (!first_found) (lf ? to_right : to_left).push_back(inside[k]);
    }
    size_t work = inside.size();
    std::vector<uint32_t>().swap(inside);
    std::vector<SubtreeResult>().swap(in_left);
    std::vector<SubtreeResult>().swap(in_right);
    if (work >= kParallelRays || depth < kParallelDepth)
      tbb::parallel_invoke([&] { Visit(left, std::move(to_left), depth + 1); }, [&] { Visit(right, std::move(to_right), depth + 1); });
    else
      Visit(left, std::move(to_left), depth + 1), Visit(right, std::move(to_right), depth + 1);
  }

  Bvh& bvh_;
  const Scene& scene_;
  const RefineOptions o_;
  std::chrono::steady_clock::time_point start_;
  std::vector<RayPrecomp> pre_;
  std::atomic<uint64_t> changed_{0};
};

bool Storable(Kernel k) {
  return k == Kernel::kLeftFirst || k == Kernel::kRightFirst || k == Kernel::kFrontToBack || k == Kernel::kBackToFront;
}

}  // namespace

void StoreOrder(Bvh& bvh, Kernel kernel) {
  for (Node& n : bvh.nodes)
    if (!n.IsLeaf()) n.order = static_cast<uint8_t>(kernel);
}

uint64_t StoredSteps(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads) {
  std::vector<uint8_t> occ(rays.size());
  return TraceOccluded(bvh, scene, rays, {.kernel = Kernel::kStored, .threads = threads}, occ.data()).counters.traversal_steps;
}

absl::StatusOr<RefineStats> RefineOrders(Bvh& bvh, const Scene& scene, std::span<const Ray> rays, const RefineOptions& options) {
  if (bvh.nodes.empty()) return absl::InvalidArgumentError("cannot refine an empty tree");
  for (const Node& n : bvh.nodes)
    if (!n.IsLeaf() && !Storable(static_cast<Kernel>(n.order)))
      return absl::InvalidArgumentError(absl::StrCat("a node stores order ", n.order, ", which is not a storable kernel"));
  auto start = std::chrono::steady_clock::now();
  RefineStats stats;
  tbb::task_arena arena(options.threads > 0 ? options.threads : tbb::task_arena::automatic);
  arena.execute([&] {
    stats.steps_before = StoredSteps(bvh, scene, rays);
    Refiner refiner(bvh, scene, rays, options);
    for (int p = 0; p < options.max_passes && !refiner.OutOfTime(); ++p) {
      uint64_t changed = refiner.Pass();
      ++stats.passes;
      stats.nodes_changed += changed;
      if (changed == 0) break;
    }
    stats.steps_after = StoredSteps(bvh, scene, rays);
  });
  if (options.cancel && options.cancel->load()) return absl::CancelledError("refinement cancelled");
  stats.ms = MsSince(start);
  return stats;
}

}  // namespace srdh

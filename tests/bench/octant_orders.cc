#include "octant_orders.h"

#include <tbb/parallel_for.h>
#include <tbb/parallel_invoke.h>
#include <tbb/parallel_reduce.h>

#include "core/bvh/intersect.h"
#include "core/bvh/kernel.h"
#include "core/bvh/traverse.h"

namespace srdh::bench {
namespace {

inline int Octant(const RayPrecomp& r) { return r.dir_neg[0] | (r.dir_neg[1] << 1) | (r.dir_neg[2] << 2); }

struct MaskKernel {
  const Node* base;
  const uint8_t* masks;
  bool LeftFirst(const Node& n, const RayPrecomp& r) const { return (masks[&n - base] >> Octant(r)) & 1; }
};

struct Result {
  uint32_t steps = 0;
  bool found = false;
};

Result Cost(const Bvh& bvh, const Scene& scene, const std::vector<uint8_t>& masks, uint32_t start, const RayPrecomp& r) {
  AnyHitLeaf leaf{bvh, scene, r.tmax};
  MaskKernel k{bvh.nodes.data(), masks.data()};
  StepCountVisit steps;
  Result out;
  out.found = TraverseFrom(FlatTree{bvh.nodes.data()}, start, r, k, leaf, steps);
  out.steps = steps.steps;
  return out;
}

class Refiner {
 public:
  Refiner(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, std::vector<uint8_t>& masks, int min_rays)
      : bvh_(bvh), scene_(scene), masks_(masks), min_rays_(min_rays) {
    for (const Ray& r : rays) pre_.emplace_back(r);
  }
  uint64_t Pass() {
    changed_ = 0;
    std::vector<uint32_t> all(pre_.size());
    for (uint32_t i = 0; i < all.size(); ++i) all[i] = i;
    Visit(0, std::move(all), 0);
    return changed_;
  }

 private:
  void Visit(uint32_t index, std::vector<uint32_t> rays, int depth) {
    const Node& node = bvh_.nodes[index];
    if (node.IsLeaf() || rays.empty()) return;
    std::vector<uint32_t> inside;
    for (uint32_t r : rays) {
      float t;
      if (IntersectBox(node, pre_[r], pre_[r].tmax, &t)) inside.push_back(r);
    }
    const uint32_t left = index + 1, right = node.offset;
    std::vector<Result> in_left(inside.size()), in_right(inside.size());
    auto measure = [&](size_t k) {
      in_left[k] = Cost(bvh_, scene_, masks_, left, pre_[inside[k]]);
      in_right[k] = Cost(bvh_, scene_, masks_, right, pre_[inside[k]]);
    };
    if (inside.size() >= 2048) tbb::parallel_for(size_t{0}, inside.size(), measure);
    else for (size_t k = 0; k < inside.size(); ++k) measure(k);
    // Per octant: the steps with the left child first and with the right first.
    uint64_t lf_cost[8] = {}, rf_cost[8] = {}, n[8] = {};
    for (size_t k = 0; k < inside.size(); ++k) {
      int o = Octant(pre_[inside[k]]);
      ++n[o];
      lf_cost[o] += in_left[k].steps + (in_left[k].found ? 0 : in_right[k].steps);
      rf_cost[o] += in_right[k].steps + (in_right[k].found ? 0 : in_left[k].steps);
    }
    uint8_t mask = masks_[index];
    for (int o = 0; o < 8; ++o) {
      if (n[o] < static_cast<uint64_t>(min_rays_)) continue;  // too few to tell
      bool lf = (mask >> o) & 1;
      if (lf && rf_cost[o] < lf_cost[o]) mask &= ~(1u << o);
      else if (!lf && lf_cost[o] < rf_cost[o]) mask |= 1u << o;
    }
    if (mask != masks_[index]) masks_[index] = mask, ++changed_;
    std::vector<uint32_t> to_left, to_right;
    for (size_t k = 0; k < inside.size(); ++k) {
      bool lf = (mask >> Octant(pre_[inside[k]])) & 1;
      bool first_found = lf ? in_left[k].found : in_right[k].found;
      (lf ? to_left : to_right).push_back(inside[k]);
      if (!first_found) (lf ? to_right : to_left).push_back(inside[k]);
    }
    size_t work = inside.size();
    std::vector<uint32_t>().swap(inside);
    if (work >= 2048 || depth < 10)
      tbb::parallel_invoke([&] { Visit(left, std::move(to_left), depth + 1); }, [&] { Visit(right, std::move(to_right), depth + 1); });
    else
      Visit(left, std::move(to_left), depth + 1), Visit(right, std::move(to_right), depth + 1);
  }

  const Bvh& bvh_;
  const Scene& scene_;
  std::vector<uint8_t>& masks_;  // each node written by the one task that visits it
  const int min_rays_;
  std::vector<RayPrecomp> pre_;
  std::atomic<uint64_t> changed_{0};
};

}  // namespace

std::vector<uint8_t> MasksOfStoredOrders(const Bvh& bvh) {
  std::vector<uint8_t> masks(bvh.nodes.size(), 0);
  for (size_t i = 0; i < bvh.nodes.size(); ++i) {
    const Node& n = bvh.nodes[i];
    if (n.IsLeaf()) continue;
    for (int o = 0; o < 8; ++o) {
      Ray probe{{0, 0, 0}, 0, {(o & 1) ? -1.0f : 1.0f, (o & 2) ? -1.0f : 1.0f, (o & 4) ? -1.0f : 1.0f}, 1};
      if (StoredLeftFirst(static_cast<Kernel>(n.order), n.axis, RayPrecomp(probe))) masks[i] |= uint8_t(1u << o);
    }
  }
  return masks;
}

void RefineOctantOrders(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, std::vector<uint8_t>& masks, int min_rays,
                        int passes) {
  Refiner r(bvh, scene, rays, masks, min_rays);
  for (int p = 0; p < passes; ++p)
    if (r.Pass() == 0) break;
}

double OctantStepsPerRay(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, const std::vector<uint8_t>& masks) {
  if (rays.empty()) return 0;
  uint64_t total = tbb::parallel_reduce(
      tbb::blocked_range<size_t>(0, rays.size()), uint64_t{0},
      [&](const tbb::blocked_range<size_t>& b, uint64_t acc) {
        for (size_t i = b.begin(); i < b.end(); ++i) acc += Cost(bvh, scene, masks, 0, RayPrecomp(rays[i])).steps;
        return acc;
      },
      [](uint64_t a, uint64_t b) { return a + b; });
  return double(total) / rays.size();
}

}  // namespace srdh::bench

#include "core/bvh/traverse.h"

namespace srdh {

std::string_view KernelName(Kernel k) {
  switch (k) {
    case Kernel::kLeftFirst: return "left";
    case Kernel::kRightFirst: return "right";
    case Kernel::kFrontToBack: return "front-to-back";
    case Kernel::kBackToFront: return "back-to-front";
    case Kernel::kRandom: return "random";
    case Kernel::kStored: return "stored";
  }
  return "?";
}

std::optional<Kernel> ParseKernel(std::string_view name) {
  for (Kernel k : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack,
                   Kernel::kBackToFront, Kernel::kRandom, Kernel::kStored})
    if (name == KernelName(k)) return k;
  if (name == "left-first") return Kernel::kLeftFirst;
  if (name == "right-first") return Kernel::kRightFirst;
  return std::nullopt;
}

Hit Intersect(const Bvh& bvh, const Scene& scene, const Ray& ray, TraversalCounters& counters) {
  RayPrecomp r(ray);
  ClosestHitLeaf leaf{bvh, scene, ray.tmax, Hit{}};
  FrontToBackKernel near_first;
  CountingVisit visit;
  Traverse(bvh, r, near_first, leaf, visit);
  counters += visit.c;
  return leaf.best;
}

}  // namespace srdh

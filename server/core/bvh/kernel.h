// Child-order policies for the any-hit traversal. Each answers one question per inner
// node: does this ray visit the left child first? The traversal is a template over them,
// so the choice costs no call and no branch on the kernel kind.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>

#include "core/bvh/intersect.h"
#include "core/bvh/node.h"
#include "core/util/hash.h"

namespace srdh {

struct LeftFirstKernel {
  bool LeftFirst(const Node&, const RayPrecomp&) { return true; }
};

struct RightFirstKernel {
  bool LeftFirst(const Node&, const RayPrecomp&) { return false; }
};

/// The left child has the smaller centre on the node's axis, so a ray going up that axis
/// meets it first.
struct FrontToBackKernel {
  bool LeftFirst(const Node& n, const RayPrecomp& r) { return r.dir_neg[n.axis] == 0; }
};

struct BackToFrontKernel {
  bool LeftFirst(const Node& n, const RayPrecomp& r) { return r.dir_neg[n.axis] != 0; }
};

/// kappa = 0.5: a fair coin per inner node, from a generator seeded by (seed, ray index),
/// so that results do not depend on threads or batch boundaries.
class RandomKernel {
 public:
  // (The "| 1"s keep the streams of the published results; the outer one keeps xorshift off 0.)
  RandomKernel(uint64_t seed, uint64_t ray_index) : state_(SplitMix64(seed ^ (SplitMix64(ray_index + 1) | 1)) | 1) {}
  bool LeftFirst(const Node&, const RayPrecomp&) {
    state_ ^= state_ << 13;
    state_ ^= state_ >> 7;
    state_ ^= state_ << 17;
    return (state_ >> 63) != 0;
  }

 private:
  uint64_t state_;
};

/// Each node's own `order` field (what the SRDH builder writes).
/// What a storable kernel (left, right, front-to-back, back-to-front) decides for a ray at a
/// node split on `axis`. Builders use it to route their rays as the traversal will.
inline bool StoredLeftFirst(Kernel k, int axis, const RayPrecomp& r) {
  switch (k) {
    case Kernel::kRightFirst: return false;
    case Kernel::kFrontToBack: return r.dir_neg[axis] == 0;
    case Kernel::kBackToFront: return r.dir_neg[axis] != 0;
    default: return true;
  }
}

struct StoredKernel {
  bool LeftFirst(const Node& n, const RayPrecomp& r) { return StoredLeftFirst(static_cast<Kernel>(n.order), n.axis, r); }
};

/// The command-line and wire names: left, right, front-to-back, back-to-front, random, stored.
std::string_view KernelName(Kernel k);
std::optional<Kernel> ParseKernel(std::string_view name);

}  // namespace srdh

// The SAH tree restricted to a subset of its triangles: the subtrees of the SRDH tree that no
// training ray reaches are built by the SAH, and the scene's SAH tree is already there.
// Restricting it keeps its nodes over those triangles (an inner node with one side left empty
// gives way to the other side; boxes are refit): one sort of the subset and one walk of the
// tree's nodes over it, where a fresh SAH build over the same triangles costs about as much as
// the whole SAH tree did.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <span>
#include <vector>

#include "core/bvh/bvh.h"
#include "core/bvh/flatten.h"
#include "core/geometry.h"

namespace srdh {

class SahSubsets {
 public:
  /// Null unless every one of `triangles` scene triangles is in exactly one leaf of `sah` (a
  /// tree built with spatial splits references some several times: it cannot be restricted).
  static std::unique_ptr<SahSubsets> Of(const Bvh& sah, size_t triangles);

  /// The depth of the SAH tree (the root at 1): a restriction is no deeper.
  int depth() const { return sah_->depth; }

  /// What Restrict calls: a new node (zeroed), and each node of the result once it is
  /// filled in (nodes merged away are not reported).
  struct Sink {
    std::function<BuildNode*()> new_node;
    std::function<void(BuildNode*)> inner_done;  ///< children and child boxes set, axis -1
    std::function<void(BuildNode*)> leaf_done;   ///< triangles and count set
  };

  /// The SAH's leaf rule, applied again to the restricted tree bottom-up: two leaves that
  /// hold `max_leaf_size` triangles or fewer together become one where testing them all
  /// costs no more than the split (c_b + the children's SAH costs by area), so that a
  /// subset spread over many of the tree's leaves is not left in fragments.
  struct LeafRule {
    int max_leaf_size = 8;
    float cost_box = 1, cost_triangle = 1;
  };

  /// The SAH tree restricted to `ids` (distinct scene triangles): `ids` is reordered in place
  /// into the restricted tree's leaf order, and its leaves point into it. `boxes[t]` is
  /// triangle t's box. `ids` must not be empty.
  BuildNode* Restrict(std::span<uint32_t> ids, const std::vector<Bounds3>& boxes, const LeafRule& rule, const Sink& sink) const;

 private:
  struct Context;
  BuildNode* Visit(const Context& c, uint32_t b, uint32_t lo, uint32_t hi, Bounds3* box, float* cost) const;

  const Bvh* sah_ = nullptr;
  std::vector<uint32_t> pos_;    ///< per scene triangle: its index in sah.triangles
  std::vector<uint32_t> first_;  ///< per SAH node: the first index in sah.triangles of its subtree
};

}  // namespace srdh

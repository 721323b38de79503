#include "core/bvh/flatten.h"

#include <cmath>

#include "absl/strings/str_cat.h"
#include "core/bvh/traverse.h"

namespace srdh {
namespace {

class Flattener {
 public:
  Flattener(Bvh& bvh, const Scene& scene) : bvh_(bvh), scene_(scene) {}

  absl::Status Emit(const BuildNode* n, const Bounds3& box, int depth) {
    if (depth > kMaxTreeDepth)
      return absl::ResourceExhaustedError(absl::StrCat("tree deeper than ", kMaxTreeDepth));
    bvh_.depth = std::max(bvh_.depth, depth);
    uint32_t index = static_cast<uint32_t>(bvh_.nodes.size());
    bvh_.nodes.emplace_back();
    Node node{};
    node.SetBox(box);
    if (n->count > 0) {
      if (n->count > 0xffff) return absl::InternalError("leaf with more than 65535 triangles");
      node.offset = static_cast<uint32_t>(bvh_.triangles.size());
      node.count = static_cast<uint16_t>(n->count);
      for (uint32_t i = 0; i < n->count; ++i)
        bvh_.triangles.push_back(MakeLeafTriangle(scene_, n->triangles[i]));
      bvh_.nodes[index] = node;
      return absl::OkStatus();
    }
    int axis = n->axis;
    Vec3 c0 = n->child_box[0].Center(), c1 = n->child_box[1].Center();
    if (axis < 0) {
      Vec3 d = Abs(c1 - c0);
      axis = d.x >= d.y && d.x >= d.z ? 0 : (d.y >= d.z ? 1 : 2);
    }
    // A builder that names the axis has ordered its children (left = lower side of the
    // split), and its stored kernel already refers to that order.
    bool swap = n->axis < 0 && c0[axis] > c1[axis];
    uint8_t order = n->order;
    bool keep_meaning = swap && !n->geometric_order;
    if (keep_meaning && order == static_cast<uint8_t>(Kernel::kLeftFirst)) order = static_cast<uint8_t>(Kernel::kRightFirst);
    else if (keep_meaning && order == static_cast<uint8_t>(Kernel::kRightFirst)) order = static_cast<uint8_t>(Kernel::kLeftFirst);
    int first = swap ? 1 : 0;
    node.axis = static_cast<uint8_t>(axis);
    node.order = order;
    if (absl::Status s = Emit(n->child[first], n->child_box[first], depth + 1); !s.ok()) return s;
    node.offset = static_cast<uint32_t>(bvh_.nodes.size());
    if (absl::Status s = Emit(n->child[1 - first], n->child_box[1 - first], depth + 1); !s.ok()) return s;
    bvh_.nodes[index] = node;
    return absl::OkStatus();
  }

 private:
  Bvh& bvh_;
  const Scene& scene_;
};

}  // namespace

absl::StatusOr<Bvh> FlattenBuildTree(const BuildNode* root, const Bounds3& root_box,
                                     const Scene& scene) {
  Bvh bvh;
  bvh.nodes.reserve(2 * scene.TriangleCount());
  bvh.triangles.reserve(scene.TriangleCount());
  Flattener f(bvh, scene);
  if (absl::Status s = f.Emit(root, root_box, 1); !s.ok()) return s;
  bvh.nodes.shrink_to_fit();
  return bvh;
}

}  // namespace srdh

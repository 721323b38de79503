#include "core/bvh/sah_builder.h"

#include <embree3/rtcore.h>
#include <embree3/rtcore_builder.h>

#include <algorithm>
#include <chrono>
#include <mutex>
#include <vector>

#include "absl/strings/str_cat.h"
#include "core/bvh/flatten.h"
#include "core/device/embree_device.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

// rtcBuildBVH callbacks (createNode, setNodeChildren, setNodeBounds, createLeaf). They run on Embree's threads and allocate from
// its thread-local allocator; the memory lives until rtcReleaseBVH.

void* CreateNode(RTCThreadLocalAllocator alloc, unsigned int, void*) {
  return new (rtcThreadLocalAlloc(alloc, sizeof(BuildNode), 16)) BuildNode();
}

void SetNodeChildren(void* node, void** children, unsigned int count, void*) {
  auto* n = static_cast<BuildNode*>(node);
  for (unsigned int i = 0; i < count && i < 2; ++i) n->child[i] = static_cast<BuildNode*>(children[i]);
}

void SetNodeBounds(void* node, const RTCBounds** bounds, unsigned int count, void*) {
  auto* n = static_cast<BuildNode*>(node);
  for (unsigned int i = 0; i < count && i < 2; ++i)
    n->child_box[i] = {{bounds[i]->lower_x, bounds[i]->lower_y, bounds[i]->lower_z},
                       {bounds[i]->upper_x, bounds[i]->upper_y, bounds[i]->upper_z}};
}

void* CreateLeaf(RTCThreadLocalAllocator alloc, const RTCBuildPrimitive* prims, size_t count, void*) {
  auto* leaf = new (rtcThreadLocalAlloc(alloc, sizeof(BuildNode), 16)) BuildNode();
  auto* ids = static_cast<uint32_t*>(rtcThreadLocalAlloc(alloc, count * sizeof(uint32_t), 4));
  for (size_t i = 0; i < count; ++i) ids[i] = prims[i].primID;
  leaf->triangles = ids;
  leaf->count = static_cast<uint32_t>(count);
  return leaf;
}

/// Splits a triangle's reference at an axis-aligned plane for the spatial-split builder:
/// clips the triangle's edges against the plane, then keeps each side within the
/// reference's current box.
void SplitTriangle(const RTCBuildPrimitive* prim, unsigned int dim, float pos, RTCBounds* left_out,
                   RTCBounds* right_out, void* user) {
  const auto* scene = static_cast<const Scene*>(user);
  Bounds3 left, right;
  Vec3 v[3];
  for (int c = 0; c < 3; ++c) v[c] = scene->Vertex(prim->primID, c);
  for (int c = 0; c < 3; ++c) {
    Vec3 a = v[c], b = v[(c + 1) % 3];
    float da = a[dim], db = b[dim];
    if (da <= pos) left.Extend(a);
    if (da >= pos) right.Extend(a);
    if ((da < pos && pos < db) || (db < pos && pos < da)) {
      float t = (pos - da) / (db - da);
      Vec3 p = a + (b - a) * t;
      p[dim] = pos;
      left.Extend(p);
      right.Extend(p);
    }
  }
  Bounds3 ref{{prim->lower_x, prim->lower_y, prim->lower_z}, {prim->upper_x, prim->upper_y, prim->upper_z}};
  auto clip = [&](Bounds3 b, RTCBounds* out) {
    b.min = Max(b.min, ref.min);
    b.max = Min(b.max, ref.max);
    if (b.Empty()) b = ref;  // numerically empty side: keep the whole reference
    *out = {b.min.x, b.min.y, b.min.z, 0, b.max.x, b.max.y, b.max.z, 0};
  };
  clip(left, left_out);
  clip(right, right_out);
  left_out->upper_x = dim == 0 ? std::min(left_out->upper_x, pos) : left_out->upper_x;
  left_out->upper_y = dim == 1 ? std::min(left_out->upper_y, pos) : left_out->upper_y;
  left_out->upper_z = dim == 2 ? std::min(left_out->upper_z, pos) : left_out->upper_z;
  right_out->lower_x = dim == 0 ? std::max(right_out->lower_x, pos) : right_out->lower_x;
  right_out->lower_y = dim == 1 ? std::max(right_out->lower_y, pos) : right_out->lower_y;
  right_out->lower_z = dim == 2 ? std::max(right_out->lower_z, pos) : right_out->lower_z;
}

}  // namespace

EmbreeSubtrees::~EmbreeSubtrees() {
  for (RTCBVH h : handles_) rtcReleaseBVH(h);
}

absl::StatusOr<BuildNode*> EmbreeSubtrees::Build(const Scene& scene, std::span<const uint32_t> ids,
                                                 const SahBuildOptions& options, int max_depth,
                                                 const std::vector<Bounds3>* boxes) {
  absl::StatusOr<RTCDevice> device = SharedEmbreeDevice();
  if (!device.ok()) return device.status();
  size_t n = ids.size();
  if (n == 0) return absl::InvalidArgumentError("cannot build a BVH over no triangles");
  ClearEmbreeError();
  std::vector<RTCBuildPrimitive> prims(options.spatial_splits ? 2 * n : n);
  for (size_t i = 0; i < n; ++i) {
    const Bounds3 b = boxes ? (*boxes)[ids[i]] : scene.TriangleBounds(ids[i]);
    prims[i] = {b.min.x, b.min.y, b.min.z, 0, b.max.x, b.max.y, b.max.z, ids[i]};
  }
  RTCBVH rtc_bvh = rtcNewBVH(*device);
  {
    std::lock_guard<std::mutex> lock(mu_);
    handles_.push_back(rtc_bvh);
  }
  RTCBuildArguments args = rtcDefaultBuildArguments();
  args.buildQuality = options.spatial_splits ? RTC_BUILD_QUALITY_HIGH : RTC_BUILD_QUALITY_MEDIUM;
  args.maxBranchingFactor = 2;
  args.maxDepth = static_cast<unsigned>(std::clamp(max_depth, 1, 64));
  args.sahBlockSize = 1;
  args.minLeafSize = 1;
  args.maxLeafSize = std::max(1, std::min(options.max_leaf_size, int{RTC_BUILD_MAX_PRIMITIVES_PER_LEAF}));
  args.traversalCost = options.traversal_cost;
  args.intersectionCost = options.intersection_cost;
  args.bvh = rtc_bvh;
  args.primitives = prims.data();
  args.primitiveCount = n;
  args.primitiveArrayCapacity = prims.size();
  args.createNode = CreateNode;
  args.setNodeChildren = SetNodeChildren;
  args.setNodeBounds = SetNodeBounds;
  args.createLeaf = CreateLeaf;
  args.splitPrimitive = options.spatial_splits ? SplitTriangle : nullptr;
  args.userPtr = const_cast<Scene*>(&scene);
  auto* root = static_cast<BuildNode*>(rtcBuildBVH(&args));
  if (!root) {
    absl::Status err = TakeEmbreeError("rtcBuildBVH");
    return err.ok() ? absl::InternalError("rtcBuildBVH returned no tree") : err;
  }
  return root;
}

absl::StatusOr<Bvh> BuildSahBvh(const Scene& scene, const SahBuildOptions& options, double* build_ms) {
  auto start = std::chrono::steady_clock::now();
  size_t n = scene.TriangleCount();
  if (n == 0) return absl::InvalidArgumentError("cannot build a BVH over no triangles");
  std::vector<uint32_t> ids(n);
  Bounds3 root_box;
  for (uint32_t i = 0; i < n; ++i) {
    ids[i] = i;
    root_box.Extend(scene.TriangleBounds(i));
  }
  EmbreeSubtrees trees;
  absl::StatusOr<BuildNode*> root = trees.Build(scene, ids, options, 64);
  if (!root.ok()) return root.status();
  absl::StatusOr<Bvh> bvh = FlattenBuildTree(*root, root_box, scene);
  if (build_ms)
    *build_ms = MsSince(start);
  return bvh;
}

}  // namespace srdh

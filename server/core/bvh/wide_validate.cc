// ValidateWide (core/bvh/wide.h): the structural checks of a wide tree against its binary source.
#include <vector>

#include "absl/strings/str_cat.h"
#include "core/bvh/wide.h"

namespace srdh {

template <int W>
absl::Status ValidateWide(const WideBvh<W>& wide, const Bvh& source, const Scene& scene, bool allow_duplicates) {
  std::vector<uint32_t> seen(scene.TriangleCount(), 0);
  uint64_t lanes = 0;
  for (size_t i = 0; i < wide.nodes.size(); ++i) {
    const WideNode<W>& n = wide.nodes[i];
    if (n.count < 1 || n.count > W) return absl::InternalError(absl::StrCat("wide node ", i, ": ", int(n.count), " children"));
    for (uint32_t oct = 0; oct < 8; ++oct) {  // each octant's order a permutation of the children
      const uint32_t word = WideOrder<W>::Read(n.orders, oct);
      uint32_t used = 0;
      for (int k = 0; k < W; ++k) used |= 1u << WideOrder<W>::Slot(word, k);
      if (used != (1u << W) - 1) return absl::InternalError(absl::StrCat("wide node ", i, ": octant ", oct, "'s order is no permutation"));
    }
    for (int s = 0; s < W; ++s) {
      uint32_t ref = n.child[s];
      if (s >= n.count) {
        if (ref != kWideEmpty || n.bounds[0][s] <= n.bounds[3][s])
          return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": unused slot not empty"));
        continue;
      }
      Bounds3 box{{n.bounds[0][s], n.bounds[1][s], n.bounds[2][s]}, {n.bounds[3][s], n.bounds[4][s], n.bounds[5][s]}};
      if (IsWideLeaf(ref)) {
        uint32_t first = LeafFirstPack(ref), packs = LeafPackCount(ref);
        if (packs == 0 || uint64_t{first} + packs > wide.packs.size())
          return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": leaf packs out of range"));
        for (uint32_t p = first; p < first + packs; ++p)
          for (int lane = 0; lane < 4; ++lane) {
            uint32_t id = wide.packs[p].id[lane];
            if (id == kWideEmpty) continue;
            uint32_t tri = id & ~LeafTriangle::kAlphaBit;
            if (tri >= seen.size()) return absl::InternalError(absl::StrCat("pack ", p, ": triangle ", tri, " out of range"));
            ++seen[tri];
            ++lanes;
            for (int c = 0; c < 3; ++c) {
              Vec3 v = scene.Vertex(tri, c);
              Bounds3 grown = box;
              grown.Extend(v);
              if (!(grown.min.x == box.min.x && grown.min.y == box.min.y && grown.min.z == box.min.z &&
                    grown.max.x == box.max.x && grown.max.y == box.max.y && grown.max.z == box.max.z) && !allow_duplicates)
                return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": triangle ", tri, " outside its leaf box"));
            }
          }
      } else {
        if (ref >= wide.nodes.size() || ref <= i)
          return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": child ", ref, " out of range"));
        const WideNode<W>& c = wide.nodes[ref];
        if (c.count < 1 || c.count > W) return absl::InternalError(absl::StrCat("wide node ", ref, ": ", int(c.count), " children"));
        for (int cs = 0; cs < c.count; ++cs) {
          Bounds3 inner{{c.bounds[0][cs], c.bounds[1][cs], c.bounds[2][cs]}, {c.bounds[3][cs], c.bounds[4][cs], c.bounds[5][cs]}};
          if (!box.Contains(inner))
            return absl::InternalError(absl::StrCat("wide node ", ref, " slot ", cs, ": box outside its parent's box"));
        }
      }
    }
  }
  if (lanes != source.triangles.size())
    return absl::InternalError(absl::StrCat(lanes, " triangles in packs, the binary tree has ", source.triangles.size()));
  for (size_t t = 0; t < seen.size(); ++t) {
    if (seen[t] == 0) return absl::InternalError(absl::StrCat("triangle ", t, " is in no leaf"));
    if (seen[t] > 1 && !allow_duplicates) return absl::InternalError(absl::StrCat("triangle ", t, " is in ", seen[t], " leaves"));
  }
  return absl::OkStatus();
}

template absl::Status ValidateWide<4>(const WideBvh<4>&, const Bvh&, const Scene&, bool);
template absl::Status ValidateWide<8>(const WideBvh<8>&, const Bvh&, const Scene&, bool);

}  // namespace srdh

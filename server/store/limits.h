// Server limits (flags of srdh-server). Each refusal names the limit it hit.
#pragma once

#include <cstdint>

namespace srdh::service {

struct ServerLimits {
  uint64_t max_message_bytes = 64ull << 20;   ///< gRPC receive limit (gRPC's default is 4 MiB)
  uint64_t max_rays_per_batch = 1u << 20;     ///< rays in one Occluded/Intersect batch
  uint64_t max_scene_bytes = 1ull << 30;      ///< sum of an upload's file sizes
  uint64_t max_triangles = 50'000'000;        ///< per scene
  uint64_t max_node_instances = 1'000'000;    ///< glTF node instances one scene expands to
  /// Triangles a scene may expand to per byte of its upload (instancing lets a few KiB name
  /// millions), at least kMinTriangleAllowance; 0: only max_triangles bounds it.
  uint64_t max_triangles_per_byte = 64;
  static constexpr uint64_t kMinTriangleAllowance = 1u << 20;
  /// The triangles an upload of `bytes` may expand to, and the flag that says so.
  uint64_t TriangleAllowance(uint64_t bytes) const {
    if (max_triangles_per_byte == 0) return max_triangles;
    uint64_t by_size = bytes > max_triangles / max_triangles_per_byte ? max_triangles : bytes * max_triangles_per_byte;
    if (by_size < kMinTriangleAllowance) by_size = kMinTriangleAllowance;
    return by_size < max_triangles ? by_size : max_triangles;
  }
  uint64_t max_scenes = 256;
  uint64_t memory_budget_bytes = 16ull << 30; ///< scenes + trees held in memory
  uint64_t ray_set_cap = 65536;               ///< representative rays kept per scene
  uint64_t max_texture_texels = 1ull << 24;   ///< one alpha mask's width x height
};

}  // namespace srdh::service

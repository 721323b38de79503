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
  uint64_t max_scenes = 256;
  uint64_t memory_budget_bytes = 16ull << 30; ///< scenes + trees held in memory
  uint64_t ray_set_cap = 65536;               ///< representative rays kept per scene
  uint64_t max_texture_texels = 1ull << 24;   ///< one alpha mask's width x height
};

}  // namespace srdh::service

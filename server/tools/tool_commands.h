// The srdh-tool subcommands, separate from argument parsing.
#pragma once

#include <cstdint>
#include <string>

#include "absl/status/status.h"
#include "core/bvh/wide.h"

namespace srdh::tool {

struct CommonOptions {
  bool spatial_splits = false;
  int threads = 0;
  bool quiet = false;
};

struct InfoOptions {
  std::string scene;
  bool json = false;
};

struct RaysOptions {
  std::string scene, view, out;
  int resolution = 64;
  uint64_t seed = 1;
};

struct TraceCmdOptions {
  std::string scene, rays, out, stats_json;
  std::string tree = "sah";
  std::string kernel = "front-to-back";
  /// binary, wide4, wide8, wide4-stream, wide8-stream, stream (the CPU's wide width, as a
  /// stream); default: the fastest wide width for the CPU, one ray at a time
  std::string layout = "default";
  StreamParams stream;              ///< the stream layouts' walk (--stream-*)
  bool stream_set = false;          ///< a --stream-* option was given
  std::string precision = "fast";  ///< fast (Moller-Trumbore) or robust (watertight)
  std::string alpha = "exact";     ///< exact (masks honoured) or opaque (alpha-tested triangles solid)
  std::string embree_variant = "1";
  bool embree_robust = false;
  uint64_t seed = 1;
  // --tree srdh
  std::string train;
  int srdh_bins = 32;
  std::string srdh_kernels = "left-right";
  std::string srdh_miss = "exact";
  int srdh_min_rays = 12;
  float srdh_prior_rays = 16;
  bool srdh_refine = true;
  bool srdh_occluders = false;
  std::string srdh_silent = "fresh";
  int srdh_rotate_passes = 4;
  std::string srdh_subtree = "count";
  std::string all_hits = "embree";
  /// How --tree srdh's wide layouts are made from its binary tree, as the server's
  /// --wide-collapse: rays (for the training rays) or greedy (by box area).
  std::string wide_collapse = "rays";
};

absl::Status RunInfo(const CommonOptions& common, const InfoOptions& o);
absl::Status RunRays(const CommonOptions& common, const RaysOptions& o);
absl::Status RunTrace(const CommonOptions& common, const TraceCmdOptions& o);

}  // namespace srdh::tool

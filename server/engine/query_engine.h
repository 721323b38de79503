// The query engine and the one registry of tree kinds. The engine knows no proto: it takes
// a snapshot, rays and options, and returns answers and counters; the gRPC handlers convert
// and check. Every tree kind is one entry in TreeKinds(): its name, the tree and layout it
// serves, whether its steps are counted, its counters, its memory and its occlusion path.
// Stats, Prometheus labels, TREE_AUTO's timing and the handlers all read that table.
#pragma once

#include <cstdint>
#include <functional>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/kernel.h"
#include "core/ray.h"
#include "core/trace/trace.h"
#include "engine/snapshot.h"
#include "engine/stats.h"
#include "engine/tree_id.h"

namespace srdh::service {

/// How a kind lays out its nodes: the counted binary tree, the wide tree (wide8 or wide4 by
/// the CPU) one ray at a time, the same wide tree walked as octant ray streams, or Embree's own.
/// (Declared ahead in scene_store.h, which keeps TREE_AUTO's choice.)
enum class KindLayout : uint8_t { kBinary, kWide, kStream, kEmbree };

/// What a kind's occlusion path needs besides the rays.
struct KindQuery {
  Kernel kernel = Kernel::kFrontToBack;  ///< binary SAH only
  uint64_t seed = 1;                     ///< Kernel::kRandom
  int threads = 1;
  Precision precision = Precision::kFast;  ///< our trees; the server's Embree scene is always robust
  AlphaMode alpha = AlphaMode::kExact;
  bool count_wide = false;                 ///< wide and stream layouts: the counted kernel (StatsMode::kExact)
};

struct TreeKind {
  const char* name;  ///< "srdh-wide", "srdh-stream", "srdh", "sah-wide", "sah-stream", "sah", "embree"
  TreeId tree;
  KindLayout layout;
  bool counted;      ///< exact traversal steps (the paper's measure) come with the answers
  bool (*available)(const SceneSnapshot&);
  uint64_t (*memory)(const SceneSnapshot&);
  TraceStats (*occluded)(const SceneSnapshot&, std::span<const Ray>, const KindQuery&, uint8_t* occluded, uint32_t* steps);
  std::string (*layout_name)(const SceneSnapshot&);  ///< "binary", "wide8", "wide4", "wide8-stream", "wide4-stream", ""
  /// The precision this kind answers in whatever a query asks (Embree's scene is built
  /// robust); nullopt: the query's.
  std::optional<Precision> fixed_precision = std::nullopt;
};

/// Every kind, fastest paths first.
const std::vector<TreeKind>& TreeKinds();
/// The trees the kinds serve, each once, in the registry's order.
std::vector<std::string> TreeNames();
/// The kind serving `tree` in `layout`, or null.
const TreeKind* FindKind(TreeId tree, KindLayout layout);

/// What a query adds to the statistics (srdh.v1.StatsMode).
enum class StatsMode : uint8_t { kSampled = 1, kExact = 2, kOff = 3 };
const char* StatsModeName(StatsMode m);

struct QueryOptions {
  std::string scene_id;                  ///< for messages only
  TreeId tree = TreeId::kAuto;
  /// nullopt: wide, unless steps are wanted or the SAH order asked for is not the wide tree's;
  /// with TreeId::kAuto, the layout of the kind ChooseAutoTree measured fastest.
  std::optional<KindLayout> layout;
  std::optional<Kernel> kernel;          ///< SAH child order; nullopt: the scene's best measured
  bool want_steps = false;
  Precision precision = Precision::kFast;
  AlphaMode alpha = AlphaMode::kExact;
  StatsMode stats = StatsMode::kSampled;
  uint64_t seed = 1;
  int threads = 1;
  size_t chunk_rays = 65536;             ///< cancellation is checked between chunks
  std::function<bool()> cancelled;       ///< true: stop with CANCELLED
  bool record_stats = true;              ///< false: the caller records the batch itself (RecordCall)
};

struct QueryResult {
  std::vector<uint8_t> occluded;  ///< one byte per ray
  std::vector<uint32_t> steps;    ///< per ray, when asked
  TraceStats stats;
  const TreeKind* kind = nullptr;
  Precision precision = Precision::kFast;  ///< what the answers were computed in (the kind's, else the query's)
};

/// Answers `rays` (validated) on `snap`, and records the batch in the snapshot's stats
/// (latency from `started`). Errors: FAILED_PRECONDITION without an SRDH tree,
/// INVALID_ARGUMENT for options that do not fit together, CANCELLED between chunks.
absl::StatusOr<QueryResult> AnswerOccluded(const SceneSnapshot& snap, std::span<const Ray> rays, const QueryOptions& o,
                                           std::chrono::steady_clock::time_point started);

/// One batch of `stats` on `kind` added to the snapshot's statistics (latency from `started`),
/// as `o.stats` asks (nothing when off; wide node visits when exact).
void RecordCall(const SceneSnapshot& snap, const TreeKind& kind, const TraceStats& stats, const QueryOptions& o,
                std::chrono::steady_clock::time_point started);

/// Times every fast kind the snapshot has on an even sample of `rays` (one thread, best of
/// 5) and sets auto_tree, auto_layout, auto_reason and timings to the fastest.
void ChooseAutoTree(SceneSnapshot& snap, std::span<const Ray> rays);

/// The kind TREE_AUTO answers on when a query names no layout and wants no steps.
const TreeKind* AutoKind(const SceneSnapshot& snap);

/// Bytes the snapshot's trees hold, by the registry (Embree's own tree estimated at the
/// binary SAH tree's size).
uint64_t TreeBytes(const SceneSnapshot& snap);

}  // namespace srdh::service

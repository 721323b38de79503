// One call's rays answered in blocks, each on one thread from its copy to its answers: the
// block's rays gathered from the caller's memory, checked, moved into the scene's frame, traced
// and the answers scattered back, so that a block's copies stay in that thread's cache and every
// step runs in parallel. The server's large batches and the embedded library's calls both
// answer this way.
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "core/ray.h"
#include "engine/query_engine.h"
#include "engine/snapshot.h"

namespace srdh {

/// Runs body(i) for every i in [0, tasks) on the threads it has, and returns once each has run.
/// A renderer hands its own pool (srdh.mitsuba hands Dr.Jit's), so that a call's blocks run on
/// threads that are awake already instead of beside them.
using ParallelFor = std::function<void(size_t tasks, const std::function<void(size_t)>& body)>;

}  // namespace srdh

namespace srdh::service {

/// Rays per block for a call of `rays` on `threads` threads: an even share, within 4,096 (a
/// block's fixed cost stays small) and 16,384 (full octant buckets for the stream kernel, and
/// the copies in cache), a multiple of 64.
size_t BlockRays(size_t rays, int threads);

/// The rays of [begin, end) that a block traces, as world rays into `rays` (the thread's own
/// buffer), and each one's index in the call into `index_of`.
using GatherBlock = std::function<void(size_t begin, size_t end, std::vector<Ray>& rays, std::vector<uint32_t>& index_of)>;

struct BlockedCall {
  QueryOptions options;        ///< threads: blocks at once (1: every block on the caller's thread)
  bool checked = false;        ///< the gather kept only rays that pass the checks (RayPassesChecks)
  double sample_fraction = 0;  ///< of each block's traced rays (SampleRays), into `sampled`
  ParallelFor parallel_for;    ///< where blocks run when threads > 1; empty: a TBB arena of `threads`
};

struct BlockedResult {
  const TreeKind* kind = nullptr;
  Precision precision = Precision::kFast;
  TraceStats stats;           ///< summed over the blocks (rays: those traced)
  std::vector<Ray> sampled;   ///< in the scene's frame; misses from beyond float's range left out
};

/// Answers `n` rays in blocks (BlockRays): occluded_out (n bytes) and steps_out (n, when
/// options.want_steps) written at each traced ray's index, 0 at the others. A block refused
/// (a bad ray, INVALID_ARGUMENT "rays: ray I: ..." with I its index in the call; a ray the frame
/// refuses; options that do not fit together; CANCELLED once options.cancelled says so) refuses
/// the call: every answer zeroed, the first refused block's status returned. The checks and the
/// frame's move run with denormals honoured, whatever the thread's floating-point mode. The call
/// is recorded once in the snapshot's statistics (latency from `started`), unless stats are off.
absl::StatusOr<BlockedResult> AnswerOccludedInBlocks(const SceneSnapshot& snap, size_t n, const BlockedCall& call, const GatherBlock& gather,
                                                     uint8_t* occluded_out, uint32_t* steps_out, std::chrono::steady_clock::time_point started);

/// `s` (whose message begins "ray I: ", I an index into a gathered block) with I replaced by
/// the call's index `index_of[I]`, and "rays: " before it.
absl::Status RenamedToCall(const absl::Status& s, std::span<const uint32_t> index_of);

}  // namespace srdh::service

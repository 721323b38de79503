#include "engine/blocks.h"

#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cstring>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/device/embree_device.h"
#include "core/rays/ray_io.h"
#include "core/scene/frame.h"
#include "engine/intersect.h"
#include "engine/traffic.h"

namespace srdh::service {
namespace {

constexpr size_t kMaxBlockRays = 16384, kMinBlockRays = 4096;

/// One block's outcome, kept apart until every block is done.
struct Block {
  absl::Status status;
  const TreeKind* kind = nullptr;
  Precision precision = Precision::kFast;
  TraceStats stats;
  std::vector<Ray> sampled;
};

void RunBlocks(size_t blocks, const BlockedCall& call, const std::function<void(size_t)>& body) {
  const int threads = call.options.threads;
  if (blocks == 1 || threads == 1) {
    for (size_t i = 0; i < blocks; ++i) body(i);
  } else if (call.parallel_for) {
    call.parallel_for(blocks, body);
  } else {
    tbb::task_arena arena(threads > 0 ? threads : tbb::task_arena::automatic);
    arena.execute([&] { tbb::parallel_for(size_t{0}, blocks, [&](size_t i) { body(i); }); });
  }
}

/// `rays` (gathered, `index_of` their indices in the call) checked, moved into the scene's frame,
/// traced, and the answers written at their indices.
/// `o`: the call's options for one block (BlockOptions).
void AnswerBlock(const SceneSnapshot& snap, const BlockedCall& call, const QueryOptions& o, std::vector<Ray>& rays,
                 std::span<const uint32_t> index_of, uint8_t* occluded_out, uint32_t* steps_out, Block& block) {
  if (call.options.cancelled && call.options.cancelled()) {
    block.status = absl::CancelledError("the call was cancelled or its deadline passed");
    return;
  }
  if (!call.checked)
    if (absl::Status s = ValidateRays(rays); !s.ok()) {
      block.status = RenamedToCall(s, index_of);
      return;
    }
  SceneFrame::Moves moves;  // a miss from beyond float's range is not sampled
  if (absl::Status f = snap.scene->frame.ToLocal(rays, &moves); !f.ok()) {
    block.status = RenamedToCall(f, index_of);
    return;
  }
  absl::StatusOr<QueryResult> r = AnswerOccluded(snap, rays, o, std::chrono::steady_clock::now());
  if (!r.ok()) {
    block.status = r.status();
    return;
  }
  // Through local pointers: a byte store may alias anything, so a loop over the vectors would
  // reload their bounds (and the thread's buffers' address) on every ray.
  const size_t m = rays.size();
  const uint32_t* at = index_of.data();
  const uint8_t* occ = r->occluded.data();
  for (size_t j = 0; j < m; ++j) occluded_out[at[j]] = occ[j];
  if (steps_out) {
    const uint32_t* steps = r->steps.data();
    for (size_t j = 0; j < m; ++j) steps_out[at[j]] = steps[j];
  }
  block.kind = r->kind;
  block.precision = r->precision;
  block.stats = r->stats;
  if (call.sample_fraction > 0) {
    DropRays(moves.misses, &rays);
    block.sampled = SampleRays(rays, call.sample_fraction);
  }
}

/// The call's options as each block answers with them: one thread (the blocks run in parallel),
/// not recorded (the call is, once, after its blocks), cancellation checked by the runner.
QueryOptions BlockOptions(const QueryOptions& call) {
  QueryOptions o = call;
  o.threads = 1;
  o.record_stats = false;
  o.cancelled = nullptr;
  return o;
}

}  // namespace

size_t BlockRays(size_t rays, int threads) {
  const size_t t = static_cast<size_t>(std::max(1, threads));
  const size_t even = (rays + t - 1) / t;
  return (std::clamp(even, kMinBlockRays, kMaxBlockRays) + 63) / 64 * 64;
}

absl::Status RenamedToCall(const absl::Status& s, std::span<const uint32_t> index_of) {
  absl::string_view msg = s.message();
  size_t i = 0, digits = 0;
  if (absl::StartsWith(msg, "ray ")) {
    while (4 + digits < msg.size() && msg[4 + digits] >= '0' && msg[4 + digits] <= '9') i = i * 10 + (msg[4 + digits++] - '0');
    if (digits && i < index_of.size()) return absl::Status(s.code(), absl::StrCat("rays: ray ", index_of[i], msg.substr(4 + digits)));
  }
  return absl::Status(s.code(), absl::StrCat("rays: ", msg));
}

absl::StatusOr<BlockedResult> AnswerOccludedInBlocks(const SceneSnapshot& snap, size_t n, const BlockedCall& call, const GatherBlock& gather,
                                                     uint8_t* occluded_out, uint32_t* steps_out, std::chrono::steady_clock::time_point started) {
  const size_t per = BlockRays(n, call.options.threads), blocks = (n + per - 1) / per;
  std::vector<Block> outcome(blocks);
  const QueryOptions block_options = BlockOptions(call.options);
  RunBlocks(blocks, call, [&](size_t i) {
    DenormalsScope ieee;  // the checks as on any thread; the trace sets its own flush-to-zero
    // Each thread's copies, kept between calls: a block never starts on fresh pages.
    thread_local std::vector<Ray> rays;
    thread_local std::vector<uint32_t> index_of;
    const size_t b = i * per, e = std::min(n, b + per);
    std::memset(occluded_out + b, 0, e - b);
    if (steps_out) std::fill(steps_out + b, steps_out + e, 0u);
    gather(b, e, rays, index_of);
    if (!rays.empty()) AnswerBlock(snap, call, block_options, rays, index_of, occluded_out, steps_out, outcome[i]);
  });
  BlockedResult out;
  for (Block& k : outcome) {
    if (!k.status.ok()) {
      std::memset(occluded_out, 0, n);  // a refused call answers nothing
      if (steps_out) std::fill(steps_out, steps_out + n, 0u);
      return k.status;
    }
    if (!out.kind && k.kind) out.kind = k.kind, out.precision = k.precision;
    out.stats.rays += k.stats.rays;
    out.stats.occluded += k.stats.occluded;
    out.stats.counters += k.stats.counters;
    out.stats.seconds += k.stats.seconds;
    out.stats.wide_nodes += k.stats.wide_nodes;
    out.sampled.insert(out.sampled.end(), k.sampled.begin(), k.sampled.end());
  }
  if (out.kind) RecordCall(snap, *out.kind, out.stats, call.options, started);
  return out;
}

}  // namespace srdh::service

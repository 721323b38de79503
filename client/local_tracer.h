// The engine in the renderer's own process ("embedded" mode): a library a renderer links
// instead of talking to srdh-server. It holds one scene's snapshot (the SAH tree, Embree's
// scene, and after learning an SRDH tree), answers occlusion in blocks on the caller's threads
// (AnswerOccludedInBlocks, engine/blocks.h: a TBB arena the tracer keeps, or the renderer's own
// pool), exactly as the server answers it (the same scene frame, the same ray checks, the same
// trees), and learns without being told: each call samples a share of its
// rays into a bounded reservoir, and a background thread builds the next snapshot from it
// (BuildNextSnapshot, engine/next_snapshot.h) and swaps it in. No gRPC is linked.
//
// The learning policy (docs/clients.md, "The embedded library"):
//  - each call samples about `sample_share` of its rays (SampleRays) into a reservoir of at
//    most `max_sampled_rays` (Vitter's algorithm R once full: a uniform sample of all sampled rays);
//  - before any rebuild, once the reservoir holds 1,024 rays (or `min_rebuild_rays`, when
//    fewer), the first snapshot's kinds (Embree, the SAH tree wide and streamed) are timed on
//    them (ChooseAutoTree) and auto answers on the fastest, the version unchanged;
//  - the first rebuild starts once the reservoir holds `min_rebuild_rays`;
//  - a later one once as many rays have entered the reservoir since the last build as that
//    build trained on (the reservoir doubled; at least `min_rebuild_rays`), or once the live
//    rays' step reduction on the SRDH tree has fallen more than `rebuild_drift` below what it
//    was at first (the camera moved; ObservedSteps, the drift rule of the server's learning
//    policy, engine/learning.h), observed on at most 512 of each call's sampled rays, traced
//    counted by the background thread rather than the caller's;
//  - one build at a time; queries never wait for it: each holds the snapshot it started on.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/bvh/node.h"
#include "core/ray.h"
#include "core/scene/scene.h"
#include "engine/blocks.h"
#include "engine/learning.h"
#include "engine/query_engine.h"
#include "engine/snapshot.h"
#include "engine/tree_id.h"

namespace srdh {

struct LocalTracerOptions {
  int threads = 1;                     ///< threads per query (the caller's own thread is one of them)
  ParallelFor parallel_for;            ///< where a call's blocks run when threads > 1; empty: a TBB arena of `threads`
  Precision precision = Precision::kFast;  ///< our trees' triangle test (Embree's scene is always robust)
  AlphaMode alpha = AlphaMode::kExact;
  bool learn = true;                   ///< false: no sampling, no rebuild unless Rebuild() is called
  double sample_share = 1.0 / 32;      ///< of each call's rays, into the reservoir
  uint64_t max_sampled_rays = 65536;   ///< the reservoir's bound
  uint64_t min_rebuild_rays = 4096;    ///< the first rebuild, and the least growth for a later one
  double rebuild_drift = 0.10;         ///< 0: drift never rebuilds
  int build_threads = 0;               ///< the background build's; 0: all cores
  int rotate_passes = 4;               ///< NextSnapshotOptions (engine/next_snapshot.h)
  bool refine = true;
  bool restrict_silent = false;
  bool wide_for_rays = true;
};

/// What answered one call.
struct LocalAnswerInfo {
  std::string tree;    ///< embree, sah or srdh
  std::string kind;    ///< the registry's kind, e.g. srdh-wide, sah (binary, counted)
  uint64_t version = 0;
  uint64_t traversal_steps = 0;  ///< with steps_out: their sum
};

/// One call's choices.
struct LocalQuery {
  service::TreeId tree = service::TreeId::kAuto;  ///< kAuto: Embree until learning timed the trees, then the fastest
  std::optional<Precision> precision;             ///< nullopt: the tracer's
  std::optional<AlphaMode> alpha;                 ///< nullopt: the tracer's
  int threads = 0;                                ///< 0: the tracer's
  bool sample = true;                             ///< false: this call teaches nothing
  /// true: a ray that fails the checks (ValidateRays) answers 0, untraced, as an inactive one
  /// does, instead of refusing the call.
  bool skip_invalid = false;
  /// Non-null: each ray's exact traversal steps (the binary counted traversal of our trees;
  /// kAuto counts on the SRDH tree when there is one, else the SAH tree), one per ray.
  uint32_t* steps_out = nullptr;
  LocalAnswerInfo* info = nullptr;  ///< non-null: filled in
};

/// Rays as columns (structure of arrays), all of one length.
struct RayColumns {
  std::span<const float> org_x, org_y, org_z, dir_x, dir_y, dir_z;
  std::span<const float> tmin;      ///< empty: 0 for every ray
  std::span<const float> tmax;
  std::span<const uint8_t> active;  ///< empty: every ray; else 0 marks a ray answered 0, not traced
};

struct LocalTracerStats {
  uint64_t version = 0;       ///< 1, then one more per rebuild swapped in
  std::string tree;           ///< what kAuto answers on: embree, sah or srdh
  std::string kind;           ///< the registry's kind (engine/query_engine.h), e.g. srdh-wide
  std::string layout;         ///< wide8, wide4, binary, ... ("" for Embree)
  std::string auto_reason;
  uint64_t rays_answered = 0, rays_sampled = 0;
  uint64_t reservoir_rays = 0, fresh_rays = 0;  ///< held, and entered since the last build began
  uint64_t rebuilds_done = 0, rebuilds_failed = 0;
  std::string last_error;     ///< of the last failed rebuild
  double last_build_ms = 0, last_all_hits_ms = 0, last_predicted_step_reduction = 0;
  bool rebuilding = false;    ///< asked or running
  uint64_t bytes_held = 0;    ///< scene and trees (SnapshotBytes) and the reservoir
};

/// `scene` made what the engine answers on, as LocalTracer::Create and the server do with an
/// upload: validated (INVALID_ARGUMENT naming the fault), shading data dropped, moved into its
/// frame (core/scene/frame.h).
absl::Status PrepareLocalScene(Scene& scene);

class LocalTracer {
 public:
  /// Where an attached tracer's sampled rays go (in the scene's frame, misses from beyond
  /// float's range dropped), instead of its reservoir.
  using SampleSink = std::function<void(std::span<const Ray>)>;

  /// A scene of `positions` (x, y, z per vertex) and `indices` (3 per triangle), opaque.
  /// INVALID_ARGUMENT naming what is wrong: a length not a multiple of 3, an index out of
  /// range, a NaN or infinite position, no triangle; or an option out of range.
  static absl::StatusOr<std::unique_ptr<LocalTracer>> Create(std::span<const float> positions, std::span<const uint32_t> indices,
                                                             const LocalTracerOptions& options = {});
  /// A scene as the loaders give it (alpha masks kept; shading data dropped).
  static absl::StatusOr<std::unique_ptr<LocalTracer>> Create(Scene scene, const LocalTracerOptions& options = {});
  /// Attached mode (client/attached_tracer.h): a tracer answering on `first` and on each
  /// snapshot Swap() hands it, which never rebuilds: each call's sample (with `learn`) and
  /// SubmitRays' rays go to `sink`, and Rebuild() is FAILED_PRECONDITION.
  static absl::StatusOr<std::unique_ptr<LocalTracer>> CreateOver(std::shared_ptr<const service::SceneSnapshot> first,
                                                                 const LocalTracerOptions& options, SampleSink sink);
  /// Attached mode: answers on `next` from the next call on (calls running keep theirs).
  /// FAILED_PRECONDITION when its version is not above the one answering, or its scene is
  /// not this tracer's.
  absl::Status Swap(std::shared_ptr<const service::SceneSnapshot> next);
  bool attached() const { return static_cast<bool>(sink_); }
  /// Cancels a running build and joins its thread.
  ~LocalTracer();
  LocalTracer(const LocalTracer&) = delete;
  LocalTracer& operator=(const LocalTracer&) = delete;

  /// One byte per ray into `occluded_out` (1: occluded). Rays checked as the server checks
  /// them (INVALID_ARGUMENT naming the ray's index). Safe from many threads at once.
  absl::Status Occluded(std::span<const Ray> rays, uint8_t* occluded_out, const LocalQuery& q = {});
  absl::Status Occluded(const RayColumns& rays, uint8_t* occluded_out, const LocalQuery& q = {});
  /// Closest hits (t in the ray's own terms; a miss: t = +inf, triangle Hit::kNone), on the
  /// wide SAH tree as the server's Intersect. Teaches nothing.
  absl::Status Intersect(std::span<const Ray> rays, Hit* hits_out, int threads = 0);

  /// Adds `rays` to the reservoir whole (SubmitRays' role: a pre-render's shadow rays), and
  /// starts a rebuild when the policy says so (with `learn`).
  absl::Status SubmitRays(std::span<const Ray> rays);
  /// Starts a rebuild from the reservoir now (or after the one running). FAILED_PRECONDITION
  /// with fewer than 16 rays held.
  absl::Status Rebuild();
  /// Waits until no rebuild is asked or running; false when `timeout` passed first.
  bool WaitForRebuild(std::chrono::milliseconds timeout);

  LocalTracerStats Stats() const;
  /// The snapshot answering now (held as long as the caller keeps it).
  std::shared_ptr<const service::SceneSnapshot> Snapshot() const;

 private:
  explicit LocalTracer(const LocalTracerOptions& options);
  /// One call of `n` rays that `gather` reads block by block (AnswerOccludedInBlocks, on this
  /// tracer's threads or pool), then what it sampled learned from (a refused call answers
  /// nothing and teaches nothing).
  absl::Status Answer(size_t n, const LocalQuery& q, const service::GatherBlock& gather, uint8_t* occluded_out);
  void Learn(const std::shared_ptr<const service::SceneSnapshot>& snap, std::span<const Ray> sample);
  void QueueObservation(const std::shared_ptr<const service::SceneSnapshot>& snap, std::span<const Ray> sample);  ///< mu_ held
  void ObserveQueued(std::unique_lock<std::mutex>& lock);  ///< the builder thread, mu_ held
  void AddToReservoir(std::span<const Ray> rays, bool whole);  ///< mu_ held
  void MaybeRebuild(const service::SceneSnapshot& snap);        ///< mu_ held
  void AskRebuild();                                             ///< mu_ held
  void StartBuilder();                                           ///< mu_ held
  void BuilderLoop();
  void BuildOnce(std::vector<Ray> rays);
  void TimeFirstSnapshot(std::vector<Ray> rays);

  struct Arena;                   // the TBB arena of options_.threads, made once
  const LocalTracerOptions options_;
  std::unique_ptr<Arena> arena_;
  ParallelFor on_arena_;          // blocks on arena_ (calls of options_.threads, without a pool)
  const service::LearningPolicy learning_;  ///< sampling, observed steps and the drift rule, from options_
  SampleSink sink_;  // attached mode: set once, before the tracer is shared
  mutable std::mutex snap_mu_;
  std::shared_ptr<const service::SceneSnapshot> snap_;
  std::atomic<uint64_t> rays_answered_{0};
  std::atomic<bool> cancel_{false};

  mutable std::mutex mu_;  // everything below
  std::condition_variable wake_, idle_;
  std::vector<Ray> reservoir_;
  uint64_t sampled_ = 0, seen_ = 0, fresh_ = 0, trained_on_ = 0, rng_ = 0x9e3779b97f4a7c15ull;
  bool pending_ = false, building_ = false, stop_ = false;
  bool timing_pending_ = false, timed_ = false;  // the first snapshot's kinds timed (before a rebuild)
  // Sampled rays waiting for the builder thread to trace them counted on both trees (the drift
  // rule's observations), off the callers' path; of one snapshot, bounded.
  std::shared_ptr<const service::SceneSnapshot> observe_snap_;
  std::vector<Ray> observe_;
  uint64_t done_ = 0, failed_ = 0;
  std::string last_error_;
  double last_build_ms_ = 0, last_all_hits_ms_ = 0, last_reduction_ = 0;
  std::thread builder_;  // started by the first rebuild
};

}  // namespace srdh

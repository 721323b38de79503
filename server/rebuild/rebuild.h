// Background SRDH rebuilds: a bounded pool, one job per request, the newest request per
// scene superseding older ones, results published by an atomic snapshot swap.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <map>
#include <optional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/next_snapshot.h"
#include "engine/stats_report.h"
#include "replica/rebuild_claim.h"
#include "store/scene_store.h"

namespace srdh::service {

/// What a watcher sees.
struct JobStatus {
  std::string job_id, scene_id;
  int phase = kPhaseQueued;  ///< kPhase* (engine/stats_report.h)
  double progress = 0, eta_seconds = -1;
  uint64_t ray_set_size = 0;
  double predicted_step_reduction = 0;
  uint64_t version = 0;
  std::string error;
  std::string note;  ///< across replicas: what the job waits for, or who did its work
  double all_hits_ms = 0, build_ms = 0;
  uint64_t restricted_subtrees = 0;  ///< SrdhBuildStats::restricted_subtrees
  uint64_t seq = 0;  ///< bumped on every phase change
  bool Final() const { return phase >= kPhaseDone; }
};

struct RebuildOptions {
  int workers = 1;              ///< builds at once (each uses the server's cores)
  int build_threads = 0;        ///< 0: all cores
  uint64_t min_rays = 16;       ///< below: FAILED_PRECONDITION
  int rotate_passes = 4;        ///< SrdhBuildOptions::rotate_passes; 0: no rotations
  bool refine = true;           ///< SrdhBuildOptions::refine
  bool wide_for_rays = true;    ///< the SRDH tree's wide layout collapsed for the ray set (WideTree::BuildForRays), else greedily
  bool restrict_silent = false; ///< silent subtrees: the SAH tree restricted to them (SrdhBuildOptions::sah_tree), else built afresh
  bool occluders = false;       ///< SrdhBuildOptions::occluders: the occluder split beside the planes
};

/// Finished jobs kept for WatchRebuild; older ones are forgotten (NOT_FOUND).
inline constexpr size_t kJobsKept = 256;

class RebuildManager {
 public:
  RebuildManager(SceneStore& store, RebuildOptions options);
  ~RebuildManager();

  /// Queues a rebuild of the scene from its ray set and returns the job id at once. An
  /// older queued or running job of the same scene is cancelled. The request is written
  /// into the store, so that if this replica dies before it finishes, another takes it
  /// over (`takeover`: this job is such a one).
  ///
  /// Across replicas sharing the store, one rebuild of a scene runs at a time
  /// (replica/rebuild_claim.h): a job claims the scene before it reads the merged ray set,
  /// and stores its tree with a version above every stored one before it lets go. A job
  /// that claims it after another replica built the scene since the request ends DONE with
  /// that version and builds nothing.
  absl::StatusOr<std::string> Start(const std::shared_ptr<SceneEntry>& entry, bool takeover = false);
  /// Cancels the scene's queued and running jobs (the scene was deleted).
  void CancelScene(const std::string& scene_id);
  /// Whether a job of this scene is queued or running.
  bool Busy(const std::string& scene_id) const;
  /// The job's status once it differs from `seen_seq` (or at `deadline`, whichever first),
  /// progress and ETA filled in as of now.
  absl::StatusOr<JobStatus> Wait(const std::string& job_id, uint64_t seen_seq, std::chrono::steady_clock::time_point deadline);
  /// The scene's newest job, queued, running or finished, as of now; nullopt: none.
  std::optional<JobStatus> Latest(const std::string& scene_id) const;
  /// Cancels everything and joins the workers.
  void Stop();

 private:
  struct Job {
    JobStatus status;
    std::shared_ptr<SceneEntry> entry;  ///< released when the job ends: a finished job holds no scene
    std::atomic<bool> cancel{false};
    std::atomic<uint64_t> triangles_done{0};
    uint64_t triangles = 1;
    std::chrono::steady_clock::time_point started;
    uint64_t number = 0;  ///< this process's sequence number of the job
    bool takeover = false;
    uint64_t stored_version_at_request = 0;  ///< the store's SRDH tree version when the job was asked for
  };
  void WorkerLoop();
  void Run(Job& job);
  /// Run's work once the scene is claimed.
  void RunLeased(Job& job, const RebuildClaim& claim);
  /// The built snapshot published (if this job is still the scene's newest) under the next
  /// version, and stored.
  void Publish(Job& job, const RebuildClaim& claim, const std::shared_ptr<SceneSnapshot>& next, const NextSnapshotReport& report);
  void SetPhase(Job& job, int phase, const std::string& error = "");
  /// The job's status with progress and ETA as of now (mu_ held).
  JobStatus Now(const Job& job) const;
  /// Sets status fields under the mutex that Wait reads them under.
  template <class F>
  void Update(Job& job, F f) {
    std::lock_guard<std::mutex> lock(mu_);
    f(job.status);
  }

  SceneStore& store_;
  const RebuildOptions options_;
  mutable std::mutex mu_;
  std::condition_variable queued_, changed_;
  std::deque<std::shared_ptr<Job>> queue_;
  std::map<std::string, std::shared_ptr<Job>> jobs_;  // at most kJobsKept finished ones
  std::map<std::string, std::shared_ptr<Job>> latest_;  // scene id -> newest job
  std::vector<std::thread> workers_;
  std::condition_variable stop_cv_;  // wakes jobs waiting for a lease when the server stops
  bool stopping_ = false;
  uint64_t next_id_ = 1;
  /// Job ids are rb-<tag>-<n>: the tag is random per process, so that replicas (and restarts)
  /// never hand out the same id.
  const std::string replica_tag_;
};

}  // namespace srdh::service

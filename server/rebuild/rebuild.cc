#include "rebuild/rebuild.h"

#include <filesystem>
#include <limits>
#include <random>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "core/util/timer.h"

namespace srdh::service {
namespace {
std::string CancelReason(const auto& job) {
  return job.entry && job.entry->Deleted() ? "the scene was deleted" : "superseded by a newer rebuild request";
}
constexpr int kQueued = kPhaseQueued, kAllHits = kPhaseAllHits, kBuilding = kPhaseBuilding, kEvaluating = kPhaseEvaluating,
              kDone = kPhaseDone, kFailed = kPhaseFailed, kCancelled = kPhaseCancelled;
}  // namespace

RebuildManager::RebuildManager(SceneStore& store, RebuildOptions options)
    : store_(store), options_(options), replica_tag_(absl::StrFormat("%012x", std::random_device{}() ^ (uint64_t{std::random_device{}()} << 16))) {
  for (int i = 0; i < std::max(1, options_.workers); ++i) workers_.emplace_back([this] { WorkerLoop(); });
}

RebuildManager::~RebuildManager() { Stop(); }

void RebuildManager::Stop() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_) return;
    stopping_ = true;
    for (auto& [id, job] : jobs_) job->cancel = true;
  }
  queued_.notify_all();
  stop_cv_.notify_all();
  changed_.notify_all();
  for (auto& t : workers_) t.join();
}

absl::StatusOr<std::string> RebuildManager::Start(const std::shared_ptr<SceneEntry>& entry, bool takeover) {
  entry->CountOtherParts();  // other replicas' rays count too
  uint64_t rays = entry->RaySetSize();
  if (rays < options_.min_rays)
    return absl::FailedPreconditionError(absl::StrCat("scene ", entry->id(), " holds ", rays, " representative rays; a rebuild needs at least ",
                                                      options_.min_rays, " (send some with SubmitRays)"));
  // The new tree is about the size of the SAH tree; the all-hits pass holds a few hits per ray.
  std::shared_ptr<const SceneSnapshot> snap = entry->Snapshot();
  uint64_t need = snap->sah->MemoryBytes() + rays * (sizeof(Ray) + 64), in_use = store_.MemoryInUse();
  if (in_use + need > store_.limits().memory_budget_bytes)
    return absl::ResourceExhaustedError(absl::StrCat("memory budget: a rebuild of scene ", entry->id(), " needs about ", need, " bytes, ",
                                                     in_use, " of --memory-budget-mib ", store_.limits().memory_budget_bytes >> 20,
                                                     " MiB are in use"));
  auto job = std::make_shared<Job>();
  job->entry = entry;
  job->takeover = takeover;
  // The stored version when asked: a newer one found under the lease was built after this request.
  job->stored_version_at_request = RebuildClaim::StoredVersion(entry->paths());
  job->triangles = std::max<uint64_t>(1, entry->Snapshot()->scene->TriangleCount());
  std::lock_guard<std::mutex> lock(mu_);
  if (stopping_) return absl::UnavailableError("server is shutting down");
  job->number = next_id_++;
  job->status.job_id = absl::StrCat("rb-", replica_tag_, "-", job->number);
  job->status.scene_id = entry->id();
  job->status.ray_set_size = rays;
  if (takeover) job->status.note = "taking over a rebuild that a replica asked for and did not finish";
  if (!takeover) {
    // The request, in the store: another replica takes it over if this one dies first.
    if (absl::Status s = RebuildClaim::Request(entry->paths(), job->status.job_id, store_.replica()); !s.ok())
      std::fprintf(stderr, "srdh-server: scene %s: rebuild request not written to the store: %s\n", entry->id().c_str(), std::string(s.message()).c_str());
  }
  if (auto it = latest_.find(entry->id()); it != latest_.end() && !it->second->status.Final()) it->second->cancel = true;
  latest_[entry->id()] = job;
  jobs_[job->status.job_id] = job;
  // Keep the last kJobsKept jobs for watchers; forget older finished ones (the map's order
  // is not their age: erase by number).
  while (jobs_.size() > kJobsKept) {
    auto oldest = jobs_.end();
    uint64_t oldest_n = UINT64_MAX;
    for (auto it = jobs_.begin(); it != jobs_.end(); ++it) {
      uint64_t n = it->second->number;
      if (it->second->status.Final() && n < oldest_n) oldest = it, oldest_n = n;
    }
    if (oldest == jobs_.end()) break;
    jobs_.erase(oldest);
  }
  queue_.push_back(job);
  queued_.notify_one();
  return job->status.job_id;
}

void RebuildManager::CancelScene(const std::string& scene_id) {
  std::lock_guard<std::mutex> lock(mu_);
  for (auto& [id, job] : jobs_)
    if (job->status.scene_id == scene_id && !job->status.Final()) job->cancel = true;
  latest_.erase(scene_id);
}

bool RebuildManager::Busy(const std::string& scene_id) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = latest_.find(scene_id);
  return it != latest_.end() && !it->second->status.Final();
}

absl::StatusOr<JobStatus> RebuildManager::Wait(const std::string& job_id, uint64_t seen_seq,
                                               std::chrono::steady_clock::time_point deadline) {
  std::unique_lock<std::mutex> lock(mu_);
  auto it = jobs_.find(job_id);
  if (it == jobs_.end()) return absl::NotFoundError(absl::StrCat("rebuild job '", job_id, "' not found"));
  std::shared_ptr<Job> job = it->second;
  changed_.wait_until(lock, deadline, [&] { return job->status.seq != seen_seq || stopping_; });
  return Now(*job);
}

JobStatus RebuildManager::Now(const Job& job) const {
  JobStatus s = job.status;
  if (s.phase == kBuilding) {
    double built = double(job.triangles_done.load()) / job.triangles;
    s.progress = 0.3 + 0.6 * std::min(1.0, built);
  }
  double elapsed = MsSince(job.started) / 1000.0;
  if (!s.Final() && s.progress > 0.05 && s.phase != kQueued) s.eta_seconds = elapsed * (1 - s.progress) / s.progress;
  return s;
}

std::optional<JobStatus> RebuildManager::Latest(const std::string& scene_id) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = latest_.find(scene_id);
  if (it == latest_.end()) return std::nullopt;
  return Now(*it->second);
}

void RebuildManager::SetPhase(Job& job, int phase, const std::string& error) {
  std::lock_guard<std::mutex> lock(mu_);
  job.status.phase = phase;
  job.status.error = error;
  job.status.progress = phase == kAllHits ? 0.05 : phase == kBuilding ? 0.3 : phase == kEvaluating ? 0.9 : phase >= kDone ? 1.0 : 0.0;
  if (phase >= kDone) job.status.eta_seconds = 0;
  ++job.status.seq;
  changed_.notify_all();
}

void RebuildManager::WorkerLoop() {
  for (;;) {
    std::shared_ptr<Job> job;
    {
      std::unique_lock<std::mutex> lock(mu_);
      queued_.wait(lock, [&] { return stopping_ || !queue_.empty(); });
      if (stopping_ && queue_.empty()) return;
      job = queue_.front();
      queue_.pop_front();
    }
    Run(*job);
    RebuildRecord rec;
    std::shared_ptr<SceneEntry> entry;
    {
      std::lock_guard<std::mutex> lock(mu_);
      rec = {job->status.job_id, job->status.version, job->status.phase, job->status.ray_set_size,
             job->status.build_ms, job->status.predicted_step_reduction, job->status.error};
      entry = std::move(job->entry);  // the job keeps its status, not the scene
      if (auto it = latest_.find(job->status.scene_id); it != latest_.end() && it->second == job && entry->Deleted())
        latest_.erase(it);
    }
    entry->AddRebuildRecord(rec);
  }
}

void RebuildManager::Run(Job& job) {
  Update(job, [&](JobStatus&) { job.started = std::chrono::steady_clock::now(); });  // Wait reads it under mu_
  if (job.cancel) return SetPhase(job, kCancelled, CancelReason(job));
  // One rebuild of a scene at a time across the replicas that share the store.
  const ScenePaths& scene = job.entry->paths();
  std::optional<RebuildClaim> claim;
  for (bool waited = false;;) {
    absl::StatusOr<std::optional<RebuildClaim>> got = RebuildClaim::TryClaim(scene, store_.replica(), job.status.job_id);
    if (!got.ok()) return SetPhase(job, job.entry->Deleted() || !std::filesystem::exists(scene.dir()) ? kCancelled : kFailed,
                                   job.entry->Deleted() || !std::filesystem::exists(scene.dir()) ? "the scene was deleted" : std::string(got.status().message()));
    if (*got) {
      claim.emplace(std::move(**got));
      if (waited)  // what it waited for is over; a takeover keeps saying what it is
        Update(job, [&](JobStatus& s) { s.note = job.takeover ? "took over a rebuild that a replica asked for and did not finish" : ""; });
      break;
    }
    if (!waited) {
      std::string holder = RebuildClaim::Holder(scene);
      Update(job, [&](JobStatus& s) {
        s.note = absl::StrCat("waiting for the rebuild lease held by ", holder.empty() ? "another replica" : holder);
        ++s.seq;
      });
      changed_.notify_all();
      waited = true;
    }
    std::unique_lock<std::mutex> lock(mu_);
    stop_cv_.wait_for(lock, std::chrono::milliseconds(100), [&] { return stopping_ || job.cancel.load(); });
    if (stopping_ || job.cancel) {
      lock.unlock();
      return SetPhase(job, kCancelled, stopping_ ? "the server is shutting down (another replica takes the request over)" : CancelReason(job));
    }
  }
  // Built elsewhere since this request (another replica held the lease, or took this one's
  // request over)? Then that tree answers, and nothing is built twice.
  if (claim->BuiltSince(job.stored_version_at_request)) {
    absl::StatusOr<uint64_t> v = store_.LoadStoredTree(*job.entry);
    if (v.ok()) {
      Update(job, [&](JobStatus& s) {
        s.version = *v;
        s.note = absl::StrCat("another replica built v", *v, " after this request; it answers here too");
      });
      return SetPhase(job, kDone);
    }
  }
  if (job.takeover && claim->Answered()) return SetPhase(job, kCancelled, "another replica finished the rebuild it took over");
  RunLeased(job, *claim);
  // Failed, the request is answered (done, RunLeased answered it); cancelled (superseded
  // here, or shutting down), it stays for the next job or another replica.
  if (job.status.phase == kFailed) claim->Finish();
}

void RebuildManager::RunLeased(Job& job, const RebuildClaim& claim) {
  std::shared_ptr<const SceneSnapshot> base = job.entry->Snapshot();
  job.entry->PersistRaySet().IgnoreError();  // sampled traffic, if any, becomes durable here
  std::vector<std::string> skipped;
  std::vector<Ray> rays = job.entry->MergedRaySet(&skipped);  // every replica's part
  for (const std::string& why : skipped)
    std::fprintf(stderr, "srdh-server: scene %s: a ray set part skipped: %s\n", job.status.scene_id.c_str(), why.c_str());
  if (rays.size() < options_.min_rays)
    return SetPhase(job, kFailed, absl::StrCat("the ray set holds ", rays.size(), " rays; a rebuild needs at least ", options_.min_rays));
  Update(job, [&](JobStatus& s) { s.ray_set_size = rays.size(); });
  // What was measured reaches the watchers as each phase begins, as it did inline.
  NextSnapshotReport report;
  NextSnapshotOptions no{.threads = options_.build_threads, .rotate_passes = options_.rotate_passes, .refine = options_.refine,
                         .restrict_silent = options_.restrict_silent, .occluders = options_.occluders, .wide_for_rays = options_.wide_for_rays,
                         .cancel = &job.cancel, .triangles_done = &job.triangles_done};
  auto measured = [&](JobStatus& s) {
    s.all_hits_ms = report.all_hits_ms;
    s.build_ms = report.build_ms;
    s.restricted_subtrees = report.restricted_subtrees;
  };
  no.on_phase = [&](int phase) {
    Update(job, measured);
    SetPhase(job, phase);
  };
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> built = BuildNextSnapshot(*base, std::move(rays), no, &report);
  Update(job, measured);
  if (!built.ok()) {
    bool cancelled = built.status().code() == absl::StatusCode::kCancelled;
    return SetPhase(job, cancelled ? kCancelled : kFailed, cancelled ? CancelReason(job) : std::string(built.status().message()));
  }
  std::shared_ptr<SceneSnapshot> next = std::move(*built);
  Publish(job, claim, next, report);
}

void RebuildManager::Publish(Job& job, const RebuildClaim& claim, const std::shared_ptr<SceneSnapshot>& next,
                             const NextSnapshotReport& report) {
  // The versions this tree has had: its file's (when the checksum holds, either format) and
  // its version record's, so that a damaged or lost tree file never takes the versions back.
  std::vector<std::string> unread;
  const uint64_t recorded = claim.HighestVersion(&unread);
  for (const std::string& why : unread)
    std::fprintf(stderr, "srdh-server: scene %s: %s (the next version stays above every one known)\n", job.status.scene_id.c_str(), why.c_str());
  // A scene deleted and stored again meanwhile (another generation in its directory): this
  // tree belongs to the deleted one and is neither published nor written there.
  const bool same_generation = job.entry->SameGeneration();
  {
    // Only the newest job of a scene may publish, and never an older version over a newer.
    std::lock_guard<std::mutex> lock(mu_);
    auto latest = latest_.find(job.status.scene_id);
    if (job.cancel || latest == latest_.end() || latest->second.get() != &job || job.entry->Deleted() || !same_generation) {
      job.status.phase = kCancelled;
      job.status.error = same_generation ? CancelReason(job) : "the scene was deleted (and its content stored again) while it was rebuilt";
      ++job.status.seq;
      changed_.notify_all();
      return;
    }
    // Above the serving version and every stored one: strictly increasing across replicas
    // (the stored tree and its record are written only under the lease this job holds), and
    // never past 2^64 - 2: 2^64 - 1 would leave no next, and 0 is what a wrap would give.
    const uint64_t above = std::max(job.entry->Snapshot()->version, recorded);
    if (above >= std::numeric_limits<uint64_t>::max() - 1) {
      job.status.phase = kFailed;
      job.status.error = absl::StrCat("scene ", job.status.scene_id, ": tree version ", above, " leaves no higher version to publish");
      ++job.status.seq;
      changed_.notify_all();
      return;
    }
    SetVersion(*next, above + 1);
    job.entry->Publish(next);
    job.entry->MarkBuilt();
    job.status.version = next->version;
    job.status.predicted_step_reduction = report.PredictedStepReduction();
  }
  // Durable: a restart loads this tree, and its version, instead of rebuilding. The record
  // first: it must never be below the stored tree.
  if (absl::Status s = claim.RecordVersion(next->version); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: version record of v%llu not written: %s\n", job.status.scene_id.c_str(),
                 (unsigned long long)next->version, std::string(s.message()).c_str());
  if (absl::Status s = claim.StoreTree(job.status.scene_id, *next); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: SRDH tree v%llu not stored (a restart rebuilds it): %s\n", job.status.scene_id.c_str(),
                 (unsigned long long)next->version, std::string(s.message()).c_str());
  // The request is answered before the watcher hears so (the lease is still held).
  claim.Finish();
  SetPhase(job, kDone);
}

}  // namespace srdh::service

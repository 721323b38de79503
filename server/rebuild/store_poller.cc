#include "rebuild/store_poller.h"

#include <chrono>
#include <cstdio>

#include "replica/rebuild_claim.h"

namespace srdh::service {

StorePoller::StorePoller(SceneStore& store, RebuildManager& rebuilds, double seconds)
    : store_(store), rebuilds_(rebuilds), seconds_(seconds) {
  thread_ = std::thread([this] {
    std::unique_lock<std::mutex> lock(mu_);
    while (!cv_.wait_for(lock, std::chrono::duration<double>(seconds_), [&] { return stopping_; })) {
      lock.unlock();
      PollOnce();
      lock.lock();
    }
  });
}

StorePoller::~StorePoller() { Stop(); }

void StorePoller::Stop() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ && !thread_.joinable()) return;
    stopping_ = true;
  }
  cv_.notify_all();
  if (thread_.joinable()) thread_.join();
}

void StorePoller::PollOnce() {
  PollResult r = store_.Poll();
  ++polls_;
  for (const std::string& id : r.added) std::fprintf(stderr, "srdh-server: scene %s appeared in the store\n", id.c_str());
  for (const std::string& id : r.removed) {
    std::fprintf(stderr, "srdh-server: scene %s was deleted from the store; dropped\n", id.c_str());
    rebuilds_.CancelScene(id);
  }
  for (const auto& [id, v] : r.new_versions) std::fprintf(stderr, "srdh-server: scene %s: v%llu from the store now answers\n", id.c_str(), (unsigned long long)v);
  for (const std::string& id : r.stored) {
    if (!RebuildClaim::Orphaned(store_.layout().Scene(id))) continue;
    if (rebuilds_.Busy(id)) continue;  // this replica's own job, queued for a worker
    absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Get(id);
    if (!e.ok()) continue;
    absl::StatusOr<std::string> job = rebuilds_.Start(*e, /*takeover=*/true);
    if (job.ok()) {
      std::fprintf(stderr, "srdh-server: scene %s: taking over a rebuild left without a builder (job %s)\n", id.c_str(), job->c_str());
    } else if (job.status().code() == absl::StatusCode::kFailedPrecondition) {
      // It can never run (too few rays): answered, so that no poll tries it again.
      std::fprintf(stderr, "srdh-server: scene %s: a rebuild left without a builder cannot run: %s\n", id.c_str(),
                   std::string(job.status().message()).c_str());
      RebuildClaim::Drop((*e)->paths());
    }
  }
}

}  // namespace srdh::service

// Replicas over one data directory: each polls the store, the way TensorFlow Serving polls
// its model base path, for what the others did (new and deleted scenes, newer trees,
// default precisions, ray set parts), and takes over rebuilds whose requester died.
#pragma once

#include <atomic>
#include <condition_variable>
#include <mutex>
#include <thread>

#include "rebuild/rebuild.h"
#include "store/scene_store.h"

namespace srdh::service {

class StorePoller {
 public:
  /// Polls every `seconds` (> 0) on its own thread until Stop.
  StorePoller(SceneStore& store, RebuildManager& rebuilds, double seconds);
  ~StorePoller();
  /// One poll, acted on: deleted scenes' rebuilds cancelled, orphaned rebuild requests
  /// (replica/rebuild_claim.h) taken over here.
  void PollOnce();
  void Stop();
  uint64_t Polls() const { return polls_.load(); }

 private:
  SceneStore& store_;
  RebuildManager& rebuilds_;
  const double seconds_;
  std::mutex mu_;
  std::condition_variable cv_;
  bool stopping_ = false;
  std::atomic<uint64_t> polls_{0};
  std::thread thread_;
};

}  // namespace srdh::service

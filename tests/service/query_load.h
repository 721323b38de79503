// A steady load of Occluded calls from a few threads through one client (one replica or a
// list of them), counting answers and failures, for the tests that kill a replica under it.
#pragma once

#include <atomic>
#include <cstdio>
#include <string>
#include <thread>
#include <vector>

#include "client/client.h"

namespace srdh::testing {

class QueryLoad {
 public:
  /// Starts `threads` threads of Occluded(scene, rays, tree) on `c` until Stop.
  QueryLoad(client::Client& c, std::string scene, std::string rays, int threads = 2, v1::Tree tree = v1::TREE_SAH)
      : scene_(std::move(scene)), rays_(std::move(rays)) {
    for (int t = 0; t < threads; ++t)
      threads_.emplace_back([this, &c, tree] {
        while (!stop_) {
          auto r = c.Occluded(scene_, rays_, tree);
          if (!r.ok() || r->ray_count() != rays_.size() / 32) {
            ++failed_;
            std::printf("failed: %s\n", r.ok() ? "wrong ray count" : r.status().ToString().c_str());
          } else {
            ++done_;
          }
        }
      });
  }
  ~QueryLoad() { Stop(); }
  void Stop() {
    stop_ = true;
    for (auto& t : threads_)
      if (t.joinable()) t.join();
  }
  int done() const { return done_.load(); }
  int failed() const { return failed_.load(); }

 private:
  const std::string scene_, rays_;
  std::atomic<int> done_{0}, failed_{0};
  std::atomic<bool> stop_{false};
  std::vector<std::thread> threads_;
};

}  // namespace srdh::testing

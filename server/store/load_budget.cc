#include "store/load_budget.h"

#include <cstdio>

#include "absl/strings/str_cat.h"

namespace srdh::service {

absl::Status LoadCancelled(const std::string& id) {
  std::fprintf(stderr, "srdh-server: scene %s: load cancelled (its call went away or passed its deadline, or the server is stopping)\n",
               id.substr(0, 100).c_str());
  return absl::CancelledError(absl::StrCat("the load of scene ", id.substr(0, 100),
                                           " stopped: the call was cancelled or its deadline passed, or the server is stopping"));
}

uint64_t FirstReservation(uint64_t bytes) {
  uint64_t want = 0;
  if (!CheckedMul(bytes, 8, &want)) want = UINT64_MAX;
  return std::max<uint64_t>(want, 64ull << 20);
}

absl::Status SceneStore::Reservation::Take(uint64_t want, const std::string& id, const LoadCancel& cancelled) {
  want = std::min(want, store_.limits_.memory_budget_bytes);
  auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  for (;;) {
    uint64_t in_use = store_.MemoryInUse();
    std::unique_lock<std::mutex> lock(store_.mu_);
    uint64_t others = store_.reserved_ - bytes_;
    uint64_t budget = store_.limits_.memory_budget_bytes;
    uint64_t free = budget > in_use + others ? budget - in_use - others : 0;
    if (free >= want || others == 0 || std::chrono::steady_clock::now() >= give_up) {
      uint64_t take = std::max(bytes_, std::min(want, free));
      store_.reserved_ = store_.reserved_ - bytes_ + take;
      bytes_ = take;
      return absl::OkStatus();
    }
    if (bytes_ > 0) {  // give back, then wait holding nothing
      store_.reserved_ -= bytes_;
      bytes_ = 0;
      lock.unlock();
      store_.released_.notify_all();
      continue;
    }
    if (cancelled && cancelled()) return LoadCancelled(id);
    store_.released_.wait_for(lock, std::chrono::milliseconds(100));
  }
}

absl::Status SceneStore::Reservation::Ensure(uint64_t need, const std::string& id, const LoadCancel& cancelled,
                                            const std::function<bool()>& evict_one, const std::string& what) {
  need = std::min(need, store_.limits_.memory_budget_bytes);  // a first estimate may exceed it: the loader says if it must
  for (;;) {
    if (absl::Status r = Take(need, id, cancelled); !r.ok()) return r;
    while (bytes_ < need && evict_one && evict_one())
      if (absl::Status r = Take(need, id, cancelled); !r.ok()) return r;
    if (bytes_ >= need || need > store_.limits_.memory_budget_bytes) break;
    {
      std::unique_lock<std::mutex> lock(store_.mu_);
      if (store_.reserved_ == bytes_) break;  // no other load holds any: nothing to wait for
    }
    // Others hold what is missing: let go, so that no two loads wait on each other, and queue.
    Release();
    if (cancelled && cancelled()) return LoadCancelled(id);
    std::unique_lock<std::mutex> lock(store_.mu_);
    store_.released_.wait_for(lock, std::chrono::milliseconds(100));
  }
  if (bytes_ >= need) return absl::OkStatus();
  return absl::ResourceExhaustedError(absl::StrCat("memory budget: ", what, " needs ", need, " bytes; ", store_.MemoryInUse(), " of --memory-budget-mib ",
                                                   store_.limits_.memory_budget_bytes >> 20, " MiB are held by scenes that calls are using"));
}

void SceneStore::Reservation::Release() {
  if (bytes_ == 0) return;
  {
    std::lock_guard<std::mutex> lock(store_.mu_);
    store_.reserved_ -= bytes_;
    bytes_ = 0;
  }
  store_.released_.notify_all();
}

}  // namespace srdh::service

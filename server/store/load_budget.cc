#include "store/load_budget.h"

#include <chrono>
#include <cstdio>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/scene/file_source.h"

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

bool OverLoadBudget(const absl::Status& s) {
  return s.code() == absl::StatusCode::kResourceExhausted && absl::StrContains(s.message(), "--memory-budget-mib");
}

uint64_t LoadBudget::Reserved() const {
  std::lock_guard<std::mutex> lock(mu_);
  return reserved_;
}

absl::Status LoadBudget::Reservation::Take(uint64_t want) {
  LoadBudget& b = budget_;
  want = std::min(want, b.budget_);
  auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  for (;;) {
    uint64_t in_use = b.in_use_();
    std::unique_lock<std::mutex> lock(b.mu_);
    uint64_t others = b.reserved_ - bytes_;
    uint64_t free = b.budget_ > in_use + others ? b.budget_ - in_use - others : 0;
    if (free >= want || others == 0 || std::chrono::steady_clock::now() >= give_up) {
      uint64_t take = std::max(bytes_, std::min(want, free));
      b.reserved_ = b.reserved_ - bytes_ + take;
      bytes_ = take;
      return absl::OkStatus();
    }
    if (bytes_ > 0) {  // give back, then wait holding nothing
      b.reserved_ -= bytes_;
      bytes_ = 0;
      lock.unlock();
      b.released_.notify_all();
      continue;
    }
    if (Cancelled()) return LoadCancelled(id_);
    b.released_.wait_for(lock, std::chrono::milliseconds(100));
  }
}

absl::Status LoadBudget::Reservation::Ensure(uint64_t need, const std::string& what) {
  LoadBudget& b = budget_;
  need = std::min(need, b.budget_);  // a first estimate may exceed it: the loader says if it must
  for (;;) {
    if (absl::Status r = Take(need); !r.ok()) return r;
    while (bytes_ < need && evict_one_ && evict_one_())
      if (absl::Status r = Take(need); !r.ok()) return r;
    if (bytes_ >= need) break;
    {
      std::unique_lock<std::mutex> lock(b.mu_);
      if (b.reserved_ == bytes_) break;  // no other load holds any: nothing to wait for
    }
    // Others hold what is missing: let go, so that no two loads wait on each other, and queue.
    Release();
    if (Cancelled()) return LoadCancelled(id_);
    std::unique_lock<std::mutex> lock(b.mu_);
    b.released_.wait_for(lock, std::chrono::milliseconds(100));
  }
  if (bytes_ >= need) return absl::OkStatus();
  return absl::ResourceExhaustedError(absl::StrCat("memory budget: ", what, " needs ", need, " bytes; ", b.in_use_(), " of --memory-budget-mib ",
                                                   b.budget_ >> 20, " MiB are held by scenes that calls are using"));
}

absl::Status LoadBudget::Reservation::Retry(const std::function<absl::Status()>& load, const std::string& what) {
  for (absl::Status s = load(); !s.ok() && OverLoadBudget(s) && bytes_ < budget_.budget_; s = load())
    if (absl::Status r = Ensure(Doubled(), what); !r.ok()) return r;
  return absl::OkStatus();
}

void LoadBudget::Reservation::Release() {
  if (bytes_ == 0) return;
  {
    std::lock_guard<std::mutex> lock(budget_.mu_);
    budget_.reserved_ -= bytes_;
    bytes_ = 0;
  }
  budget_.released_.notify_all();
}

}  // namespace srdh::service

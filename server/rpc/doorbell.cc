#include "rpc/doorbell.h"

#include <linux/futex.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <climits>
#include <cstring>
#include <ctime>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

using v1::doorbell::Block;
using v1::doorbell::kDoorbellBytes;
using Clock = std::chrono::steady_clock;

/// How long the thread polls `ring` after a batch before it sleeps on it: a client ringing
/// batch after batch is served without a wake-up, an idle one costs this once.
constexpr auto kSpin = std::chrono::microseconds(50);

// Shared futexes (not FUTEX_PRIVATE): the word is in memory the client maps too.
void FutexWait(uint32_t* word, uint32_t expected, std::chrono::milliseconds timeout) {
  timespec ts{static_cast<time_t>(timeout.count() / 1000), static_cast<long>(timeout.count() % 1000) * 1000000};
  ::syscall(SYS_futex, word, FUTEX_WAIT, expected, &ts, nullptr, 0);
}
void FutexWake(uint32_t* word) { ::syscall(SYS_futex, word, FUTEX_WAKE, INT_MAX, nullptr, nullptr, 0); }

inline void Pause() { __builtin_ia32_pause(); }

/// Whether [a, a + a_size) and [b, b + b_size) share a byte, without overflow.
bool Overlap(uint64_t a, uint64_t a_size, uint64_t b, uint64_t b_size) {
  if (a_size == 0 || b_size == 0) return false;
  return a <= b ? a_size > b - a : b_size > a - b;
}

}  // namespace

absl::Status Doorbell::Check(const Region& region, const v1::DoorbellBind& bind) {
  if (bind.control_offset() % 64 != 0)
    return absl::InvalidArgumentError(absl::StrCat("doorbell: control_offset ", bind.control_offset(), " is not a multiple of 64"));
  if (!region.At(bind.control_offset(), kDoorbellBytes))
    return absl::OutOfRangeError(absl::StrCat("doorbell: the ", kDoorbellBytes, "-byte control block at byte ", bind.control_offset(),
                                              " does not lie within region ", region.id(), " of ", region.size(), " bytes"));
  const v1::OccludedRequest& r = bind.request();
  if (!r.rays().empty() || r.has_shm())
    return absl::InvalidArgumentError("doorbell: request.rays and request.shm must be unset (each batch names its rays in the control block)");
  if (r.want_steps() || r.want_timing())
    return absl::InvalidArgumentError("doorbell: request.want_steps and want_timing are not carried by the control block (use Occluded)");
  return absl::OkStatus();
}

Doorbell::Doorbell(std::shared_ptr<Region> region, const v1::DoorbellBind& bind, Answer answer)
    : region_(std::move(region)), offset_(bind.control_offset()),
      block_(reinterpret_cast<Block*>(region_->At(bind.control_offset(), kDoorbellBytes))), answer_(std::move(answer)),
      request_(bind.request()) {
  request_.mutable_shm()->set_region_id(region_->id());
  const uint32_t ring = std::atomic_ref<uint32_t>(block_->ring).load(std::memory_order_acquire);
  seen_.store(ring);
  std::atomic_ref<uint32_t>(block_->closed).store(0, std::memory_order_relaxed);
  std::atomic_ref<uint32_t>(block_->done).store(ring, std::memory_order_release);
  thread_ = std::thread([this] { Serve(); });
}

Doorbell::~Doorbell() {
  stop_.store(true);
  FutexWake(&block_->ring);  // the thread, if it sleeps
  thread_.join();
  std::atomic_ref<uint32_t>(block_->closed).store(1, std::memory_order_release);
  FutexWake(&block_->done);  // a client waiting for an answer that will not come
}

void Doorbell::Rebind(const v1::OccludedRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);  // between batches
  request_ = request;
  request_.mutable_shm()->set_region_id(region_->id());
  // As a fresh bind leaves the block: a client that scribbled over it starts again from here.
  // A batch rung and not yet taken is refused, never answered after this under the new request.
  const uint32_t ring = std::atomic_ref<uint32_t>(block_->ring).load(std::memory_order_acquire);
  std::atomic_ref<uint32_t>(block_->closed).store(0, std::memory_order_relaxed);
  if (ring != seen_.load()) {
    FinishLocked(ring, absl::AbortedError("doorbell: rebound before this batch was taken; ring it again"), nullptr);
  } else {
    std::atomic_ref<uint32_t>(block_->done).store(ring, std::memory_order_release);
  }
  seen_.store(ring);
}

void Doorbell::Serve() {
  std::atomic_ref<uint32_t> ring(block_->ring);
  auto last = Clock::now();
  while (!stop_.load(std::memory_order_acquire)) {
    uint32_t seen = seen_.load();
    if (ring.load(std::memory_order_acquire) != seen) {
      std::lock_guard<std::mutex> lock(mu_);
      uint32_t r = ring.load(std::memory_order_acquire);  // again, with Rebind excluded
      if (r != seen_.load()) {
        seen_.store(r);
        AnswerLocked(r);
      }
      last = Clock::now();
      continue;
    }
    if (Clock::now() - last < kSpin) {
      for (int i = 0; i < 64; ++i) Pause();
      continue;
    }
    // Asleep until rung (or woken to stop); the timeout only bounds a lost wake-up.
    FutexWait(&block_->ring, seen, std::chrono::milliseconds(1000));
    last = Clock::now();
  }
}

void Doorbell::AnswerLocked(uint32_t ring) {
  // Each field read once: the client may be rewriting them, and what is checked is what is used.
  uint64_t rays_offset = std::atomic_ref<uint64_t>(block_->rays_offset).load(std::memory_order_relaxed);
  uint64_t count = std::atomic_ref<uint64_t>(block_->ray_count).load(std::memory_order_relaxed);
  uint64_t answers = std::atomic_ref<uint64_t>(block_->answers_offset).load(std::memory_order_relaxed);
  uint64_t batch = std::atomic_ref<uint64_t>(block_->batch).load(std::memory_order_relaxed);
  v1::OccludedResponse out;
  absl::Status s;
  if (Overlap(answers, (std::min<uint64_t>(count, UINT64_MAX - 7) + 7) / 8, offset_, kDoorbellBytes)) {
    s = absl::InvalidArgumentError(absl::StrCat("doorbell: the answers at byte ", answers, " overlap the control block at byte ", offset_));
  } else {
    v1::SharedBatch* b = request_.mutable_shm();
    b->set_rays_offset(rays_offset);
    b->set_ray_count(count);
    b->set_answers_offset(answers);
    request_.set_batch(batch);
    s = answer_(request_, &out);
  }
  FinishLocked(ring, s, &out);
}

void Doorbell::FinishLocked(uint32_t ring, const absl::Status& status, const v1::OccludedResponse* out) {
  absl::Status s = status;
  uint32_t size = 0;
  if (s.ok()) {
    size_t bytes = out->ByteSizeLong();
    if (bytes <= sizeof(block_->payload)) {
      out->SerializeToArray(block_->payload, static_cast<int>(bytes));
      size = static_cast<uint32_t>(bytes);
    } else {
      s = absl::ResourceExhaustedError(absl::StrCat("doorbell: the answer's ", bytes, " bytes do not fit the control block"));
    }
  }
  if (!s.ok()) {
    size = static_cast<uint32_t>(std::min(s.message().size(), sizeof(block_->payload)));
    std::memcpy(block_->payload, s.message().data(), size);
  }
  std::atomic_ref<int32_t>(block_->code).store(static_cast<int32_t>(s.code()), std::memory_order_relaxed);
  std::atomic_ref<uint32_t>(block_->payload_size).store(size, std::memory_order_relaxed);
  std::atomic_ref<uint32_t>(block_->done).store(ring, std::memory_order_release);
  FutexWake(&block_->done);
}

}  // namespace srdh::service

// A scene's representative rays: this replica's part, a uniform sample (Vitter's algorithm
// R) of every ray it was sent, kept in memory and written to rays/<replica>.rays with how
// many rays that was (.seen); and the other replicas' parts beside it, merged for a rebuild
// in proportion to what each was sent (docs/replicas.md, "Ray sets merge").
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <mutex>
#include <random>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/ray.h"
#include "store/layout.h"

namespace srdh::service {

class RayReservoir {
 public:
  /// `same_generation` says whether the scene's directory still holds the generation this
  /// part belongs to: a part is never written into another generation's directory.
  RayReservoir(ScenePaths scene, std::string scene_id, std::string replica, uint64_t cap, std::function<bool()> same_generation)
      : scene_(std::move(scene)), id_(std::move(scene_id)), replica_(std::move(replica)), cap_(cap), same_generation_(std::move(same_generation)) {}

  /// Samples `rays` into a set of at most `cap` rays; returns the set's size. In memory
  /// only: Persist writes it. NOT_FOUND once deleted.
  absl::StatusOr<uint64_t> Add(std::span<const Ray> rays, uint64_t cap);
  /// All or nothing: the rays are sampled into a copy of the set, the copy is written
  /// (temp file, fsync, rename), and only then does it replace the set in memory.
  absl::StatusOr<uint64_t> AddDurably(std::span<const Ray> rays, uint64_t cap);
  /// Marks the set deleted: later Add and Persist answer NOT_FOUND and write nothing (a
  /// stream left open across a delete must not bring its rays back).
  void MarkDeleted();
  bool Deleted() const;
  /// Writes this replica's part atomically if it changed since last time.
  absl::Status Persist();
  /// Reads this replica's part from the store, and counts the others'.
  absl::Status Load();

  /// This replica's part.
  std::vector<Ray> Copy() const;
  /// This replica's part only (what its memory holds).
  uint64_t LocalSize() const;
  /// Across replicas: this replica's part and the others' as of the last count, at most the cap.
  uint64_t Size() const;
  /// Counts the rays of the other replicas' parts in the store now.
  uint64_t CountOtherParts();
  /// This replica's part and every other replica's part in the store, each a uniform sample
  /// of what its replica was sent; over the cap, each part gives rays in proportion to the
  /// rays its replica was sent, so the result is a uniform sample of all of them. Parts that
  /// cannot be read are skipped and named in `skipped`.
  std::vector<Ray> Merged(std::vector<std::string>* skipped = nullptr);
  /// Rays since the last successful rebuild: every ray AddDurably was given (SubmitRays), and
  /// those of Add (sampled traffic) that entered the set.
  uint64_t SinceBuild() const { return since_build_.load(); }
  void MarkBuilt() { since_build_ = 0; }

 private:
  /// Writes this replica's part and its count of rays sent.
  absl::Status WritePart(std::span<const Ray> set, uint64_t seen);
  absl::Status Gone() const;
  const ScenePaths scene_;
  const std::string id_, replica_;
  const uint64_t cap_;
  const std::function<bool()> same_generation_;
  std::atomic<uint64_t> other_rays_{0};  // rays in other replicas' parts at the last count
  std::atomic<uint64_t> since_build_{0};
  mutable std::mutex mu_;  // guards everything below
  std::vector<Ray> set_;
  uint64_t seen_ = 0;
  std::mt19937_64 rng_{0x5eed};
  bool dirty_ = false;
  bool deleted_ = false;
  int durable_writes_ = 0;                 // AddDurably writes in progress
  std::vector<Ray> traffic_during_write_;  // rays sampled by Add meanwhile
  std::mutex persist_mu_;                  // one writer of the part at a time, in order
};

}  // namespace srdh::service

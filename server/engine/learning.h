// What a scene learns from its own traffic, as one policy that the service and the in-process
// tracer both ask: the share of a query's rays sampled into the ray set (and the most a caller
// below the write role may sample), the steps those rays take (ObservedSteps), and when the
// scene rebuilds on its own (DecideRebuild). The policy only decides; its holder adds the
// sample to its ray set and starts the rebuild.
#pragma once

#include <algorithm>

#include <cstdint>
#include <span>
#include <vector>

#include "core/ray.h"
#include "engine/drift.h"
#include "engine/snapshot.h"
#include "engine/tokens.h"
#include "engine/traffic.h"

namespace srdh::service {

struct LearningOptions {
  /// The share of a query's rays sampled into the ray set when the request leaves it unset
  /// (0: none). On by default, so that a renderer that only queries gets a learned tree
  /// without another call: with the default auto_rebuild_min_rays of 256, about its first
  /// 25,600 query rays start the first rebuild. Also the most a caller below the write role may
  /// sample: sampling writes the ray set, which is SubmitRays' role.
  double sample_traffic = 0.01;
  /// When the scene rebuilds on its own (--auto-rebuild, --rebuild-drift and their windows).
  RebuildPolicy rebuild;
};

/// The share of one batch sampled into the ray set.
struct SampleShare {
  double asked = 0;    ///< the request's share, or sample_traffic when it left it unset
  double applied = 0;  ///< what is sampled: `asked`, or sample_traffic when clamped
  bool clamped = false;  ///< `asked` was lowered to sample_traffic (a caller below the write role)
};

class LearningPolicy {
 public:
  explicit LearningPolicy(const LearningOptions& options) : options_(options) {}
  const LearningOptions& options() const { return options_; }
  bool auto_rebuild() const { return options_.rebuild.auto_rebuild; }

  /// The share of a batch sampled for a caller of `role` whose request asked `asked` (0:
  /// unset, sample_traffic applies): at the write role what it asked, below it at most
  /// sample_traffic.
  SampleShare Share(double asked, Role role) const;
  /// How many of the `sampled` rays that a client reports (sampled from `answered` rays it
  /// answered on its own) a caller of `role` may add: all at the write role, below it at most
  /// ceil(sample_traffic x answered), the share its queries would have sampled.
  uint64_t ReportedKept(uint64_t sampled, uint64_t answered, Role role) const;
  /// Each of `rays` with probability `fraction` (SampleRays).
  std::vector<Ray> Sample(std::span<const Ray> rays, double fraction) const { return SampleRays(rays, fraction); }
  /// `sample`'s steps on the snapshot's SRDH and SAH trees added to its ObservedSteps, in
  /// windows of drift_window_rays (ObserveSteps).
  void Observe(const SceneSnapshot& snap, std::span<const Ray> sample) const {
    ObserveSteps(snap, sample, options_.rebuild.drift_window_rays);
  }
  /// Of a call's sampled rays, those the drift rule observes: at most kObservedPerCall, an even
  /// stride of them, so that observing costs a bounded few counted traversals a call.
  static constexpr size_t kObservedPerCall = 512;
  static std::vector<Ray> ObservedPart(std::span<const Ray> sample) {
    const size_t k = std::min(sample.size(), kObservedPerCall);
    std::vector<Ray> part(k);
    for (size_t i = 0; i < k; ++i) part[i] = sample[i * sample.size() / k];
    return part;
  }
  /// Whether the scene rebuilds now (DecideRebuild), no rebuild of it queued or running.
  RebuildDecision Decide(uint64_t ray_set_size, uint64_t fresh, const SceneSnapshot& snap) const {
    return DecideRebuild(options_.rebuild, ray_set_size, fresh, snap);
  }
  /// The drift rule alone (DecideDrift), for a holder that judges growth its own way.
  RebuildDecision Drifted(uint64_t fresh, const SceneSnapshot& snap) const { return DecideDrift(options_.rebuild, fresh, snap); }

 private:
  LearningOptions options_;
};

}  // namespace srdh::service

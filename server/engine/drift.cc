#include "engine/drift.h"

#include <algorithm>
#include <optional>

namespace srdh::service {

RebuildDecision DecideRebuild(const RebuildPolicy& policy, uint64_t ray_set_size, uint64_t fresh, const SceneSnapshot& snap) {
  RebuildDecision d;
  if (!policy.auto_rebuild) return d;
  if (fresh >= std::max<uint64_t>(policy.auto_rebuild_min_rays, ray_set_size / 4)) {
    d.why = RebuildDecision::kGrowth;
    return d;
  }
  return DecideDrift(policy, fresh, snap);
}

RebuildDecision DecideDrift(const RebuildPolicy& policy, uint64_t fresh, const SceneSnapshot& snap) {
  RebuildDecision d;
  // Drift: the traffic has moved away from what the tree was trained on (a camera that
  // moved), and the SRDH tree's gain fades with it. Once the latest window of sampled live
  // rays shows a gain more than --rebuild-drift below the first window's, and a window of
  // fresh rays has come into the ray set, rebuild.
  if (!snap.srdh || !snap.stats || policy.rebuild_drift <= 0 || fresh < policy.drift_window_rays) return d;
  const ObservedSteps& o = snap.stats->observed;
  std::optional<double> drift = o.Drift();
  if (drift && *drift > policy.rebuild_drift) {
    d.why = RebuildDecision::kDrift;
    d.baseline = o.Baseline();
    d.last_window = o.LastWindow();
  }
  return d;
}

}  // namespace srdh::service

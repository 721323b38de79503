// When a scene rebuilds on its own: the ray set has grown enough since the last build, or the
// traffic has drifted away from what the tree was trained on (docs/service.md, "Rebuilds").
// The policy only decides; the caller starts the rebuild.
#pragma once

#include <cstdint>
#include <string>

#include "engine/snapshot.h"

namespace srdh::service {

struct RebuildPolicy {
  bool auto_rebuild = true;            ///< --auto-rebuild; false: never on its own
  uint64_t auto_rebuild_min_rays = 256;  ///< growth of max(this, 25%) since the last build
  double rebuild_drift = 0.10;         ///< --rebuild-drift; 0: drift never rebuilds
  uint64_t drift_window_rays = 4096;   ///< --drift-window-rays
};

struct RebuildDecision {
  enum Why { kNone, kGrowth, kDrift } why = kNone;
  /// For kDrift: the first and latest windows' step reductions on live rays.
  double baseline = 0, last_window = 0;
  bool rebuild() const { return why != kNone; }
};

/// Whether a scene whose ray set holds `ray_set_size` rays, `fresh` of them added since the
/// serving version `snap` was built, should rebuild now (no rebuild of it queued or running):
/// never without auto_rebuild; on growth, kGrowth; else DecideDrift's answer.
RebuildDecision DecideRebuild(const RebuildPolicy& policy, uint64_t ray_set_size, uint64_t fresh, const SceneSnapshot& snap);
/// The drift rule alone, whatever auto_rebuild says: kDrift once `snap` has an SRDH tree and
/// statistics, rebuild_drift is above 0, `fresh` is at least drift_window_rays, and the latest
/// window's step reduction on live rays lies more than rebuild_drift below the first's.
RebuildDecision DecideDrift(const RebuildPolicy& policy, uint64_t fresh, const SceneSnapshot& snap);

}  // namespace srdh::service

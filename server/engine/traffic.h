// Live traffic as the engine sees it: which of a query's rays are sampled into the scene's ray
// set, and the steps those rays take on the SRDH and the SAH tree (ObservedSteps, the gain
// watched on live traffic; docs/design.md, "The system").
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "core/ray.h"
#include "engine/snapshot.h"

namespace srdh::service {

/// Each ray independently with probability `fraction` (clamped to [0, 1]), drawn as geometric
/// gaps from hashes of a per-call salt (the cost is per ray drawn): a fixed stride would keep
/// one light of every pixel when it divides the number of lights. Successive calls draw
/// different samples.
std::vector<Ray> SampleRays(std::span<const Ray> rays, double fraction);

/// Traces `sample` counted on the snapshot's SRDH tree and on its SAH tree under the SAH
/// tree's best fixed order, and adds both step counts to the snapshot's ObservedSteps in
/// windows of `window_rays`. Nothing without an SRDH tree or statistics, or once the version
/// has observed ObservedSteps::kMaxRays.
void ObserveSteps(const SceneSnapshot& snap, std::span<const Ray> sample, uint64_t window_rays);

}  // namespace srdh::service

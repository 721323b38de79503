// Reference shadow rays with known answers, for every test that checks occlusion: the shared
// scenes' ref64 files, or the same made here for a bundled scene (a fresh clone has only those).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "core/ray.h"

namespace srdh::testing {

struct RefFixture {
  std::string name;
  std::string dir;           ///< the scene's directory
  std::vector<Ray> rays;     ///< at most 4096 shadow rays of the scene's view at 64x64
  std::vector<uint8_t> ref;  ///< 1 = occluded
  std::vector<uint8_t> dc;   ///< 1 = ambiguous: a 1e-5 nudge of the direction flips the answer

  std::string RayBytes() const;
  /// Answers that differ from `ref` on rays not marked ambiguous.
  size_t WrongAnswers(const std::vector<uint8_t>& occluded) const;
  /// Writes ref64.rays, ref64.occ and ref64.dc into `dir`, as the shared scenes hold them.
  void WriteFiles(const std::string& dir) const;
};

/// A shared scene's ref64 files (needs SRDH_SCENES), or, for a bundled scene, its view's 64x64
/// shadow rays with Embree's robust answers, a ray marked ambiguous as ref64.dc marks them.
/// Loaded once per name and process.
const RefFixture& LoadRefFixture(const std::string& name);

/// `shared` when the shared scenes are here, else the bundled `bundled`.
const RefFixture& SharedOrBundled(const std::string& shared, const std::string& bundled = "room");

}  // namespace srdh::testing

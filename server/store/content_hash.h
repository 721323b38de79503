// A scene's id from its content (core/util/scene_id.h): the SHA-256 of the canonical
// manifest of its sorted paths, each with its own SHA-256 and size.
#pragma once

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "store/layout.h"
#include "store/manifest.h"

namespace srdh::service {

/// Hashes the files of `scene` (its files/ directory) as listed, so that the id does not
/// depend on the order in which they were sent; DATA_LOSS when one is missing, not a
/// regular file or of another size.
absl::StatusOr<std::string> HashFiles(const ScenePaths& scene, const std::vector<StoredFile>& files, const std::string& main_file);

}  // namespace srdh::service

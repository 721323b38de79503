// Inside the store (server/store/*.cc only): an upload's files, stored or staged, read into
// a Scene for the loaders (core/scene/), the loaders' warnings as the client that sent the
// files sees them, and a loaded scene's stored SRDH tree published over its first snapshot.
#pragma once

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/scene/file_source.h"
#include "core/scene/scene.h"
#include "store/layout.h"
#include "store/manifest.h"
#include "store/scene_entry.h"

namespace srdh::service {

/// The closed set of an upload's files (below scene.Files()), for the loaders.
UploadFileSource SourceOf(const ScenePaths& scene, const std::vector<StoredFile>& files);
/// A raw-triangle upload's scene (positions.f32, indices.u32), validated.
absl::StatusOr<Scene> LoadRaw(const ScenePaths& scene);
/// An upload's warnings as a client sees them: each once, in first-seen order, with the
/// server's own directories (`files_dir` and below) cut so that a file is named as the
/// client sent it.
std::vector<std::string> CleanWarnings(const Scene& scene, const std::string& files_dir);
/// Publishes the scene's stored SRDH tree over its first snapshot `first` when the tree is
/// there and sound (its version continued); otherwise, when the store is known to have held
/// trees up to some version (a refused or lost file), `first` again above that version, so
/// that a version never goes back nor names another tree.
void PublishStoredTreeOrAbove(SceneEntry& entry, const std::shared_ptr<SceneSnapshot>& first, bool wide_for_rays);

}  // namespace srdh::service

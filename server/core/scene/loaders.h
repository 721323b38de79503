// Scene loaders. Each returns a validated Scene or a status naming the file and the fault.
#pragma once

#include <string>

#include "absl/status/statusor.h"
#include "core/scene/scene.h"

namespace srdh {

/// glTF 2.0 (.gltf with its .bin, or .glb) through tinygltf: the default scene's node
/// hierarchy (matrix or TRS), primitives of mode TRIANGLES, TRIANGLE_STRIP and
/// TRIANGLE_FAN, indexed or not; alphaMode MASK (alphaCutoff) and BLEND (kDefaultAlphaCutoff).
absl::StatusOr<Scene> LoadGltf(const std::string& path);

/// Wavefront OBJ through tinyobjloader: polygons triangulated; materials with map_d are
/// alpha-tested at kDefaultAlphaCutoff.
absl::StatusOr<Scene> LoadObj(const std::string& path);

/// Resolves SCENE as the command-line tools accept it: a .gltf/.glb/.obj file, or a
/// directory holding exactly one such file. Fails on an unknown extension.
absl::StatusOr<std::string> ResolveScenePath(const std::string& path);

/// ResolveScenePath, then the loader for the extension, then Scene::Validate.
absl::StatusOr<Scene> LoadScene(const std::string& path);

}  // namespace srdh

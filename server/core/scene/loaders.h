// Scene loaders. Each returns a validated Scene or a status naming the file and the fault.
// Every file a loader reads comes through a FileSource (core/scene/file_source.h): the
// server's is the closed set of files of one upload, so a reference such as
// "../../etc/passwd", "/dev/zero" or "file:///x" fails the load instead of being opened.
#pragma once

#include <string>

#include "absl/status/statusor.h"
#include "core/scene/file_source.h"
#include "core/scene/scene.h"

namespace srdh {

/// glTF 2.0 (.gltf with its .bin, or .glb) through tinygltf: the default scene's node
/// hierarchy (matrix or TRS), primitives of mode TRIANGLES, TRIANGLE_STRIP and
/// TRIANGLE_FAN, indexed or not; alphaMode MASK (alphaCutoff) and BLEND (kDefaultAlphaCutoff).
/// tinygltf 2.7 trusts its input (image bufferViews unchecked, unbounded JSON recursion, URIs
/// resolved as given); before it parses, the JSON depth and
/// the load budget are checked, and every bufferView is checked against its buffer before
/// anything reads through it.
absl::StatusOr<Scene> LoadGltf(const FileSource& files, const std::string& name, const LoadLimits& limits);

/// Wavefront OBJ through tinyobjloader: polygons triangulated; materials with map_d are
/// alpha-tested at kDefaultAlphaCutoff. mtllib, map_d (and map_Kd with LoadLimits::shading)
/// resolve through `files`.
absl::StatusOr<Scene> LoadObj(const FileSource& files, const std::string& name, const LoadLimits& limits);

/// Resolves SCENE as the command-line tools accept it: a .gltf/.glb/.obj file, or a
/// directory holding exactly one such file. Fails on an unknown extension.
absl::StatusOr<std::string> ResolveScenePath(const std::string& path);

/// Whether the name ends in .gltf, .glb or .obj (any case).
bool IsSceneFileName(const std::string& name);

/// The loader for the extension of `name`, then Scene::Validate.
absl::StatusOr<Scene> LoadScene(const FileSource& files, const std::string& name, const LoadLimits& limits);

/// A local file or directory (ResolveScenePath) through LocalFileSource; default limits
/// unless given (LoadLimits::shading for renderers).
absl::StatusOr<Scene> LoadScene(const std::string& path, const LoadLimits& limits = {});

}  // namespace srdh

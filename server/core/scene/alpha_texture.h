// Reading alpha masks with OpenImageIO.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "absl/status/statusor.h"
#include "core/scene/scene.h"

namespace srdh {

/// Reads the alpha mask of an image file. The mask is the image's alpha channel when it
/// has one, otherwise its first channel (a grey-scale OBJ map_d).
absl::StatusOr<AlphaTexture> LoadAlphaTexture(const std::string& path);

/// The same for an image held in memory (a GLB buffer view or a data URI). `name` is used
/// for messages and its extension, if any, as the format hint.
absl::StatusOr<AlphaTexture> DecodeAlphaTexture(const std::string& name, const uint8_t* data,
                                                size_t size);

}  // namespace srdh

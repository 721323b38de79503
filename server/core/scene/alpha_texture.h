// Reading alpha masks with OpenImageIO, from bytes a FileSource handed out.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "absl/status/statusor.h"
#include "core/scene/scene.h"

namespace srdh {

/// Decodes the alpha mask of an image held in memory (a file of the scene, a GLB buffer view
/// or a data URI). The mask is the image's alpha channel when it has one, otherwise its first
/// channel (a grey-scale OBJ map_d). `name` is used for messages and its extension, if any,
/// as the format hint. The declared size is checked against `max_texels` and the decode's
/// working memory against `max_bytes` from the image header, before any pixel is decoded
/// (a 96-byte PNG can declare 16k x 16k).
absl::StatusOr<AlphaTexture> DecodeAlphaTexture(const std::string& name, const uint8_t* data, size_t size,
                                                uint64_t max_texels, uint64_t max_bytes);

/// Decodes a base-colour texture for shading (renderers only): its first three channels (a
/// grey image gives all three), from sRGB to linear. Limits as for DecodeAlphaTexture.
absl::StatusOr<ColourTexture> DecodeColourTexture(const std::string& name, const uint8_t* data, size_t size,
                                                  uint64_t max_texels, uint64_t max_bytes);

}  // namespace srdh

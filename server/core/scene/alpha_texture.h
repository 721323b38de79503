// Reading alpha masks with OpenImageIO, from bytes a FileSource handed out. Every image is
// decoded from memory: its format is read from its first bytes here, OpenImageIO's reader for
// that format is created by name and given the bytes through an IOProxy and a file name of its
// own that does not exist. No name a client wrote reaches OpenImageIO, so nothing on the
// server's disk (a file or FIFO under the texture's name in the working directory) is opened,
// and what a message says does not depend on what exists there.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "absl/status/statusor.h"
#include "core/scene/scene.h"

namespace srdh {

/// Decodes the alpha mask of an image held in memory (a file of the scene, a GLB buffer view
/// or a data URI). The mask is the image's alpha channel when it has one, otherwise its first
/// channel (a grey-scale OBJ map_d). `name` is used for messages only, and its extension to
/// try TGA (which has no magic number) when nothing else matches. The declared size is
/// checked against `max_texels` and the decode's working memory against `max_bytes` from the
/// image header, before any pixel is decoded (a 96-byte PNG can declare 16k x 16k).
absl::StatusOr<AlphaTexture> DecodeAlphaTexture(const std::string& name, const uint8_t* data, size_t size,
                                                uint64_t max_texels, uint64_t max_bytes);

/// The OpenImageIO format name ("png", "jpeg", "tiff", "openexr", "webp", "gif", "hdr", "dds",
/// "psd", "bmp", "pnm", "targa") of an image held in memory, from its magic number; TGA, which
/// has none, from its version 2 footer or from `name`'s extension (.tga, .tpic) with a
/// plausible header. An error naming `name` and the first bytes otherwise.
absl::StatusOr<const char*> SniffImageFormat(const std::string& name, const uint8_t* data, size_t size);

/// Decodes a base-colour texture for shading (renderers only): its first three channels (a
/// grey image gives all three), from sRGB to linear. Limits as for DecodeAlphaTexture.
absl::StatusOr<ColourTexture> DecodeColourTexture(const std::string& name, const uint8_t* data, size_t size,
                                                  uint64_t max_texels, uint64_t max_bytes);

}  // namespace srdh

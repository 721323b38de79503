#include "core/scene/alpha_texture.h"

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>

#include <memory>
#include <vector>

#include "absl/strings/str_cat.h"

namespace srdh {

absl::StatusOr<AlphaTexture> DecodeAlphaTexture(const std::string& name, const uint8_t* data, size_t size,
                                                uint64_t max_texels, uint64_t max_bytes) {
  OIIO::Filesystem::IOMemReader reader(const_cast<uint8_t*>(data), size);
  auto in = OIIO::ImageInput::open(name, nullptr, &reader);
  if (!in) return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode image: ", OIIO::geterror()));
  const OIIO::ImageSpec& spec = in->spec();
  if (spec.width <= 0 || spec.height <= 0 || spec.nchannels <= 0 || spec.depth > 1)
    return absl::InvalidArgumentError(absl::StrCat(name, ": image has no pixels (or is a volume)"));
  uint64_t texels = static_cast<uint64_t>(spec.width) * static_cast<uint64_t>(spec.height);
  if (texels > max_texels)
    return absl::ResourceExhaustedError(absl::StrCat(name, ": ", spec.width, "x", spec.height, " texels exceeds the alpha mask limit of ",
                                                     max_texels, " texels (srdh-server --max-texture-texels)"));
  // OpenImageIO decodes whole scanlines of every channel before it picks one out.
  uint64_t working = texels * (1 + static_cast<uint64_t>(spec.nchannels) * spec.format.size());
  if (working > max_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(name, ": decoding ", spec.width, "x", spec.height, "x", spec.nchannels,
                                                     " needs about ", working, " bytes; the load budget left by --memory-budget-mib is ", max_bytes));
  int channel = spec.alpha_channel >= 0 ? spec.alpha_channel
                : (spec.nchannels == 2 || spec.nchannels == 4) ? spec.nchannels - 1
                                                               : 0;
  AlphaTexture tex;
  tex.name = name;
  tex.width = spec.width;
  tex.height = spec.height;
  tex.alpha.resize(texels);
  if (!in->read_image(0, 0, channel, channel + 1, OIIO::TypeDesc::UINT8, tex.alpha.data()))
    return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode image: ", in->geterror()));
  in->close();
  return tex;
}

}  // namespace srdh

#include "core/scene/alpha_texture.h"

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>

#include <cmath>
#include <memory>
#include <vector>

#include "absl/strings/str_cat.h"

namespace srdh {

namespace {

/// Opens an image from memory and checks its declared size before any pixel is decoded.
absl::StatusOr<std::unique_ptr<OIIO::ImageInput>> OpenChecked(const std::string& name, const uint8_t* data, size_t size,
                                                              OIIO::Filesystem::IOMemReader& reader, uint64_t max_texels,
                                                              uint64_t max_bytes, uint64_t out_bytes_per_texel) {
  // Colour as stored, not premultiplied by alpha (OpenImageIO's PNG reader premultiplies).
  OIIO::ImageSpec config;
  config.attribute("oiio:UnassociatedAlpha", 1);
  void* proxy = &reader;  // given with a config, the reader is looked for there
  config.attribute("oiio:ioproxy", OIIO::TypeDesc::PTR, &proxy);
  auto in = OIIO::ImageInput::open(name, &config, &reader);
  if (!in) return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode image: ", OIIO::geterror()));
  const OIIO::ImageSpec& spec = in->spec();
  if (spec.width <= 0 || spec.height <= 0 || spec.nchannels <= 0 || spec.depth > 1)
    return absl::InvalidArgumentError(absl::StrCat(name, ": image has no pixels (or is a volume)"));
  uint64_t texels = static_cast<uint64_t>(spec.width) * static_cast<uint64_t>(spec.height);
  if (texels > max_texels)
    return absl::ResourceExhaustedError(absl::StrCat(name, ": ", spec.width, "x", spec.height, " texels exceeds the texture limit of ",
                                                     max_texels, " texels (srdh-server --max-texture-texels)"));
  // OpenImageIO decodes whole scanlines of every channel before it picks some out.
  uint64_t working = texels * (out_bytes_per_texel + static_cast<uint64_t>(spec.nchannels) * spec.format.size());
  if (working > max_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(name, ": decoding ", spec.width, "x", spec.height, "x", spec.nchannels,
                                                     " needs about ", working, " bytes; the load budget left by --memory-budget-mib is ", max_bytes));
  return in;
}

float SrgbToLinear(float c) { return c <= 0.04045f ? c / 12.92f : std::pow((c + 0.055f) / 1.055f, 2.4f); }

}  // namespace

absl::StatusOr<AlphaTexture> DecodeAlphaTexture(const std::string& name, const uint8_t* data, size_t size,
                                                uint64_t max_texels, uint64_t max_bytes) {
  OIIO::Filesystem::IOMemReader reader(const_cast<uint8_t*>(data), size);
  absl::StatusOr<std::unique_ptr<OIIO::ImageInput>> in = OpenChecked(name, data, size, reader, max_texels, max_bytes, 1);
  if (!in.ok()) return in.status();
  const OIIO::ImageSpec& spec = (*in)->spec();
  int channel = spec.alpha_channel >= 0 ? spec.alpha_channel
                : (spec.nchannels == 2 || spec.nchannels == 4) ? spec.nchannels - 1
                                                               : 0;
  AlphaTexture tex;
  tex.name = name;
  tex.width = spec.width;
  tex.height = spec.height;
  tex.alpha.resize(static_cast<size_t>(spec.width) * spec.height);
  if (!(*in)->read_image(0, 0, channel, channel + 1, OIIO::TypeDesc::UINT8, tex.alpha.data()))
    return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode image: ", (*in)->geterror()));
  (*in)->close();
  return tex;
}

absl::StatusOr<ColourTexture> DecodeColourTexture(const std::string& name, const uint8_t* data, size_t size,
                                                  uint64_t max_texels, uint64_t max_bytes) {
  OIIO::Filesystem::IOMemReader reader(const_cast<uint8_t*>(data), size);
  absl::StatusOr<std::unique_ptr<OIIO::ImageInput>> in = OpenChecked(name, data, size, reader, max_texels, max_bytes, 3 * sizeof(float));
  if (!in.ok()) return in.status();
  const OIIO::ImageSpec& spec = (*in)->spec();
  int colour_channels = spec.nchannels >= 3 ? 3 : 1;
  size_t texels = static_cast<size_t>(spec.width) * spec.height;
  std::vector<float> read(texels * colour_channels);
  if (!(*in)->read_image(0, 0, 0, colour_channels, OIIO::TypeDesc::FLOAT, read.data()))
    return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode image: ", (*in)->geterror()));
  (*in)->close();
  ColourTexture tex;
  tex.name = name;
  tex.width = spec.width;
  tex.height = spec.height;
  tex.rgb.resize(3 * texels);
  for (size_t i = 0; i < texels; ++i)
    for (int c = 0; c < 3; ++c) tex.rgb[3 * i + c] = SrgbToLinear(read[i * colour_channels + (colour_channels == 3 ? c : 0)]);
  return tex;
}

}  // namespace srdh

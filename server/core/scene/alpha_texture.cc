#include "core/scene/alpha_texture.h"

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>

#include <memory>
#include <vector>

#include "absl/strings/str_cat.h"

namespace srdh {
namespace {

absl::StatusOr<AlphaTexture> ReadMask(const std::string& name, OIIO::ImageInput* in) {
  const OIIO::ImageSpec& spec = in->spec();
  if (spec.width <= 0 || spec.height <= 0 || spec.nchannels <= 0)
    return absl::InvalidArgumentError(absl::StrCat(name, ": image has no pixels"));
  if (static_cast<int64_t>(spec.width) * spec.height > (int64_t{1} << 28))
    return absl::InvalidArgumentError(absl::StrCat(name, ": image too large for an alpha mask"));
  int channel = spec.alpha_channel >= 0 ? spec.alpha_channel
                : (spec.nchannels == 2 || spec.nchannels == 4) ? spec.nchannels - 1
                                                               : 0;
  AlphaTexture tex;
  tex.name = name;
  tex.width = spec.width;
  tex.height = spec.height;
  tex.alpha.resize(static_cast<size_t>(spec.width) * spec.height);
  if (!in->read_image(0, 0, channel, channel + 1, OIIO::TypeDesc::UINT8, tex.alpha.data())) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ": cannot decode image: ", in->geterror()));
  }
  return tex;
}

}  // namespace

absl::StatusOr<AlphaTexture> LoadAlphaTexture(const std::string& path) {
  auto in = OIIO::ImageInput::open(path);
  if (!in) {
    return absl::NotFoundError(
        absl::StrCat(path, ": cannot open image: ", OIIO::geterror()));
  }
  auto tex = ReadMask(path, in.get());
  in->close();
  return tex;
}

absl::StatusOr<AlphaTexture> DecodeAlphaTexture(const std::string& name, const uint8_t* data,
                                                size_t size) {
  OIIO::Filesystem::IOMemReader reader(data, size);
  auto in = OIIO::ImageInput::open(name, nullptr, &reader);
  if (!in) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ": cannot decode image: ", OIIO::geterror()));
  }
  auto tex = ReadMask(name, in.get());
  in->close();
  return tex;
}

}  // namespace srdh

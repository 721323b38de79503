#include "core/scene/alpha_texture.h"

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstring>
#include <memory>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_replace.h"

namespace srdh {

namespace {

/// What OpenImageIO is given as the file name of every image. The bytes come from the
/// IOProxy; the name is never one a client wrote, and it cannot exist (/dev/null is not a
/// directory), so a reader that tried to open it would fail the same way on every machine.
constexpr const char* kMemoryName = "/dev/null/srdh-in-memory-image";

struct Format {
  const char* reader;  ///< OpenImageIO's format name
  const char* shown;   ///< as messages name it
};

constexpr Format kPng{"png", "PNG"}, kJpeg{"jpeg", "JPEG"}, kTiff{"tiff", "TIFF"}, kExr{"openexr", "OpenEXR"},
    kBmp{"bmp", "BMP"}, kTga{"targa", "TGA"}, kWebp{"webp", "WebP"}, kGif{"gif", "GIF"}, kHdr{"hdr", "Radiance HDR"},
    kDds{"dds", "DDS"}, kPsd{"psd", "PSD"}, kPnm{"pnm", "PNM"};

bool StartsWith(const uint8_t* data, size_t size, const char* magic, size_t n) {
  return size >= n && std::memcmp(data, magic, n) == 0;
}

/// A TGA header (which has no magic number) that OpenImageIO's reader could accept: a colour
/// map type of 0 or 1, a known image type, non-zero dimensions and a usual pixel depth.
bool LooksLikeTga(const uint8_t* d, size_t size) {
  if (size < 18) return false;
  int cmap_type = d[1], type = d[2], depth = d[16];
  int w = d[12] | (d[13] << 8), h = d[14] | (d[15] << 8);
  bool known = type == 1 || type == 2 || type == 3 || type == 9 || type == 10 || type == 11;
  return cmap_type <= 1 && known && w > 0 && h > 0 && (depth == 8 || depth == 15 || depth == 16 || depth == 24 || depth == 32);
}

/// The lower-case extension of `name` without its dot ("" if none).
std::string ExtensionOf(const std::string& name) {
  size_t slash = name.find_last_of('/');
  size_t dot = name.find_last_of('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return "";
  return absl::AsciiStrToLower(name.substr(dot + 1));
}

}  // namespace

absl::StatusOr<const char*> SniffImageFormat(const std::string& name, const uint8_t* data, size_t size) {
  const Format* f = nullptr;
  if (StartsWith(data, size, "\x89PNG\r\n\x1a\n", 8)) f = &kPng;
  else if (StartsWith(data, size, "\xff\xd8\xff", 3)) f = &kJpeg;
  else if (StartsWith(data, size, "II*\0", 4) || StartsWith(data, size, "MM\0*", 4) ||
           StartsWith(data, size, "II+\0", 4) || StartsWith(data, size, "MM\0+", 4)) f = &kTiff;
  else if (StartsWith(data, size, "\x76\x2f\x31\x01", 4)) f = &kExr;
  else if (size >= 12 && std::memcmp(data, "RIFF", 4) == 0 && std::memcmp(data + 8, "WEBP", 4) == 0) f = &kWebp;
  else if (StartsWith(data, size, "GIF87a", 6) || StartsWith(data, size, "GIF89a", 6)) f = &kGif;
  else if (StartsWith(data, size, "#?RADIANCE", 10) || StartsWith(data, size, "#?RGBE", 6)) f = &kHdr;
  else if (StartsWith(data, size, "DDS ", 4)) f = &kDds;
  else if (StartsWith(data, size, "8BPS", 4)) f = &kPsd;
  else if (size >= 14 && data[0] == 'B' && data[1] == 'M') f = &kBmp;
  else if (size >= 3 && data[0] == 'P' && data[1] >= '1' && data[1] <= '6' && std::isspace(data[2])) f = &kPnm;
  // TGA has a footer only since version 2, and no magic number at all before it: the name's
  // extension says to try it, and the header must be plausible.
  else if (size >= 44 && std::memcmp(data + size - 18, "TRUEVISION-XFILE.", 18) == 0 && LooksLikeTga(data, size)) f = &kTga;
  else if ((ExtensionOf(name) == "tga" || ExtensionOf(name) == "tpic") && LooksLikeTga(data, size)) f = &kTga;
  if (f) return f->reader;
  std::string head;
  for (size_t i = 0; i < std::min<size_t>(size, 8); ++i) absl::StrAppend(&head, i ? " " : "", absl::Hex(data[i], absl::kZeroPad2));
  return absl::InvalidArgumentError(absl::StrCat(
      name, ": not an image in a format srdh decodes (", size == 0 ? "no bytes" : absl::StrCat("its bytes start ", head),
      "; PNG, JPEG, TIFF, OpenEXR, WebP, GIF, Radiance HDR, DDS, PSD, BMP, PNM and TGA are recognised by their contents)"));
}

namespace {

const char* ShownName(const char* reader) {
  for (const Format* f : {&kPng, &kJpeg, &kTiff, &kExr, &kBmp, &kTga, &kWebp, &kGif, &kHdr, &kDds, &kPsd, &kPnm})
    if (std::strcmp(f->reader, reader) == 0) return f->shown;
  return reader;
}

/// A reader's message with the synthetic file name replaced by the texture's own.
std::string ReaderMessage(std::string message, const std::string& name) {
  message = absl::StrReplaceAll(message, {{kMemoryName, name}});
  while (!message.empty() && (message.back() == '\n' || message.back() == ' ')) message.pop_back();
  if (message.size() > 300) message = message.substr(0, 300) + "...";
  return message.empty() ? "no reason given" : message;
}

/// Opens an image from memory and checks its declared size before any pixel is decoded.
/// The format comes from the bytes (SniffImageFormat); OpenImageIO is handed only the
/// format's name, the IOProxy and kMemoryName, never `name`.
absl::StatusOr<std::unique_ptr<OIIO::ImageInput>> OpenChecked(const std::string& name, const uint8_t* data, size_t size,
                                                              OIIO::Filesystem::IOMemReader& reader, uint64_t max_texels,
                                                              uint64_t max_bytes, uint64_t out_bytes_per_texel) {
  absl::StatusOr<const char*> format = SniffImageFormat(name, data, size);
  if (!format.ok()) return format.status();
  const char* shown = ShownName(*format);
  std::unique_ptr<OIIO::ImageInput> in = OIIO::ImageInput::create(*format);
  if (!in) {
    (void)OIIO::geterror();  // clears this thread's message
    return absl::InvalidArgumentError(absl::StrCat(name, ": ", shown, " images cannot be decoded by this server's OpenImageIO"));
  }
  if (!in->supports("ioproxy"))
    return absl::InvalidArgumentError(absl::StrCat(name, ": ", shown, " images cannot be decoded from memory by this server's OpenImageIO"));
  // Colour as stored, not premultiplied by alpha (OpenImageIO's PNG reader premultiplies).
  OIIO::ImageSpec config;
  config.attribute("oiio:UnassociatedAlpha", 1);
  OIIO::Filesystem::IOProxy* proxy = &reader;
  config.attribute("oiio:ioproxy", OIIO::TypeDesc::PTR, &proxy);
  in->set_ioproxy(&reader);
  OIIO::ImageSpec spec;
  if (!in->open(kMemoryName, spec, config)) {
    std::string why = in->geterror();
    (void)OIIO::geterror();
    return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode ", shown, " image: ", ReaderMessage(why, name)));
  }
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

absl::Status ReadFailed(const std::string& name, OIIO::ImageInput& in) {
  std::string why = in.geterror();
  (void)OIIO::geterror();
  return absl::InvalidArgumentError(absl::StrCat(name, ": cannot decode ", ShownName(in.format_name()), " image: ", ReaderMessage(why, name)));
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
  if (!(*in)->read_image(0, 0, channel, channel + 1, OIIO::TypeDesc::UINT8, tex.alpha.data())) return ReadFailed(name, **in);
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
  if (!(*in)->read_image(0, 0, 0, colour_channels, OIIO::TypeDesc::FLOAT, read.data())) return ReadFailed(name, **in);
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

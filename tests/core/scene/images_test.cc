// Images are decoded from memory only: the format comes from the bytes, and no name a client
// wrote reaches OpenImageIO. A FIFO or a file under the texture's name in the working
// directory is never opened, and the error text is the same whatever exists there.
#include <gtest/gtest.h>
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <OpenImageIO/imageio.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <future>
#include <string>
#include <thread>
#include <vector>

#include "core/scene/alpha_texture.h"
#include "test_env.h"

namespace srdh {
namespace {

namespace fs = std::filesystem;
using srdh::testing::TempDir;

constexpr uint64_t kTexels = 1 << 20, kBytes = 1 << 28;

/// A 4 x 2 RGBA image whose alpha is 255 on the left half and 0 on the right (colour: a ramp),
/// written by OpenImageIO to `ext`, returned as bytes; empty if this OpenImageIO cannot write it.
std::string Encode(const std::string& ext, int channels = 4) {
  TempDir d;
  std::string path = d / ("image." + ext);
  auto out = OIIO::ImageOutput::create(path);
  if (!out) return "";
  OIIO::ImageSpec spec(4, 2, channels, OIIO::TypeDesc::UINT8);
  if (channels == 4) spec.alpha_channel = 3;
  std::vector<uint8_t> pixels;
  for (int y = 0; y < 2; ++y)
    for (int x = 0; x < 4; ++x)
      for (int c = 0; c < channels; ++c) pixels.push_back(c == 3 ? (x < 2 ? 255 : 0) : static_cast<uint8_t>(40 * x + 10 * c));
  if (!out->open(path, spec) || !out->write_image(OIIO::TypeDesc::UINT8, pixels.data()) || !out->close()) return "";
  return srdh::testing::ReadText(path);
}

absl::StatusOr<AlphaTexture> Decode(const std::string& name, const std::string& bytes) {
  return DecodeAlphaTexture(name, reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size(), kTexels, kBytes);
}

absl::StatusOr<const char*> Sniff(const std::string& name, const std::string& bytes) {
  return SniffImageFormat(name, reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size());
}

TEST(ImagesTest, EveryFormatIsKnownByItsBytesAndDecodedFromMemory) {
  struct F {
    const char* ext;
    const char* reader;
    bool lossless_alpha;
  };
  int decoded = 0;
  for (F f : {F{"png", "png", true}, F{"tif", "tiff", true}, F{"exr", "openexr", true}, F{"tga", "targa", true}, F{"bmp", "bmp", false},
              F{"jpg", "jpeg", false}, F{"webp", "webp", false}, F{"hdr", "hdr", false}, F{"ppm", "pnm", false}, F{"psd", "psd", true}}) {
    std::string bytes = Encode(f.ext, std::string(f.ext) == "jpg" || std::string(f.ext) == "hdr" || std::string(f.ext) == "ppm" ? 3 : 4);
    if (bytes.empty()) {
      std::printf("OpenImageIO writes no %s here; not checked\n", f.ext);
      continue;
    }
    // The name says nothing: a PNG called leak.tif is a PNG.
    for (const std::string& name : {std::string("leak.tif"), std::string("texture"), std::string("x.") + f.ext}) {
      // (TGA has no magic number: OpenImageIO writes the version 2 footer, which is enough.)
      absl::StatusOr<const char*> format = Sniff(name, bytes);
      ASSERT_TRUE(format.ok()) << f.ext << " named " << name << ": " << format.status();
      EXPECT_STREQ(*format, f.reader) << f.ext << " named " << name;
      absl::StatusOr<AlphaTexture> tex = Decode(name, bytes);
      ASSERT_TRUE(tex.ok()) << f.ext << " named " << name << ": " << tex.status();
      EXPECT_EQ(tex->width, 4);
      EXPECT_EQ(tex->height, 2);
      EXPECT_EQ(tex->name, name);
      if (f.lossless_alpha) {
        EXPECT_EQ(tex->alpha[0], 255) << f.ext;
        EXPECT_EQ(tex->alpha[3], 0) << f.ext;
      }
      absl::StatusOr<ColourTexture> colour =
          DecodeColourTexture(name, reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size(), kTexels, kBytes);
      ASSERT_TRUE(colour.ok()) << f.ext << ": " << colour.status();
      EXPECT_EQ(colour->rgb.size(), 3u * 8);
    }
    ++decoded;
  }
  EXPECT_GE(decoded, 6) << "at least PNG, TIFF, OpenEXR, TGA, BMP and JPEG are written and read here";
}

TEST(ImagesTest, TgaWithoutItsFooterNeedsItsExtension) {
  std::string tga = Encode("tga");
  ASSERT_GT(tga.size(), 26u);
  ASSERT_EQ(tga.substr(tga.size() - 18, 17), "TRUEVISION-XFILE.");
  std::string v1 = tga.substr(0, tga.size() - 26);  // the version 2 footer removed
  EXPECT_TRUE(Decode("a.tga", v1).ok()) << Decode("a.tga", v1).status();
  absl::StatusOr<AlphaTexture> other = Decode("a.png", v1);
  ASSERT_FALSE(other.ok());
  EXPECT_NE(other.status().message().find("a.png: not an image in a format srdh decodes"), std::string::npos) << other.status();
}

TEST(ImagesTest, GarbageNamesTheTextureAndItsFirstBytes) {
  absl::StatusOr<AlphaTexture> tex = Decode("leaf.png", "GARBAGE!GARBAGE!");
  ASSERT_FALSE(tex.ok());
  EXPECT_EQ(tex.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(tex.status().message().find("leaf.png: not an image in a format srdh decodes (its bytes start 47 41 52 42 41 47 45 21"),
            std::string::npos)
      << tex.status();
  EXPECT_NE(Decode("empty.png", "").status().message().find("empty.png: not an image in a format srdh decodes (no bytes"),
            std::string::npos);
  // The right magic number with nothing behind it reaches the format's reader, from memory.
  for (std::string bytes : {std::string("II*\0garbage-garbage", 19), std::string("\x89PNG\r\n\x1a\ngarbage"), std::string("\x76\x2f\x31\x01garbage"),
                            std::string("\xff\xd8\xffgarbage"), std::string("BMgarbage-garbage-garbage")}) {
    absl::StatusOr<AlphaTexture> t = Decode("leak.tif", bytes);
    ASSERT_FALSE(t.ok());
    EXPECT_EQ(t.status().message().rfind("leak.tif: cannot decode ", 0), 0u) << t.status();
    EXPECT_EQ(t.status().message().find("srdh-in-memory"), std::string::npos) << "the reader's own name for it is not shown: " << t.status();
  }
  // A PNG that declares more texels than the limit is refused from its header.
  std::string png = Encode("png");
  absl::StatusOr<AlphaTexture> big = DecodeAlphaTexture("a.png", reinterpret_cast<const uint8_t*>(png.data()), png.size(), 7, kBytes);
  EXPECT_EQ(big.status().code(), absl::StatusCode::kResourceExhausted) << big.status();
}

/// Runs `body` on a thread; fails the test if it has not returned within 10 s (and then
/// opens `fifo` for writing, which lets a reader blocked on it go on).
template <class Body>
auto Promptly(const std::string& fifo, Body body) {
  auto future = std::async(std::launch::async, body);
  if (future.wait_for(std::chrono::seconds(10)) != std::future_status::ready) {
    ADD_FAILURE() << "the decode has not returned in 10 s: it opened the FIFO";
    int fd = open(fifo.c_str(), O_WRONLY | O_NONBLOCK);
    if (fd >= 0) close(fd);
  }
  return future.get();
}

/// The cwd for the scope's lifetime.
class InDirectory {
 public:
  explicit InDirectory(const fs::path& dir) : saved_(fs::current_path()) { fs::current_path(dir); }
  ~InDirectory() { fs::current_path(saved_); }

 private:
  fs::path saved_;
};

TEST(ImagesTest, NothingUnderTheTexturesNameInTheWorkingDirectoryIsOpened) {
  TempDir dir;
  InDirectory cwd(dir.path());
  const std::string fifo = dir / "leak.tif";
  std::string tiff = Encode("tif");
  ASSERT_FALSE(tiff.empty());
  // Bytes of no format, bytes with a TIFF magic number and nothing behind it, and the
  // extension-named TGA path: each answered alike whatever lies at ./leak.tif.
  std::vector<std::string> inputs = {"not an image at all", std::string("II*\0\x08\0\0\0garbage", 15), std::string("MM\0*", 4),
                                     std::string(18, '\0')};
  for (const std::string& name : {std::string("leak.tif"), std::string("leak.tga"), std::string("./leak.tif")}) {
    for (const std::string& bytes : inputs) {
      std::vector<std::string> messages;
      for (int what = 0; what < 4; ++what) {
        fs::remove_all(fifo);
        fs::remove_all(dir / "leak.tga");
        if (what == 0) ASSERT_EQ(mkfifo(fifo.c_str(), 0600), 0);
        if (what == 0) ASSERT_EQ(mkfifo((dir / "leak.tga").c_str(), 0600), 0);
        if (what == 1) srdh::testing::WriteText(fifo, tiff), srdh::testing::WriteText(dir / "leak.tga", Encode("tga"));
        if (what == 2) fs::create_directory(fifo), fs::create_directory(dir / "leak.tga");
        auto t0 = std::chrono::steady_clock::now();
        absl::StatusOr<AlphaTexture> tex = Promptly(fifo, [&] { return Decode(name, bytes); });
        EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(5));
        ASSERT_FALSE(tex.ok()) << name << ": garbage decoded with " << what;
        EXPECT_EQ(tex.status().message().rfind(name + ": ", 0), 0u) << tex.status();
        messages.push_back(std::string(tex.status().message()));
      }
      for (int what = 1; what < 4; ++what)
        EXPECT_EQ(messages[what], messages[0]) << name << ": the message depends on what is at that path (" << what << ")";
    }
  }
  fs::remove_all(fifo);
  ASSERT_EQ(mkfifo(fifo.c_str(), 0600), 0);
  // And real bytes under that name decode, never looking at the FIFO.
  absl::StatusOr<AlphaTexture> ok = Promptly(fifo, [&] { return Decode("leak.tif", tiff); });
  EXPECT_TRUE(ok.ok()) << ok.status();
  fs::remove_all(fifo);
}

TEST(ImagesTest, FromTheRootDirectoryTheMessageSaysNothingOfWhatExists) {
  InDirectory cwd("/");
  std::string tiffish("II*\0\x08\0\0\0junk", 12);
  for (const std::string& bytes : {std::string("garbage bytes"), tiffish}) {
    absl::StatusOr<AlphaTexture> exists = Decode("etc/passwd", bytes);
    absl::StatusOr<AlphaTexture> missing = Decode("etc/no-such-file-here", bytes);
    ASSERT_FALSE(exists.ok());
    ASSERT_FALSE(missing.ok());
    std::string a(exists.status().message()), b(missing.status().message());
    EXPECT_EQ(a.substr(std::string("etc/passwd").size()), b.substr(std::string("etc/no-such-file-here").size()));
  }
}

}  // namespace
}  // namespace srdh

// Where tests find their inputs, and small helpers they share.
#pragma once

#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

namespace srdh::testing {

/// A required environment variable naming a directory; fails the test when absent, since
/// a test that skips its real inputs cannot fail.
inline std::string RequiredDir(const char* var) {
  const char* v = std::getenv(var);
  EXPECT_TRUE(v && std::filesystem::is_directory(v))
      << var << " must name a directory (run through ctest, which sets it; got '" << (v ? v : "") << "')";
  return v ? v : "";
}

/// Whether SRDH_SCENES names a directory: the third-party scenes, read when the tests run
/// (.ci/run sets it). Without them the tests that
/// need them skip; everything else runs on the bundled generated scenes.
inline bool HaveSharedScenes() {
  const char* v = std::getenv("SRDH_SCENES");
  return v && *v && std::filesystem::is_directory(v);
}

/// Says once per test binary why its shared-scene tests skip.
inline void NoteSharedScenesMissing() {
  static bool said = false;
  if (said) return;
  said = true;
  const char* v = std::getenv("SRDH_SCENES");
  std::fprintf(stderr, "skipping the tests that need the shared scenes: SRDH_SCENES %s\n",
               v && *v ? ("names no directory: " + std::string(v)).c_str() : "is not set");
}

inline std::string SharedScenes() { return RequiredDir("SRDH_SCENES"); }
inline std::string BundledScenes() { return RequiredDir("SRDH_BUNDLED_SCENES"); }

/// At the top of a test (or a fixture's SetUp) that needs the shared scenes.
#define SRDH_NEED_SHARED_SCENES()                                             \
  do {                                                                        \
    if (!::srdh::testing::HaveSharedScenes()) {                               \
      ::srdh::testing::NoteSharedScenesMissing();                             \
      GTEST_SKIP() << "needs the shared scenes (SRDH_SCENES)";                \
    }                                                                         \
  } while (0)

/// The shared scenes, by directory name.
inline const std::vector<std::string>& SharedSceneNames() {
  static const std::vector<std::string> names = {
      "balloon-gltf", "bedroom", "classroom", "living-room", "pine-tree-gltf",
      "sibenik", "sponza-dabrovic", "staircase", "stanford-bunny"};
  return names;
}

inline const std::vector<std::string>& BundledSceneNames() {
  static const std::vector<std::string> names = {"room", "room-tiny", "room-huge", "room-far",
                                                 "courtyard", "foliage"};
  return names;
}

inline bool IsBundledScene(const std::string& name) {
  for (const std::string& n : BundledSceneNames())
    if (n == name) return true;
  return false;
}

/// The shared scenes, then the bundled ones: for tests that run on every scene they find.
/// Without room-far: at its offset of 1e7 a float step is 1 unit, and 51 of its 4096 reference
/// rays (all of them flipped by a 1e-5 nudge) get another answer from our Moller-Trumbore
/// test than from Embree's robust mode, so the 1-in-1000 bound on ambiguous rays that these
/// tests hold does not apply; WideTest.BundledScenesAtEveryScale checks it against the binary
/// traversal instead.
inline std::vector<std::string> AllSceneNames() {
  std::vector<std::string> all = SharedSceneNames();
  for (const std::string& n : BundledSceneNames())
    if (n != "room-far") all.push_back(n);
  return all;
}

/// At the top of a test on scene `name`: skips when it is a shared scene and they are absent.
#define SRDH_NEED_SCENE(name)                                                 \
  do {                                                                        \
    if (!::srdh::testing::IsBundledScene(name)) SRDH_NEED_SHARED_SCENES();    \
  } while (0)

/// A fresh empty directory under the system temp dir, removed at destruction.
class TempDir {
 public:
  TempDir() {
    std::string tmpl = (std::filesystem::temp_directory_path() / "srdh-test-XXXXXX").string();
    path_ = mkdtemp(tmpl.data());
  }
  ~TempDir() { std::filesystem::remove_all(path_); }
  std::string operator/(const std::string& name) const { return (path_ / name).string(); }
  const std::filesystem::path& path() const { return path_; }

 private:
  std::filesystem::path path_;
};

inline void WriteText(const std::string& path, const std::string& text) {
  std::ofstream(path, std::ios::binary) << text;
}

inline std::string ReadText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

inline void WriteBytes(const std::string& path, const void* data, size_t size) {
  std::ofstream(path, std::ios::binary).write(static_cast<const char*>(data), size);
}

/// A command's exit status and its stdout and stderr, kept apart.
struct CommandResult {
  int code;  ///< the exit status; 128 + the signal when a signal ended it, as the shell says
  std::string out, err;
  std::string all() const { return out + err; }  ///< stdout, then stderr: for messages
};

/// GET `path` over HTTP/1.0 from 127.0.0.1:`port`: the whole response, headers included, or
/// empty when the connection or the request fails.
inline std::string HttpGet(int port, const std::string& path) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  if (fd < 0) return "";
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::string body;
  const std::string get = "GET " + path + " HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n";
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0 &&
      ::write(fd, get.data(), get.size()) == static_cast<ssize_t>(get.size())) {
    char buf[4096];
    for (ssize_t n; (n = ::read(fd, buf, sizeof buf)) > 0;) body.append(buf, static_cast<size_t>(n));
  }
  ::close(fd);
  return body;
}

/// Runs a shell command line (`sh -c`; all of it, when it has several commands, writes to the
/// captured stdout and stderr) and waits for it: the one way the tests run commands.
inline CommandResult Sh(const std::string& cmd) {
  TempDir d;
  int status = std::system(("{ " + cmd + "\n} >" + (d / "o") + " 2>" + (d / "e")).c_str());
  int code = status == -1 ? -1 : WIFEXITED(status) ? WEXITSTATUS(status) : WIFSIGNALED(status) ? 128 + WTERMSIG(status) : -1;
  return {code, ReadText(d / "o"), ReadText(d / "e")};
}

}  // namespace srdh::testing

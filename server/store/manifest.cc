#include "store/manifest.h"

#include <algorithm>
#include <atomic>
#include <cctype>
#include <filesystem>
#include <random>
#include <nlohmann/json.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/rays/ray_io.h"
#include "core/util/hash.h"

namespace srdh::service {
namespace fs = std::filesystem;
using nlohmann::json;

absl::StatusOr<Manifest> ParseManifest(const std::string& text, const std::string& id) {
  json m = json::parse(text, nullptr, false);
  // Every field is checked for its type: a manifest such as {"id":5,"files":[]} is skipped
  // with a message, never an uncaught exception at start-up.
  auto is_string = [&](const char* k) { return m.contains(k) && m[k].is_string(); };
  if (m.is_discarded() || !m.is_object() || !is_string("id") || !m.contains("files") || !m["files"].is_array() ||
      (m.contains("name") && !m["name"].is_string()) || (m.contains("main_file") && !m["main_file"].is_string()) ||
      (m.contains("precision") && !(m["precision"] == "fast" || m["precision"] == "robust")))
    return absl::DataLossError("manifest unreadable or malformed");
  if (m["id"].get<std::string>() != id) return absl::DataLossError("manifest names another scene id");
  Manifest out;
  out.name = m.value("name", "");
  out.main_file = m.value("main_file", "");
  if (m.contains("precision")) out.precision = m["precision"] == "robust" ? Precision::kRobust : Precision::kFast;
  if (m.contains("generation")) {
    if (!m["generation"].is_string() || m["generation"].get<std::string>().size() > 64) return absl::DataLossError("manifest: a malformed generation");
    out.generation = m["generation"].get<std::string>();
  }
  if (m.contains("first_version")) {
    if (!m["first_version"].is_number_unsigned() || m["first_version"].get<uint64_t>() == 0 || m["first_version"].get<uint64_t>() > (uint64_t{1} << 62))
      return absl::DataLossError("manifest: a malformed first_version");
    out.first_version = m["first_version"].get<uint64_t>();
  }
  for (const auto& f : m["files"]) {
    if (!f.is_object() || !f.contains("path") || !f["path"].is_string() || !f.contains("size") || !f["size"].is_number_unsigned() ||
        !SafeRelativePath(f["path"].get<std::string>()))
      return absl::DataLossError("manifest: a malformed file entry");
    out.files.push_back({f["path"].get<std::string>(), f["size"].get<uint64_t>()});
  }
  if (!out.main_file.empty() && !SafeRelativePath(out.main_file)) return absl::DataLossError("manifest: a malformed main_file");
  return out;
}

absl::StatusOr<Manifest> ReadManifest(const ScenePaths& scene, const std::string& id, FileStamp* stamp) {
  std::string path = scene.Manifest();
  if (stamp) *stamp = StampOf(path);
  auto text = ReadFileBytes(path);
  if (!text.ok()) return absl::DataLossError("no manifest (an upload that never finished)");
  return ParseManifest(std::string(text->begin(), text->end()), id);
}

std::string ManifestText(const std::string& id, const ManifestFields& m) {
  json manifest = {{"id", id}, {"name", m.name}, {"main_file", m.main_file}, {"files", json::array()},
                   {"generation", m.generation}, {"first_version", m.first_version}};
  if (m.precision) manifest["precision"] = *m.precision == Precision::kRobust ? "robust" : "fast";
  if (m.files)
    for (const StoredFile& f : *m.files) manifest["files"].push_back({{"path", f.path}, {"size", f.size}});
  return manifest.dump(2);
}

absl::StatusOr<std::string> WithPrecision(const std::string& text, std::optional<Precision> p) {
  json m = json::parse(text.begin(), text.end(), nullptr, false);
  if (m.is_discarded() || !m.is_object()) return absl::DataLossError("manifest unreadable");
  if (p) m["precision"] = *p == Precision::kRobust ? "robust" : "fast";
  else m.erase("precision");
  return m.dump(2);
}

std::string NewGeneration() {
  static std::atomic<uint64_t> counter{0};
  std::random_device rd;
  uint64_t x = (uint64_t{rd()} << 32 ^ rd()) + counter.fetch_add(1);
  return absl::StrFormat("%016x", SplitMix64(x));
}

void RecoverIdentity(const ScenePaths& scene, StoredIdentity* who) {
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes(scene.Manifest());
  if (!bytes.ok()) return;
  std::string text(bytes->begin(), bytes->end());
  auto field = [&](const char* key) -> std::string {
    size_t at = text.find(absl::StrCat("\"", key, "\""));
    if (at == std::string::npos) return "";
    at = text.find(':', at);
    if (at == std::string::npos) return "";
    size_t begin = text.find_first_not_of(" \t\n\"", at + 1), end = begin == std::string::npos ? begin : text.find_first_of("\",\n}", begin);
    return begin == std::string::npos || end == std::string::npos ? "" : text.substr(begin, end - begin);
  };
  std::string g = field("generation");
  if (!g.empty() && g.size() <= 64 && std::all_of(g.begin(), g.end(), [](char c) { return std::isxdigit(static_cast<unsigned char>(c)); }))
    who->generation = g;
  uint64_t v = 0;
  if (absl::SimpleAtoi(field("first_version"), &v) && v > 0 && v < (uint64_t{1} << 62)) who->first_version = v;
}

uint64_t TombstoneVersion(const StoreLayout& layout, const std::string& id) {
  absl::StatusOr<std::vector<uint8_t>> text = ReadFileBytes(layout.Tombstone(id));
  uint64_t v = 0;
  if (!text.ok() || !absl::SimpleAtoi(absl::StripAsciiWhitespace(std::string(text->begin(), text->end())), &v)) return 0;
  return std::min<uint64_t>(v, uint64_t{1} << 61);
}

absl::Status WriteTombstone(const StoreLayout& layout, const std::string& id, uint64_t version) {
  std::error_code ec;
  fs::create_directories(layout.Tombstones(), ec);
  return WriteTextAtomically(layout.Tombstone(id), absl::StrCat(version, "\n"));
}

void RemoveTombstone(const StoreLayout& layout, const std::string& id) {
  std::error_code ec;
  if (fs::remove(layout.Tombstone(id), ec)) SyncDir(layout.Tombstones());
}

}  // namespace srdh::service

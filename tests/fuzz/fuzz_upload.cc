// An UploadScene call: the input is a sequence of UploadSceneChunk messages (each a 2-byte
// length and its serialized bytes), run through the store the server uses, on a real data
// directory: header checks, staging writes, the hash, the loaders, the commit.
#include <unistd.h>

#include <filesystem>

#include "store/scene_store.h"
#include "srdh/v1/srdh.pb.h"

namespace {

srdh::service::SceneStore& Store() {
  static std::string dir = [] {
    std::string tmpl = (std::filesystem::temp_directory_path() / "srdh-fuzz-upload-XXXXXX").string();
    return std::string(mkdtemp(tmpl.data()));
  }();
  static srdh::service::SceneStore* store = [] {
    srdh::service::ServerLimits limits;
    limits.max_scene_bytes = 1 << 20;
    limits.memory_budget_bytes = 256ull << 20;
    limits.max_triangles = 1 << 20;
    limits.max_texture_texels = 1 << 20;
    auto* s = new srdh::service::SceneStore(dir, limits);
    (void)s->Open();
    return s;
  }();
  return *store;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  auto& store = Store();
  auto up = store.StartUpload();
  if (!up.ok()) return 0;
  bool first = true;
  absl::Status s;
  for (size_t at = 0; at + 2 <= size && s.ok();) {
    size_t len = data[at] | (data[at + 1] << 8);
    at += 2;
    if (len > size - at) len = size - at;
    srdh::v1::UploadSceneChunk chunk;
    if (!chunk.ParseFromArray(data + at, static_cast<int>(len))) return 0;
    at += len;
    if (first) {
      first = false;
      const auto& h = chunk.header();
      if (h.files_size() == 0 && !h.positions().empty()) {
        s = (*up)->BeginRaw(h.positions(), h.indices(), h.name());
      } else {
        std::vector<srdh::service::StoredFile> files;
        for (const auto& f : h.files()) files.push_back({f.path(), f.size()});
        s = (*up)->Begin(h.main_file(), std::move(files), h.name());
      }
    } else {
      s = (*up)->Append(chunk.data().path(), chunk.data().data());
    }
  }
  if (first || !s.ok()) return 0;
  bool already = false;
  auto entry = store.Commit(std::move(*up), &already);
  if (entry.ok() && !already) (void)store.Delete((*entry)->id());
  return 0;
}

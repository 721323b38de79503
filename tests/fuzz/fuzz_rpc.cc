// Request decoding of each unary rpc: the first byte picks the rpc, the rest is parsed as
// its request message and handed to the real handler of an in-process SrdhService (no
// network), over a store holding one small scene.
#include <unistd.h>

#include <google/protobuf/stubs/logging.h>

#include <filesystem>

#include "rebuild/rebuild.h"
#include "rebuild/rebuild_stats.h"
#include "store/scene_store.h"
#include "rpc/srdh_service.h"

namespace {

struct World {
  std::string dir;
  srdh::service::SceneStore* store;
  srdh::service::RebuildManager* rebuilds;
  srdh::service::StatsReporter* stats;
  srdh::service::SrdhService* service;
  std::string scene_id;
};

World& Get() {
  static World w = [] {
    World w;
    google::protobuf::SetLogHandler(nullptr);  // invalid UTF-8 in string fields is logged by protobuf, not an error
    std::string tmpl = (std::filesystem::temp_directory_path() / "srdh-fuzz-rpc-XXXXXX").string();
    w.dir = mkdtemp(tmpl.data());
    srdh::service::ServerLimits limits;
    limits.max_rays_per_batch = 4096;
    w.store = new srdh::service::SceneStore(w.dir, limits);
    (void)w.store->Open();
    w.rebuilds = new srdh::service::RebuildManager(*w.store, {.workers = 1, .build_threads = 1});
    w.stats = new srdh::service::StatsReporter();
    srdh::service::AddStoreStats(*w.stats, *w.store, *w.rebuilds);
    w.service = new srdh::service::SrdhService(*w.store, *w.rebuilds, *w.stats, {.threads = 1, .learning = {.rebuild = {.auto_rebuild = false}}});
    // Two triangles of a unit quad.
    float pos[12] = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0};
    uint32_t idx[6] = {0, 1, 2, 0, 2, 3};
    auto up = w.store->StartUpload();
    (void)(*up)->BeginRaw(std::string(reinterpret_cast<char*>(pos), sizeof(pos)), std::string(reinterpret_cast<char*>(idx), sizeof(idx)), "quad");
    bool already;
    w.scene_id = (*w.store->Commit(std::move(*up), &already))->id();
    return w;
  }();
  return w;
}

template <class Request, class Response, class Handler>
void Call(const uint8_t* data, size_t size, Handler handler, bool pin_scene) {
  Request req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return;
  if constexpr (requires { req.set_scene_id(""); }) {
    if (pin_scene && !req.scene_id().empty()) req.set_scene_id(Get().scene_id);
  }
  Response resp;
  grpc::ServerContext ctx;
  (void)(Get().service->*handler)(&ctx, &req, &resp);
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  using S = srdh::service::SrdhService;
  namespace v1 = srdh::v1;
  // Odd selectors keep the fuzzer's scene id; even ones aim at the stored scene.
  bool pin = data[0] % 2 == 0;
  ++data, --size;
  switch (data[-1] / 2 % 5) {
    case 0: Call<v1::OccludedRequest, v1::OccludedResponse>(data, size, &S::Occluded, pin); break;
    case 1: Call<v1::IntersectRequest, v1::IntersectResponse>(data, size, &S::Intersect, pin); break;
    case 2: Call<v1::GetSceneRequest, v1::SceneInfo>(data, size, &S::GetScene, pin); break;
    case 3: Call<v1::GetStatsRequest, v1::GetStatsResponse>(data, size, &S::GetStats, pin); break;
    case 4: {
      Call<v1::RebuildRequest, v1::RebuildResponse>(data, size, &S::Rebuild, pin);
      // The rebuild runs on the manager's thread: waited for here, so that none is still
      // running when the fuzzer exits (OpenSSL's exit handler would pull the digest's lock from
      // under it; the service is never destroyed, as a fuzz target's world is not).
      for (int i = 0; i < 2000; ++i) {
        std::optional<srdh::service::JobStatus> j = Get().rebuilds->Latest(Get().scene_id);
        if (!j || j->Final()) break;
        usleep(1000);
      }
      break;
    }
  }
  return 0;
}

#include "engine/snapshot.h"

#include <chrono>
#include <cstdio>
#include <filesystem>

#include "core/bvh/sah_builder.h"
#include "core/bvh/tree_file.h"
#include "core/util/timer.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"

namespace srdh::service {
namespace fs = std::filesystem;

absl::StatusOr<std::shared_ptr<SceneSnapshot>> WithStoredTree(const SceneSnapshot& base, const std::string& path, const std::string& id,
                                                              std::span<const Ray> rays) {
  absl::StatusOr<StoredTree> stored = ReadTreeFile(path, *base.scene, id);
  if (!stored.ok()) return stored.status();
  absl::StatusOr<WideTree> srdh_wide = WideTree::BuildForRays(stored->bvh, Kernel::kStored, *base.scene, rays);
  if (!srdh_wide.ok()) return srdh_wide.status();
  SrdhTrees trees{std::move(stored->bvh), std::move(*srdh_wide), stored->sah_kernel, std::nullopt};
  if (stored->sah_kernel != base.sah_kernel || !base.sah_wide) {  // the SAH tree answers under the order its rebuild chose
    absl::StatusOr<WideTree> sah_wide = WideTree::Build(*base.sah, stored->sah_kernel);
    if (!sah_wide.ok()) return sah_wide.status();
    trees.sah_wide = std::move(*sah_wide);
  }
  std::shared_ptr<SceneSnapshot> next = WithSrdhTree(base, std::move(trees), stored->version);
  return next;
}

absl::StatusOr<std::shared_ptr<SceneSnapshot>> MakeFirstSnapshot(std::shared_ptr<const Scene> scene, const std::string& path,
                                                                  const std::string& id, const LoadCancel& cancelled, uint64_t version) {
  auto stopped = [&] { return cancelled && cancelled(); };
  auto snap = std::make_shared<SceneSnapshot>();
  double ms = 0;
  // The stored SAH tree is read when it is there and sound; a missing or damaged one is
  // built, and written for the next load (any replica's).
  absl::StatusOr<Bvh> sah = absl::NotFoundError("no stored SAH tree");
  if (!path.empty() && fs::exists(path)) {
    auto t0 = std::chrono::steady_clock::now();
    absl::StatusOr<StoredTree> stored = ReadTreeFile(path, *scene, id);
    if (stored.ok()) {
      sah = std::move(stored->bvh);
      ms = MsSince(t0);
    } else {
      std::fprintf(stderr, "srdh-server: scene %s: stored SAH tree not used (built instead): %s\n", id.c_str(), std::string(stored.status().message()).c_str());
    }
  }
  if (!sah.ok()) {
    sah = BuildSahBvh(*scene, {}, &ms);
    if (!sah.ok()) return sah.status();
    if (!path.empty())
      if (absl::Status w = WriteTreeFile(path, *sah, 1, Kernel::kFrontToBack, id); !w.ok())
        std::fprintf(stderr, "srdh-server: scene %s: SAH tree not stored: %s\n", id.c_str(), std::string(w.message()).c_str());
  }
  if (stopped()) return absl::CancelledError("load cancelled");
  snap->sah = std::make_shared<const Bvh>(std::move(*sah));
  // Robust, as it answers; rays Embree is not given (far or degenerate) go to the SAH tree,
  // which the budget already counts.
  absl::StatusOr<std::unique_ptr<EmbreeScene>> embree =
      EmbreeScene::Create(*scene, {.robust = true, .context_filter = true, .precision = Precision::kRobust, .reference = snap->sah});
  if (!embree.ok()) return embree.status();
  if (stopped()) return absl::CancelledError("load cancelled");
  snap->scene = std::move(scene);
  absl::StatusOr<WideTree> wide = WideTree::Build(*snap->sah, snap->sah_kernel);
  if (!wide.ok()) return wide.status();
  snap->sah_wide = std::make_shared<const WideTree>(std::move(*wide));
  snap->embree = std::shared_ptr<const EmbreeScene>(std::move(*embree));
  snap->sah_build_ms = ms;
  SetVersion(*snap, version);
  return snap;
}

uint64_t EstimateFirstSnapshotBytes(const Scene& scene) {
  // A binary tree of n triangles has at most 2n - 1 nodes of 32 bytes plus a 4-byte index
  // per triangle; Embree's tree and its copy of the vertices are counted at about as much.
  uint64_t n = scene.TriangleCount();
  // The wide SAH tree adds about 1.5 times the binary one (its packs hold 4 triangles each).
  return scene.MemoryBytes() + 2 * (n * 64 + n * 4) + n * 96 + scene.positions.size() * 16;
}

uint64_t SnapshotBytes(const SceneSnapshot& s) {
  return s.scene->MemoryBytes() + TreeBytes(s);
}

}  // namespace srdh::service

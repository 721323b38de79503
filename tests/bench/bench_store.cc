// srdh-bench-store: where a cold scene's load goes, phase by phase, and whether a stored SAH
// tree would load faster than it builds. For each scene, medians of R runs of what a replica
// does when it loads a stored scene: hash its files (SHA-256, as the store checks them), parse
// them, build the SAH tree, build Embree's scene, collapse the SAH tree to the wide layout;
// and, against the SAH build, reading the same tree back from a tree file (checksum, structure
// and box validation, leaf triangles from the scene), as a stored SRDH tree is read. Against
// the wide collapse, the SHA-256 of the wide tree's own bytes: the least a stored wide layout
// would cost to check, before reading it from the store.
#include <CLI/CLI.hpp>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <vector>

#include "bench_util.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/tree_file.h"
#include "core/bvh/wide.h"
#include "core/embree/embree_scene.h"
#include "core/rays/ray_io.h"
#include "core/scene/loaders.h"
#include "core/trace/trace.h"
#include "core/util/sha256.h"

namespace fs = std::filesystem;
using namespace srdh;

namespace {
double Ms(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}
}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-store: a cold scene's load, phase by phase, and a stored SAH tree's read against its build."};
  std::vector<std::string> scenes;
  int repeats = 3;
  app.add_option("scenes", scenes, "scene directories")->required();
  app.add_option("--repeats", repeats, "runs per scene (medians)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  std::string tmp = (fs::temp_directory_path() / ("srdh-bench-store-" + std::to_string(getpid()) + ".tree")).string();
  std::printf("| scene | triangles | files MB | hash | parse | SAH build | Embree build | SAH tree read | read/build | wide collapse | wide MB | wide bytes' SHA-256 |\n"
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  for (const std::string& dir : scenes) {
    std::vector<double> hash, parse, sah, embree, wide, read, wide_hash;
    uint64_t wide_bytes = 0;
    uint64_t bytes = 0, tris = 0;
    for (int r = 0; r < repeats; ++r) {
      auto t = std::chrono::steady_clock::now();
      bytes = 0;
      for (const auto& f : fs::recursive_directory_iterator(dir)) {
        if (!f.is_regular_file()) continue;
        auto b = ReadFileBytes(f.path().string());
        if (!b.ok()) continue;
        Sha256 h;
        h.Update(b->data(), b->size());
        (void)h.HexDigest();
        bytes += b->size();
      }
      hash.push_back(Ms(t));
      t = std::chrono::steady_clock::now();
      absl::StatusOr<Scene> scene = LoadScene(dir);
      if (!scene.ok()) {
        std::fprintf(stderr, "srdh-bench-store: %s: %s\n", dir.c_str(), std::string(scene.status().message()).c_str());
        return 1;
      }
      parse.push_back(Ms(t));
      tris = scene->TriangleCount();
      t = std::chrono::steady_clock::now();
      Bvh bvh = *BuildSahBvh(*scene);
      sah.push_back(Ms(t));
      t = std::chrono::steady_clock::now();
      auto e = EmbreeScene::Create(*scene, {.robust = true, .context_filter = true});
      embree.push_back(Ms(t));
      t = std::chrono::steady_clock::now();
      auto w = WideTree::Build(bvh, Kernel::kFrontToBack);
      wide.push_back(Ms(t));
      t = std::chrono::steady_clock::now();
      {
        Sha256 h;
        if (w->w8) h.Update(w->w8->nodes.data(), w->w8->nodes.size() * sizeof(w->w8->nodes[0])), h.Update(w->w8->packs.data(), w->w8->packs.size() * sizeof(TrianglePack));
        if (w->w4) h.Update(w->w4->nodes.data(), w->w4->nodes.size() * sizeof(w->w4->nodes[0])), h.Update(w->w4->packs.data(), w->w4->packs.size() * sizeof(TrianglePack));
        (void)h.HexDigest();
      }
      wide_hash.push_back(Ms(t));
      wide_bytes = w->MemoryBytes();
      if (!WriteTreeFile(tmp, bvh, 1, Kernel::kFrontToBack, std::string(64, 'b')).ok()) return 1;
      t = std::chrono::steady_clock::now();
      absl::StatusOr<StoredTree> back = ReadTreeFile(tmp, *scene, std::string(64, 'b'));
      read.push_back(Ms(t));
      if (!back.ok()) {
        std::fprintf(stderr, "srdh-bench-store: read back: %s\n", std::string(back.status().message()).c_str());
        return 1;
      }
    }
    fs::remove(tmp);
    double rb = bench::Median(read) / bench::Median(sah);
    std::printf("| %s | %llu | %.1f | %.0f ms | %.0f ms | %.0f ms | %.0f ms | %.0f ms | %.2fx | %.0f ms | %.1f | %.0f ms |\n",
                fs::path(dir).filename().c_str(), (unsigned long long)tris, bytes / 1e6, bench::Median(hash), bench::Median(parse),
                bench::Median(sah), bench::Median(embree), bench::Median(read), rb, bench::Median(wide), wide_bytes / 1e6, bench::Median(wide_hash));
  }
  return 0;
}

// srdh-bench-wide: our traversals against Embree's. Per scene and view resolution, on the same
// shadow rays and in one run: binary SAH (best fixed order), binary SRDH (16x16 ray set), wide
// SAH and wide SRDH (4 and 8 wide) one ray at a time and as streams, Embree's
// rtcOccluded1/16/1M as the service runs them and plain rtcOccluded1M; one thread (and two);
// memory per tree and build time of the wide trees. Medians of --repeats, interleaved so that
// machine noise hits every variant alike. Prints markdown. --explore times chosen variants
// (any stream settings) with their exact counters.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <map>
#include <string>
#include <vector>

#include "absl/strings/str_format.h"
#include "bench_util.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>
#include "core/device/embree_device.h"

#include <embree3/rtcore.h>
#include <chrono>
#include <ctime>

namespace {

using namespace srdh;
using bench::Median;

const char* kVariants[] = {"bin-sah", "bin-srdh", "w4-sah", "w8-sah", "w4-srdh", "w8-srdh", "w8-sah-stream", "w4-srdh-stream",
                           "w8-srdh-stream", "e1", "e16", "e1m", "e1m-raw"};
const char* kOurs[] = {"w4-sah", "w8-sah", "w4-srdh", "w8-srdh", "w8-sah-stream", "w4-srdh-stream", "w8-srdh-stream"};

struct Row {
  std::string name;
  int res = 0;
  size_t rays = 0, triangles = 0;
  double occluded = 0;
  std::string sah_kernel;
  std::map<std::string, double> mrays;    // one thread
  std::map<std::string, double> mrays2;   // two threads
  std::map<std::string, double> mib;
  std::map<std::string, double> build_ms;
  double steps_sah = 0, steps_srdh = 0;  ///< binary steps per ray (the paper's measure)
  WideCounters w8_sah, w8_srdh;          ///< wide work, totals
};

/// Embree as a renderer calls it in-process, with nothing of ours around it: a plain scene of
/// the triangles (no filter functions: alpha masks are not applied), rays copied straight into
/// RTCRay, rtcOccluded1M with the incoherent flag, 256 rays per call. Embree's own convention
/// at the ends of [tmin, tmax] and at edges; the fastest Embree there is for these rays.
struct RawEmbree {
  RTCDevice device = nullptr;
  RTCScene scene = nullptr;
  ~RawEmbree() {
    if (scene) rtcReleaseScene(scene);
    if (device) rtcReleaseDevice(device);
  }
  bool Create(const Scene& s, const std::string& isa) {
    std::string config = isa.empty() ? "" : "isa=" + isa;
    device = rtcNewDevice(config.empty() ? nullptr : config.c_str());
    if (!device) return false;
    scene = rtcNewScene(device);
    RTCGeometry g = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
    float* v = static_cast<float*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), s.positions.size()));
    for (size_t i = 0; i < s.positions.size(); ++i) v[3 * i] = s.positions[i].x, v[3 * i + 1] = s.positions[i].y, v[3 * i + 2] = s.positions[i].z;
    unsigned* idx = static_cast<unsigned*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), s.TriangleCount()));
    for (size_t i = 0; i < s.indices.size(); ++i) idx[i] = s.indices[i];
    rtcCommitGeometry(g);
    rtcAttachGeometry(scene, g);
    rtcReleaseGeometry(g);
    rtcCommitScene(scene);
    return rtcGetDeviceError(device) == RTC_ERROR_NONE;
  }
  // Out of line, so that a profile (callgrind's inclusive counts) names it.
  [[gnu::noinline]] void Occluded(std::span<const Ray> rays, uint8_t* occ, bool coherent = false, bool single = false) const {
    FlushToZeroScope ftz;
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = coherent ? RTC_INTERSECT_CONTEXT_FLAG_COHERENT : RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT;
    if (single) {
      for (size_t i = 0; i < rays.size(); ++i) {
        const Ray& r = rays[i];
        RTCRay q{r.org.x, r.org.y, r.org.z, r.tmin, r.dir.x, r.dir.y, r.dir.z, 0, r.tmax, 0xffffffffu, 0, 0};
        rtcOccluded1(scene, &ctx, &q);
        occ[i] = q.tfar < 0;
      }
      return;
    }
    constexpr size_t kChunk = 256;
    RTCRay buf[kChunk];
    for (size_t base = 0; base < rays.size(); base += kChunk) {
      const size_t n = std::min(kChunk, rays.size() - base);
      for (size_t k = 0; k < n; ++k) {
        const Ray& r = rays[base + k];
        buf[k] = RTCRay{r.org.x, r.org.y, r.org.z, r.tmin, r.dir.x, r.dir.y, r.dir.z, 0, r.tmax, 0xffffffffu, 0, 0};
      }
      rtcOccluded1M(scene, &ctx, buf, static_cast<unsigned>(n), sizeof(RTCRay));
      for (size_t k = 0; k < n; ++k) occ[base + k] = buf[k].tfar < 0;
    }
  }
};

struct Trees {
  Scene scene;
  Bvh sah, srdh;
  Kernel sah_kernel;
  Wide4Bvh w4_sah, w4_srdh;
  Wide8Bvh w8_sah, w8_srdh;
  Wide8Bvh w8_rays;  ///< the SRDH tree collapsed for the 16x16 rays (CollapseBvhForRays): w8-srdh-rays[-stream]
  std::unique_ptr<EmbreeScene> embree;
  RawEmbree raw;
  double sah_ms = 0, srdh_ms = 0;
};

std::string embree_isa;  ///< --embree-isa

/// A stream variant's name: w4|w8 - sah|srdh - s<width> - c<cache>, e.g. w8-srdh-s32-c4.
bool ParseStream(const std::string& v, int* width, bool* srdh_tree, StreamParams* p) {
  if (v.size() > 7 && v.substr(v.size() - 7) == "-stream") {  // the defaults
    *width = v[1] - '0';
    *srdh_tree = v.find("srdh") != std::string::npos;
    *p = StreamParams{};
    return true;
  }
  int w = 0, s = 0, c = 0, one = 0, hot = 0;
  char tree[8] = {};
  int got = std::sscanf(v.c_str(), "w%d-%4[a-z]-s%d-c%d-o%d-h%d", &w, tree, &s, &c, &one, &hot);
  if (got < 4) return false;
  *width = w;
  *srdh_tree = std::string(tree) == "srdh";
  *p = {.width = s, .cache = c, .single_below = got >= 5 ? one : 0, .hot = got >= 6 ? hot : 0};
  return true;
}

bool cpu_time = false;  ///< --cpu-time

/// The calling thread's CPU time, seconds.
double ThreadCpuSeconds() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

double Time(const Trees& t, const std::string& v, std::span<const Ray> rays, int threads, uint8_t* occ,
            StreamCounters* counted = nullptr) {
  const double cpu0 = ThreadCpuSeconds();
  TraceStats s;
  TraceOptions o{.threads = threads};
  int width = 0;
  bool srdh_tree = false;
  StreamParams sp;
  if (v == "w8-srdh-rays" || v == "w8-srdh-rays-stream") {
    if (v == "w8-srdh-rays") s = TraceOccluded(t.w8_rays, t.scene, rays, o, occ);
    else o.stream = StreamParams{}, s = TraceOccludedStream(t.w8_rays, t.scene, rays, o, occ, counted);
  } else if (ParseStream(v, &width, &srdh_tree, &sp)) {
    o.stream = sp;
    if (width == 4) s = TraceOccludedStream(srdh_tree ? t.w4_srdh : t.w4_sah, t.scene, rays, o, occ, counted);
    else s = TraceOccludedStream(srdh_tree ? t.w8_srdh : t.w8_sah, t.scene, rays, o, occ, counted);
  } else if (v == "e1m-raw" || v == "e1m-raw-coherent" || v == "e1-raw") {
    auto start = std::chrono::steady_clock::now();
    const bool coherent = v == "e1m-raw-coherent", single = v == "e1-raw";
    if (threads == 1) {
      t.raw.Occluded(rays, occ, coherent, single);
    } else {
      tbb::task_arena arena(threads);
      arena.execute([&] {
        tbb::parallel_for(tbb::blocked_range<size_t>(0, rays.size(), 16384), [&](const tbb::blocked_range<size_t>& r) {
          t.raw.Occluded(rays.subspan(r.begin(), r.size()), occ + r.begin(), coherent, single);
        });
      });
    }
    s.rays = rays.size();
    s.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  } else if (v == "bin-sah") o.kernel = t.sah_kernel, s = TraceOccluded(t.sah, t.scene, rays, o, occ);
  else if (v == "bin-srdh") o.kernel = Kernel::kStored, s = TraceOccluded(t.srdh, t.scene, rays, o, occ);
  else if (v == "w4-sah") s = TraceOccluded(t.w4_sah, t.scene, rays, o, occ);
  else if (v == "w8-sah") s = TraceOccluded(t.w8_sah, t.scene, rays, o, occ);
  else if (v == "w4-srdh") s = TraceOccluded(t.w4_srdh, t.scene, rays, o, occ);
  else if (v == "w8-srdh") s = TraceOccluded(t.w8_srdh, t.scene, rays, o, occ);
  else if (v == "e1") s = TraceOccludedEmbree(*t.embree, rays, EmbreeVariant::kOccluded1, threads, occ);
  else if (v == "e16") s = TraceOccludedEmbree(*t.embree, rays, EmbreeVariant::kOccluded16, threads, occ);
  else s = TraceOccludedEmbree(*t.embree, rays, EmbreeVariant::kOccluded1M, threads, occ);
  // One thread runs on this one (ParallelChunks and RawEmbree run a single thread inline).
  if (cpu_time && threads == 1) return s.rays / (ThreadCpuSeconds() - cpu0) / 1e6;
  return s.rays / s.seconds / 1e6;
}

bool Prepare(const std::string& dir, Trees* t, View* view) {
  absl::StatusOr<Scene> scene = LoadScene(dir);
  if (!scene.ok()) return std::fprintf(stderr, "%s\n", std::string(scene.status().message()).c_str()), false;
  t->scene = std::move(*scene);
  absl::StatusOr<View> v = LoadView(dir + "/view.json");
  if (!v.ok()) return std::fprintf(stderr, "%s\n", std::string(v.status().message()).c_str()), false;
  *view = *v;
  t->sah = *BuildSahBvh(t->scene, {}, &t->sah_ms);
  // The SRDH tree from a 16x16 pre-render, as a renderer would give the service.
  RaySet set;
  set.rays = GenerateShadowRays(t->scene, t->sah, *view, {.resolution = 16, .seed = 7})->rays;
  auto filtered = *EmbreeScene::Create(t->scene, {.robust = true, .context_filter = true});
  set.hits = *AllHitsEmbree(*filtered, set.rays);
  SrdhBuildOptions bo;
  t->sah_kernel = bo.fallback_kernel = BestSahKernel(t->sah, t->scene, set.rays);
  SrdhBuildStats st;
  t->srdh = *BuildSrdhBvh(t->scene, set, bo, &st);
  t->srdh_ms = st.build_ms;
  t->w4_sah = *CollapseBvh<4>(t->sah, t->sah_kernel);
  t->w8_sah = *CollapseBvh<8>(t->sah, t->sah_kernel);
  t->w4_srdh = *CollapseBvh<4>(t->srdh, Kernel::kStored);
  t->w8_srdh = *CollapseBvh<8>(t->srdh, Kernel::kStored);
  t->w8_rays = *CollapseBvhForRays<8>(t->srdh, Kernel::kStored, t->scene, set.rays);
  // The learned test-first sets, from the same 16x16 ray set.
  LearnOccluders(t->w4_sah, t->scene, set.rays, kMaxHotLeaves);
  LearnOccluders(t->w8_sah, t->scene, set.rays, kMaxHotLeaves);
  LearnOccluders(t->w4_srdh, t->scene, set.rays, kMaxHotLeaves);
  LearnOccluders(t->w8_srdh, t->scene, set.rays, kMaxHotLeaves);
  LearnOccluders(t->w8_rays, t->scene, set.rays, kMaxHotLeaves);
  std::fprintf(stderr, "srdh-bench-wide: learned sets: %.1f%% of the %llu training rays stopped first by one of them (wide8 SRDH)\n",
               100.0 * t->w8_srdh.hot_stopped / std::max<uint64_t>(1, t->w8_srdh.hot_rays), (unsigned long long)t->w8_srdh.hot_rays);
  t->embree = *EmbreeScene::Create(t->scene);
  if (!t->raw.Create(t->scene, embree_isa)) return std::fprintf(stderr, "srdh-bench-wide: Embree (isa=%s) failed\n", embree_isa.c_str()), false;
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-wide: wide and binary trees (SAH best order, SRDH from a 16x16 ray set), one ray at a time\n"
               "and as octant ray streams, against Embree's rtcOccluded1/16/1M (the service's Embree path) and plain\n"
               "rtcOccluded1M on the same view shadow rays, one and two threads, with memory and build times. Every\n"
               "scene directory with a view.json under --scenes. Prints markdown.\n"
               "Example: srdh-bench-wide --scenes $SRDH_SCENES --only bedroom --res 1024 --explore e1m e1m-raw w8-srdh w8-srdh-s64-c4-o2"};
  std::vector<std::string> scene_roots;
  std::string only, simd = "auto";
  std::vector<int> resolutions = {256, 1024};
  int repeats = 5;
  bool two_threads = true;
  app.add_option("--scenes", scene_roots, "directories of scene directories")->required();
  app.add_option("--only", only, "one scene directory name");
  app.add_option("--res", resolutions, "view resolutions")->capture_default_str();
  app.add_option("--repeats", repeats, "timed runs per figure (the median is reported)")->capture_default_str();
  app.add_option("--simd", simd, "SIMD path of the wide kernels: auto, sse2, avx2, avx512")->capture_default_str();
  app.add_flag("!--no-two-threads", two_threads, "skip the two-thread column");
  app.add_flag("--cpu-time", cpu_time, "one-thread figures by this thread's CPU time instead of wall-clock: on a machine shared\n"
               "with other jobs the time it is preempted is left out (caches shared with them still count)");
  app.add_option("--embree-isa", embree_isa, "ISA of the plain Embree device (rtcNewDevice(\"isa=...\")): sse2, sse4.2, avx, avx2, avx512; empty: Embree's best");
  std::vector<std::string> explore;
  std::vector<int> explore_threads = {1};
  app.add_option("--explore-threads", explore_threads, "threads for --explore (each a run of its own)")->capture_default_str();
  app.add_option("--explore", explore,
                 "only time these variants against rtcOccluded1M (--explore-threads) and print one table with the stream\n"
                 "counters. Names: bin-sah, bin-srdh, w4-sah, w8-sah, w4-srdh, w8-srdh, w8-srdh-rays (collapsed for the rays; one ray at a time), w8-srdh-stream, w8-srdh-rays-stream\n"
                 "(the stream defaults), e1, e16, e1m (the service's Embree), e1m-raw, e1m-raw-coherent, e1-raw (plain\n"
                 "Embree); any stream setting as w4|w8-sah|srdh-s<width>-c<cache>[-o<single below>[-h<learned>]],\n"
                 "e.g. w8-srdh-s64-c4-o2-h4 (groups of 64, 4 cached occluders per octant, rays go on alone at nodes 2\n"
                 "or fewer reach, 4 learned leaves per octant)");
  CLI11_PARSE(app, argc, argv);
  if (absl::Status s = ForceSimdPath(simd); !s.ok()) return std::fprintf(stderr, "srdh-bench-wide: %s\n", std::string(s.message()).c_str()), 2;
  std::vector<std::string> dirs;
  for (const std::string& root : scene_roots)
    for (const auto& e : std::filesystem::directory_iterator(root))
      if (e.is_directory() && std::filesystem::exists(e.path() / "view.json") && (only.empty() || e.path().filename() == only))
        dirs.push_back(e.path().string());
  std::sort(dirs.begin(), dirs.end(), [](const std::string& a, const std::string& b) {
    return std::filesystem::path(a).filename() < std::filesystem::path(b).filename();
  });
  std::fprintf(stderr, "srdh-bench-wide: %s\n", SimdSummary().c_str());
  std::vector<Row> rows;
  for (const std::string& d : dirs) {
    std::string name = std::filesystem::path(d).filename().string();
    std::fprintf(stderr, "srdh-bench-wide: %s: building\n", name.c_str());
    Trees t;
    View view;
    if (!Prepare(d, &t, &view)) continue;
    if (!explore.empty()) {
      for (int res : resolutions) {
       for (int threads : explore_threads) {
        ShadowRaySet set = *GenerateShadowRays(t.scene, t.sah, view, {.resolution = res});
        std::vector<uint8_t> occ(set.rays.size()), ref(set.rays.size());
        Time(t, "e1m", set.rays, 1, ref.data());
        std::map<std::string, std::vector<double>> runs;
        for (int i = 0; i < repeats; ++i)
          for (const std::string& v : explore) {
            runs[v].push_back(Time(t, v, set.rays, threads, occ.data()));
            if (v != "e1m" && v.rfind("e1", 0) != 0 && occ != ref) {
              size_t differ = 0;
              for (size_t k = 0; k < occ.size(); ++k) differ += occ[k] != ref[k];
              std::fprintf(stderr, "srdh-bench-wide: %s %s: %zu answers differ from rtcOccluded1M\n", name.c_str(), v.c_str(), differ);
            }
          }
        double e = Median(runs["e1m"]);
        std::printf("| %s | %d | %d | rtcOccluded1M | %.2f | 1.00 | |\n", name.c_str(), res, threads, e);
        for (const std::string& v : explore) {
          if (v == "e1m") continue;
          std::string extra;
          StreamCounters sc;
          int w;
          bool b;
          StreamParams sp;
          if (ParseStream(v, &w, &b, &sp)) {
            Time(t, v, set.rays, 1, occ.data(), &sc);
            double n = std::max<size_t>(1, set.rays.size());
            extra = absl::StrFormat("rays %zu, nodes/ray %.2f, group nodes/ray %.3f, leaves/ray %.2f, triangles/ray %.2f, group leaves/ray %.3f, cache hits %.1f%% of rays, cache boxes/ray %.2f, cache leaves/ray %.2f, learned-set hits %.1f%%, occluded %.1f%%",
                                    set.rays.size(), sc.wide.nodes_visited / n, sc.group_nodes / n, sc.wide.leaves_visited / n, sc.wide.triangles_tested / n, sc.group_leaves / n, 100.0 * sc.cache_hits / n,
                                    sc.cache_boxes / n, sc.cache_leaves / n, 100.0 * sc.hot_hits / n, 100.0 * sc.occluded / n);
          }
          double m = Median(runs[v]);
          std::printf("| %s | %d | %d | %s | %.2f | %.2f | %s |\n", name.c_str(), res, threads, v.c_str(), m, m / e, extra.c_str());
        }
        std::fflush(stdout);
       }
      }
      continue;
    }
    for (int res : resolutions) {
      Row row;
      row.name = name;
      row.res = res;
      row.triangles = t.scene.TriangleCount();
      row.sah_kernel = std::string(KernelName(t.sah_kernel));
      ShadowRaySet set = *GenerateShadowRays(t.scene, t.sah, view, {.resolution = res});
      row.rays = set.rays.size();
      std::vector<uint8_t> occ(set.rays.size()), ref(set.rays.size());
      Time(t, "e1m", set.rays, 1, ref.data());
      for (uint8_t o : ref) row.occluded += o;
      row.occluded /= std::max<size_t>(1, ref.size());
      std::fprintf(stderr, "srdh-bench-wide: %s %dx%d: %zu rays\n", name.c_str(), res, res, set.rays.size());
      for (int threads : two_threads ? std::vector<int>{1, 2} : std::vector<int>{1}) {
        std::map<std::string, std::vector<double>> runs;
        for (int i = 0; i < repeats; ++i)
          for (const char* v : kVariants) {
            runs[v].push_back(Time(t, v, set.rays, threads, occ.data()));
            if (std::string(v) != "e1m-raw" && occ != ref) {
              size_t differ = 0;
              for (size_t k = 0; k < occ.size(); ++k) differ += occ[k] != ref[k];
              if (differ > occ.size() / 1000) std::fprintf(stderr, "srdh-bench-wide: %s %s: %zu answers differ from rtcOccluded1M\n", name.c_str(), v, differ);
            }
          }
        for (auto& [v, r] : runs) (threads == 1 ? row.mrays : row.mrays2)[v] = Median(r);
      }
      {
        TraceStats a = TraceOccluded(t.sah, t.scene, set.rays, {.kernel = t.sah_kernel}, occ.data());
        TraceStats b = TraceOccluded(t.srdh, t.scene, set.rays, {.kernel = Kernel::kStored}, occ.data());
        row.steps_sah = double(a.counters.traversal_steps) / row.rays;
        row.steps_srdh = double(b.counters.traversal_steps) / row.rays;
        TraceOccluded(t.w8_sah, t.scene, set.rays, {}, occ.data(), &row.w8_sah);
        TraceOccluded(t.w8_srdh, t.scene, set.rays, {}, occ.data(), &row.w8_srdh);
      }
      row.mib = {{"bin-sah", t.sah.MemoryBytes() / 1048576.0}, {"bin-srdh", t.srdh.MemoryBytes() / 1048576.0},
                 {"w4-sah", t.w4_sah.MemoryBytes() / 1048576.0}, {"w8-sah", t.w8_sah.MemoryBytes() / 1048576.0},
                 {"w4-srdh", t.w4_srdh.MemoryBytes() / 1048576.0}, {"w8-srdh", t.w8_srdh.MemoryBytes() / 1048576.0}};
      row.build_ms = {{"sah", t.sah_ms}, {"srdh", t.srdh_ms}, {"w4-sah", t.w4_sah.build_ms}, {"w8-sah", t.w8_sah.build_ms},
                      {"w4-srdh", t.w4_srdh.build_ms}, {"w8-srdh", t.w8_srdh.build_ms}};
      rows.push_back(row);
    }
  }
  std::printf("SIMD path: %s\n\n", SimdSummary().c_str());
  auto best_ours = [](const std::map<std::string, double>& m, std::string* which) {
    double best = 0;
    for (const char* v : kOurs)
      if (m.at(v) > best) best = m.at(v), *which = v;
    return best;
  };
  std::printf("### One thread, M rays/s (medians of %d) and ratios to rtcOccluded1M\n\n", repeats);
  std::printf("`rtcOccluded1M` is the service's Embree path (our interval convention, filters); `plain 1M` is\n"
              "rtcOccluded1M with nothing of ours around it (no filters, no alpha, Embree's own convention).\n"
              "Stream: the stream kernel with its defaults (groups of %d, %d cached occluder(s) per octant, the\n"
              "single-ray step at nodes %d or fewer rays of a group reach).\n\n",
              StreamParams{}.width, StreamParams{}.cache, StreamParams{}.single_below);
  std::printf("| scene | res | rays | occluded | SAH order | binary SAH | binary SRDH | wide8 SAH | wide4 SRDH | wide8 SRDH | wide8 SAH stream | wide4 SRDH stream | wide8 SRDH stream | rtcOccluded1 | rtcOccluded16 | rtcOccluded1M | plain 1M | wide8 SRDH / 1M | wide8 SRDH stream / 1M | best ours | best ours / 1M | best ours / plain 1M |\n");
  std::printf("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|\n");
  for (const Row& r : rows) {
    const auto& m = r.mrays;
    double e = m.at("e1m"), plain = m.at("e1m-raw");
    std::string which;
    double best = best_ours(m, &which);
    std::printf("| %s | %d | %zu | %.1f%% | %s | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %s | %.2f | %.2f |\n",
                r.name.c_str(), r.res, r.rays, 100 * r.occluded, r.sah_kernel.c_str(), m.at("bin-sah"), m.at("bin-srdh"), m.at("w8-sah"),
                m.at("w4-srdh"), m.at("w8-srdh"), m.at("w8-sah-stream"), m.at("w4-srdh-stream"), m.at("w8-srdh-stream"), m.at("e1"), m.at("e16"), e,
                plain, m.at("w8-srdh") / e, m.at("w8-srdh-stream") / e, which.c_str(), best / e, best / plain);
  }
  if (two_threads) {
    std::printf("\n### Two threads, M rays/s (medians of %d)\n\n", repeats);
    std::printf("| scene | res | wide8 SRDH | wide8 SRDH stream | rtcOccluded1M | plain 1M | stream 2 threads / 1 | plain 1M 2 threads / 1 | best ours | best ours / 1M | best ours / plain 1M |\n|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|\n");
    for (const Row& r : rows) {
      const auto& m = r.mrays2;
      std::string which;
      double best = best_ours(m, &which);
      std::printf("| %s | %d | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %s | %.2f | %.2f |\n", r.name.c_str(), r.res, m.at("w8-srdh"), m.at("w8-srdh-stream"),
                  m.at("e1m"), m.at("e1m-raw"), m.at("w8-srdh-stream") / r.mrays.at("w8-srdh-stream"), m.at("e1m-raw") / r.mrays.at("e1m-raw"),
                  which.c_str(), best / m.at("e1m"), best / m.at("e1m-raw"));
    }
  }
  std::printf("\n### Work per ray (exact counts; binary steps are the paper's measure)\n\n");
  std::printf("| scene | res | binary SAH steps | binary SRDH steps | wide8 SAH nodes | wide8 SAH boxes | wide8 SAH leaves | wide8 SAH triangles | wide8 SRDH nodes | wide8 SRDH boxes | wide8 SRDH leaves | wide8 SRDH triangles |\n");
  std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  for (const Row& r : rows) {
    double n = std::max<size_t>(1, r.rays);
    std::printf("| %s | %d | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f |\n", r.name.c_str(), r.res, r.steps_sah, r.steps_srdh,
                r.w8_sah.nodes_visited / n, r.w8_sah.boxes_tested / n, r.w8_sah.leaves_visited / n, r.w8_sah.triangles_tested / n,
                r.w8_srdh.nodes_visited / n, r.w8_srdh.boxes_tested / n, r.w8_srdh.leaves_visited / n, r.w8_srdh.triangles_tested / n);
  }
  std::printf("\n### Memory (MiB) and build time (ms)\n\n");
  std::printf("| scene | triangles | binary SAH MiB | binary SRDH MiB | wide4 SAH MiB | wide8 SAH MiB | wide4 SRDH MiB | wide8 SRDH MiB | SAH build | SRDH 16x16 build | wide4 collapse | wide8 collapse | wide8 SRDH total / SAH build |\n");
  std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  for (const Row& r : rows) {
    if (r.res != resolutions.front()) continue;
    const auto& b = r.build_ms;
    std::printf("| %s | %zu | %.1f | %.1f | %.1f | %.1f | %.1f | %.1f | %.1f | %.1f | %.2f | %.2f | %.2fx |\n", r.name.c_str(), r.triangles,
                r.mib.at("bin-sah"), r.mib.at("bin-srdh"), r.mib.at("w4-sah"), r.mib.at("w8-sah"), r.mib.at("w4-srdh"), r.mib.at("w8-srdh"),
                b.at("sah"), b.at("srdh"), b.at("w4-srdh"), b.at("w8-srdh"), (b.at("srdh") + b.at("w8-srdh")) / b.at("sah"));
  }
  return 0;
}

// srdh-render: a renderer that asks srdh-server for all of its visibility. It reads the scene
// locally only for shading (geometric normals, each material's base colour), shoots primary rays through IntersectStream
// and every shadow ray through OccludedStream, and shades with next-event estimation to each
// light of the view. With --prerender N it runs the paper's pipeline in one command: render
// the full frame, render an N x N pre-render, submit its shadow rays, rebuild and wait, render
// the full frame again, and print steps per ray and wall time before and after. With --local
// no server is asked: the engine runs in this process (client/local_tracer.h), and learns from
// the frames' own rays, or from the pre-render's with --prerender.
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <numbers>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/client.h"
#include "client/attached_tracer.h"
#include "client/local_tracer.h"
#include "client/progress.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "core/util/hash.h"
// After the proto headers: OpenImageIO's headers hide protobuf's byte-swap helpers otherwise.
#include <OpenImageIO/imageio.h>

namespace {

using namespace srdh;
using Clock = std::chrono::steady_clock;
namespace fs = std::filesystem;

struct Options {
  std::string scene, view, out, heatmap, server, tree = "auto", tls_ca, tls_cert, tls_key, token, transport = "auto";
  int res = 256, spp = 4, prerender = 0, in_flight = 4, threads = 0;
  size_t batch_rays = 65536;
  float albedo = 0.8f;
  bool quiet = false, local = false, attach = false;
};

struct Frame {
  int res = 0;
  std::vector<float> rgb;        ///< linear radiance, res * res * 3
  std::vector<uint32_t> steps;   ///< traversal steps of each pixel's shadow rays (with --heatmap)
  std::vector<Ray> shadow_rays;  ///< the frame's shadow rays (what --prerender submits)
  size_t rays = 0, primary_hits = 0;
  uint64_t traversal_steps = 0;
  double seconds = 0;
  std::string tree;      ///< the tree that answered the shadow rays
  bool counted = false;  ///< steps counted (the binary traversal)
  uint64_t version = 0;
};

using HitResult = client::Client::HitResult;

/// The shadow rays' answers, from the server or from this process.
struct ShadowAnswers {
  std::vector<uint8_t> occluded;
  std::vector<uint32_t> steps;  ///< with want_steps
  uint64_t traversal_steps = 0, version = 0;
  std::string tree;
};

/// Where visibility comes from: srdh-server, or the engine in this process (--local).
class Visibility {
 public:
  virtual ~Visibility() = default;
  virtual absl::StatusOr<std::vector<HitResult>> Primary(const std::vector<Ray>& rays) = 0;
  virtual absl::StatusOr<ShadowAnswers> Shadow(const std::vector<Ray>& rays, v1::Tree tree, bool want_steps) = 0;
  /// The paper's pipeline after a pre-render: its shadow rays become the ray set, a rebuild
  /// runs, and this returns when the new tree answers.
  virtual absl::Status LearnFrom(const std::vector<Ray>& rays) = 0;
  virtual const char* HowShadowRaysTravelled() const = 0;
};

void Progress(const Options& o, const std::string& what, double fraction) {
  if (o.quiet || !isatty(STDERR_FILENO)) return;
  client::DrawProgressBar(stderr, absl::StrFormat("%-28s", what), fraction);
}

float Uniform(uint64_t key) { return static_cast<float>(SplitMix64(key) >> 40) * 0x1p-24f; }

/// The radiance an unoccluded shadow ray `r` for sample (s, t) brings, before albedo and colour
/// (L * cos / pdf; 0 when it brings none).
float LightWeight(const Light& light, const Ray& r, Vec3 origin, Vec3 n, Vec3 centre, float s, float t, int samples) {
  float cos_surface = Dot(n, r.dir);
  if (!(cos_surface > 0)) return 0;
  switch (light.type) {
    case Light::Type::kPoint: {
      // Intensity such that the scene's centre receives irradiance 1.
      float d0 = Length(light.position - centre), d = Length(light.position - origin);
      return cos_surface * (d0 * d0) / std::max(d * d, 1e-12f);
    }
    case Light::Type::kQuad: {
      // Radiance such that a patch facing the quad at the scene's centre receives ~1.
      Vec3 ln = Cross(light.edge1, light.edge2);
      float area_q = Length(ln);
      Vec3 target = light.corner + light.edge1 * s + light.edge2 * t;
      float d = Length(target - origin), d0 = Length(light.corner + (light.edge1 + light.edge2) * 0.5f - centre);
      float cos_light = area_q > 0 ? std::fabs(Dot(ln * (1.0f / area_q), r.dir)) : 0;
      return cos_surface * cos_light * (d0 * d0) / std::max(d * d, 1e-12f) / samples;
    }
    case Light::Type::kDirectional: return cos_surface;
    case Light::Type::kEnvironment: return 1.0f / samples;  // cosine-weighted: cos/pdf = pi
  }
  return 0;
}

/// Per shadow ray: its pixel and what it brings when unoccluded.
struct ShadowBatch {
  std::vector<Ray> rays;
  std::vector<uint32_t> pixel_of;
  std::vector<float> weight;
  std::vector<Vec3> colour_of;  ///< the hit surface's base colour
  size_t primary_hits = 0;
};

/// Shadow rays to every light (one sample for point and directional lights, `spp` for quad
/// and environment lights) from each primary hit.
ShadowBatch ShadowRays(const Scene& scene, const View& view, const Options& o, const std::vector<Ray>& primary,
                       const std::vector<HitResult>& hits) {
  ShadowBatch b;
  float diagonal = scene.ComputeBounds().Diagonal();
  Vec3 centre = scene.ComputeBounds().Center();
  for (size_t p = 0; p < primary.size(); ++p) {
    const HitResult& h = hits[p];
    if (h.triangle == Hit::kNone || h.triangle >= scene.TriangleCount()) continue;
    ++b.primary_hits;
    Vec3 c0 = scene.Vertex(h.triangle, 0), c1 = scene.Vertex(h.triangle, 1), c2 = scene.Vertex(h.triangle, 2);
    Vec3 pos;
    for (int a = 0; a < 3; ++a) pos[a] = static_cast<float>((1.0 - h.u - h.v) * c0[a] + double{h.u} * c1[a] + double{h.v} * c2[a]);
    Vec3 n = Normalize(Cross(c1 - c0, c2 - c0));
    if (Dot(n, primary[p].dir) > 0) n = -n;
    Vec3 origin = OffsetOrigin(pos, n, diagonal);
    Vec3 base = scene.BaseColour(h.triangle, h.u, h.v);
    for (size_t l = 0; l < view.lights.size(); ++l) {
      const Light& light = view.lights[l];
      bool area = light.type == Light::Type::kQuad || light.type == Light::Type::kEnvironment;
      int samples = area ? o.spp : 1;
      for (int k = 0; k < samples; ++k) {
        uint64_t key = (uint64_t{p} << 24) ^ (uint64_t{l} << 16) ^ static_cast<uint64_t>(k);
        float s = Uniform(key * 2 + 1), t = Uniform(key * 2 + 2);
        Ray r;
        if (!ShadowRayToLight(light, origin, n, s, t, &r)) continue;
        if (!(Dot(n, r.dir) > 0)) continue;
        b.rays.push_back(r);
        b.pixel_of.push_back(static_cast<uint32_t>(p));
        b.weight.push_back(LightWeight(light, r, origin, n, centre, s, t, samples) * o.albedo);
        b.colour_of.push_back(base);
      }
    }
  }
  return b;
}

/// One frame: primary hits, shadow rays to every light and their answers, and direct
/// lighting from the unoccluded ones.
absl::StatusOr<Frame> Render(Visibility& vis, const Scene& scene, const View& view, const Options& o, int res, v1::Tree tree,
                             bool want_steps) {
  auto t0 = Clock::now();
  Frame f;
  f.res = res;
  size_t pixels = static_cast<size_t>(res) * res;
  f.rgb.assign(pixels * 3, 0.0f);
  std::vector<Ray> primary(pixels);
  for (int y = 0; y < res; ++y)
    for (int x = 0; x < res; ++x) primary[static_cast<size_t>(y) * res + x] = PrimaryRay(view.camera, res, x, y);
  Progress(o, absl::StrFormat("%dx%d primary hits", res, res), 0);
  absl::StatusOr<std::vector<HitResult>> hits = vis.Primary(primary);
  if (!hits.ok()) return hits.status();
  Progress(o, absl::StrFormat("%dx%d primary hits", res, res), 1);
  ShadowBatch b = ShadowRays(scene, view, o, primary, *hits);
  f.primary_hits = b.primary_hits;
  f.rays = b.rays.size();
  Progress(o, absl::StrFormat("%zu shadow rays", b.rays.size()), 0);
  absl::StatusOr<ShadowAnswers> occ = vis.Shadow(b.rays, tree, want_steps);
  if (!occ.ok()) return occ.status();
  Progress(o, absl::StrFormat("%zu shadow rays", b.rays.size()), 1);
  if (want_steps) f.steps.assign(pixels, 0);
  for (size_t i = 0; i < b.rays.size(); ++i) {
    if (want_steps) f.steps[b.pixel_of[i]] += occ->steps[i];
    if (occ->occluded[i]) continue;
    for (int ch = 0; ch < 3; ++ch) f.rgb[b.pixel_of[i] * 3 + ch] += b.weight[i] * b.colour_of[i][ch];
  }
  f.shadow_rays = std::move(b.rays);
  f.traversal_steps = occ->traversal_steps;
  f.tree = occ->tree;
  f.counted = want_steps;
  f.version = occ->version;
  f.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  return f;
}

/// Visibility from srdh-server: primary hits through IntersectStream, shadow rays through
/// OccludedStream, the pre-render's rays through SubmitRays and a watched Rebuild.
class ServerVisibility : public Visibility {
 public:
  ServerVisibility(client::Client& c, std::string id, const Options& o) : c_(c), id_(std::move(id)), o_(o) {}
  absl::StatusOr<std::vector<HitResult>> Primary(const std::vector<Ray>& rays) override {
    return c_.IntersectStreamed(id_, Bytes(rays), o_.batch_rays, o_.in_flight);
  }
  absl::StatusOr<ShadowAnswers> Shadow(const std::vector<Ray>& rays, v1::Tree tree, bool want_steps) override {
    auto occ = c_.OccludedStreamed(id_, Bytes(rays), o_.batch_rays, o_.in_flight, tree, v1::KERNEL_FRONT_TO_BACK, want_steps,
                                   want_steps ? v1::LAYOUT_BINARY : v1::LAYOUT_DEFAULT);
    if (!occ.ok()) return occ.status();
    return ShadowAnswers{std::move(occ->occluded), std::move(occ->steps), occ->traversal_steps, occ->version, client::TreeLabel(occ->tree)};
  }
  absl::Status LearnFrom(const std::vector<Ray>& rays) override;
  const char* HowShadowRaysTravelled() const override {
    return c_.last_transport() == client::Transport::kShm ? "through shared memory" : "in messages";
  }

 private:
  static std::string Bytes(const std::vector<Ray>& rays) { return std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray)); }
  client::Client& c_;
  const std::string id_;
  const Options& o_;
};

absl::Status ServerVisibility::LearnFrom(const std::vector<Ray>& rays) {
  auto sub = c_.SubmitRays(id_, Bytes(rays));
  if (!sub.ok()) return sub.status();
  std::printf("pre-render %dx%d: %zu shadow rays submitted (ray set %llu)\n", o_.prerender, o_.prerender, rays.size(),
              (unsigned long long)sub->ray_set_size());
  auto job = c_.Rebuild(id_);
  if (!job.ok()) return job.status();
  auto done = c_.WatchRebuild(*job, [&](const v1::RebuildStatus& s) { Progress(o_, "rebuilding", s.progress()); });
  if (!done.ok()) return done.status();
  if (done->phase() != v1::PHASE_DONE) return absl::AbortedError(absl::StrCat("rebuild ", v1::Phase_Name(done->phase()), ": ", done->error()));
  std::printf("rebuild: version %llu in %.0f ms (all-hits %.0f ms), predicted %.1f%% fewer steps on the ray set\n",
              (unsigned long long)done->version(), done->build_ms(), done->all_hits_ms(), 100 * done->predicted_step_reduction());
  return absl::OkStatus();
}

/// Closest hits from a tracer in this process (LocalTracer or AttachedTracer).
template <class Tracer>
absl::StatusOr<std::vector<HitResult>> PrimaryIn(Tracer& t, const std::vector<Ray>& rays, int threads) {
  std::vector<Hit> hits(rays.size());
  if (absl::Status s = t.Intersect(rays, hits.data(), threads); !s.ok()) return s;
  std::vector<HitResult> out(rays.size());
  for (size_t i = 0; i < rays.size(); ++i) out[i] = {hits[i].t, hits[i].triangle, hits[i].u, hits[i].v};
  return out;
}

/// Shadow rays answered by a tracer in this process, with the tree and version that answered.
template <class Tracer>
absl::StatusOr<ShadowAnswers> ShadowIn(Tracer& t, const std::vector<Ray>& rays, v1::Tree tree, bool want_steps, int threads) {
  ShadowAnswers a;
  a.occluded.resize(rays.size());
  a.steps.resize(want_steps ? rays.size() : 0);
  LocalAnswerInfo info;
  LocalQuery q{.tree = static_cast<service::TreeId>(tree), .threads = threads, .steps_out = want_steps ? a.steps.data() : nullptr, .info = &info};
  if (absl::Status s = t.Occluded(rays, a.occluded.data(), q); !s.ok()) return s;
  a.traversal_steps = info.traversal_steps;
  a.version = info.version;
  a.tree = info.tree.empty() ? "auto" : info.tree;
  return a;
}

/// Visibility from the engine in this process (--local): no server, the same answers.
class LocalVisibility : public Visibility {
 public:
  LocalVisibility(std::unique_ptr<LocalTracer> t, int threads) : t_(std::move(t)), threads_(threads) {}
  absl::StatusOr<std::vector<HitResult>> Primary(const std::vector<Ray>& rays) override { return PrimaryIn(*t_, rays, threads_); }
  absl::StatusOr<ShadowAnswers> Shadow(const std::vector<Ray>& rays, v1::Tree tree, bool want_steps) override {
    return ShadowIn(*t_, rays, tree, want_steps, threads_);
  }
  absl::Status LearnFrom(const std::vector<Ray>& rays) override;
  const char* HowShadowRaysTravelled() const override { return "answered in this process (--local)"; }

 private:
  std::unique_ptr<LocalTracer> t_;
  const int threads_;
};

absl::Status LocalVisibility::LearnFrom(const std::vector<Ray>& rays) {
  if (absl::Status s = t_->SubmitRays(rays); !s.ok()) return s;
  std::printf("pre-render: %zu shadow rays into the local reservoir (%llu held)\n", rays.size(), (unsigned long long)t_->Stats().reservoir_rays);
  if (absl::Status s = t_->Rebuild(); !s.ok()) return s;
  if (!t_->WaitForRebuild(std::chrono::hours(1))) return absl::DeadlineExceededError("the local rebuild did not finish within an hour");
  LocalTracerStats st = t_->Stats();
  if (st.rebuilds_done == 0) return absl::AbortedError(absl::StrCat("local rebuild failed: ", st.last_error));
  std::printf("rebuild: version %llu in %.0f ms (all-hits %.0f ms), predicted %.1f%% fewer steps on the ray set; auto answers on %s (%s)\n",
              (unsigned long long)st.version, st.last_build_ms, st.last_all_hits_ms, 100 * st.last_predicted_step_reduction, st.kind.c_str(),
              st.layout.c_str());
  return absl::OkStatus();
}

/// Visibility from the engine in this process on the server's trees (--attach): answered here,
/// the frames' sampled rays and counts reported to the server, which rebuilds; --prerender's
/// rays go to the server's ray set and its rebuild, whose version this process then takes up.
class AttachedVisibility : public Visibility {
 public:
  AttachedVisibility(std::unique_ptr<AttachedTracer> t, client::Client& c, const Options& o, int threads)
      : t_(std::move(t)), c_(c), server_(c, t_->scene_id(), o), threads_(threads) {}
  absl::StatusOr<std::vector<HitResult>> Primary(const std::vector<Ray>& rays) override { return PrimaryIn(*t_, rays, threads_); }
  absl::StatusOr<ShadowAnswers> Shadow(const std::vector<Ray>& rays, v1::Tree tree, bool want_steps) override {
    return ShadowIn(*t_, rays, tree, want_steps, threads_);
  }
  absl::Status LearnFrom(const std::vector<Ray>& rays) override {
    if (absl::Status s = server_.LearnFrom(rays); !s.ok()) return s;
    auto stats = c_.Stats(t_->scene_id());
    if (!stats.ok()) return stats.status();
    uint64_t v = stats->scenes_size() ? stats->scenes(0).version() : 0;
    if (!t_->WaitForVersion(v, std::chrono::minutes(10))) return absl::DeadlineExceededError(absl::StrCat("version ", v, " did not arrive within 10 minutes"));
    std::printf("attached: version %llu arrived from the server\n", (unsigned long long)v);
    return absl::OkStatus();
  }
  const char* HowShadowRaysTravelled() const override { return "answered in this process on the server's trees (--attach)"; }
  ~AttachedVisibility() override {
    t_->Flush().IgnoreError();
    AttachedStats s = t_->Stats();
    std::printf("attached: %llu rays answered here and reported, %llu sampled rays taken by the server, %s\n", (unsigned long long)s.rays_reported,
                (unsigned long long)s.rays_sent, s.connected ? "connected" : "disconnected");
  }

 private:
  std::unique_ptr<AttachedTracer> t_;
  client::Client& c_;
  ServerVisibility server_;
  const int threads_;
};

absl::Status WriteImage(const std::string& path, int res, int channels, const std::vector<float>& data) {
  auto out = OIIO::ImageOutput::create(path);
  if (!out) return absl::InvalidArgumentError(absl::StrCat(path, ": no image format for this name (use .png or .exr): ", OIIO::geterror()));
  OIIO::ImageSpec spec(res, res, channels, OIIO::TypeDesc::FLOAT);
  if (!out->open(path, spec)) return absl::PermissionDeniedError(absl::StrCat(path, ": ", out->geterror()));
  if (!out->write_image(OIIO::TypeDesc::FLOAT, data.data())) return absl::InternalError(absl::StrCat(path, ": ", out->geterror()));
  out->close();
  return absl::OkStatus();
}

/// Linear EXR as rendered; PNG (and other 8-bit formats) exposed so that the 90th percentile
/// of luminance maps to 1, Reinhard-compressed, then sRGB-encoded.
absl::Status WriteFrame(const std::string& path, const Frame& f) {
  std::string ext = fs::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), ::tolower);
  if (ext == ".exr" || ext == ".hdr") return WriteImage(path, f.res, 3, f.rgb);
  std::vector<float> lum;
  for (size_t i = 0; i < f.rgb.size(); i += 3) if (f.rgb[i] > 0) lum.push_back(f.rgb[i]);
  float white = 1;
  if (!lum.empty()) {
    std::nth_element(lum.begin(), lum.begin() + lum.size() * 90 / 100, lum.end());
    white = std::max(lum[lum.size() * 90 / 100], 1e-6f);
  }
  std::vector<float> out(f.rgb.size());
  for (size_t i = 0; i < f.rgb.size(); ++i) {
    float x = 2.0f * f.rgb[i] / white;
    x = x / (1.0f + x);
    out[i] = x <= 0.0031308f ? 12.92f * x : 1.055f * std::pow(x, 1.0f / 2.4f) - 0.055f;
  }
  return WriteImage(path, f.res, 3, out);
}

/// A perceptual ramp (dark blue, purple, orange, yellow) for t in [0, 1].
void Ramp(float t, float* rgb) {
  static const float stops[5][3] = {{0.05f, 0.03f, 0.25f}, {0.35f, 0.05f, 0.55f}, {0.80f, 0.22f, 0.35f}, {0.98f, 0.55f, 0.10f}, {0.99f, 0.95f, 0.40f}};
  t = std::clamp(t, 0.0f, 1.0f) * 4;
  int i = std::min(3, static_cast<int>(t));
  float a = t - i;
  for (int c = 0; c < 3; ++c) rgb[c] = stops[i][c] * (1 - a) + stops[i + 1][c] * a;
}

/// Steps per pixel in the ramp, with a legend strip below the image: the ramp from 0 (left)
/// to the maximum (right), with tick marks at each quarter; the scale is printed too.
absl::Status WriteHeatmap(const std::string& path, const Frame& f) {
  uint32_t max_steps = 1;
  for (uint32_t s : f.steps) max_steps = std::max(max_steps, s);
  int res = f.res, legend = std::max(8, res / 12);
  int h = res + legend;
  std::vector<float> img(static_cast<size_t>(res) * h * 3, 1.0f);
  for (int y = 0; y < res; ++y)
    for (int x = 0; x < res; ++x) Ramp(float(f.steps[static_cast<size_t>(y) * res + x]) / max_steps, &img[(static_cast<size_t>(y) * res + x) * 3]);
  for (int y = res; y < h; ++y)
    for (int x = 0; x < res; ++x) {
      float* px = &img[(static_cast<size_t>(y) * res + x) * 3];
      bool tick = y >= h - legend / 3 && (x % std::max(1, res / 4) == 0 || x == res - 1);
      if (tick) px[0] = px[1] = px[2] = 0;
      else Ramp(float(x) / std::max(1, res - 1), px);
    }
  auto out = OIIO::ImageOutput::create(path);
  if (!out) return absl::InvalidArgumentError(absl::StrCat(path, ": no image format for this name: ", OIIO::geterror()));
  OIIO::ImageSpec spec(res, h, 3, OIIO::TypeDesc::FLOAT);
  spec.attribute("ImageDescription", absl::StrFormat("srdh traversal steps per pixel: legend 0 (left) to %u (right), ticks at quarters", max_steps));
  if (!out->open(path, spec)) return absl::PermissionDeniedError(absl::StrCat(path, ": ", out->geterror()));
  out->write_image(OIIO::TypeDesc::FLOAT, img.data());
  out->close();
  std::printf("heatmap: traversal steps per pixel, 0 (left of the legend) to %u (right) -> %s\n", max_steps, path.c_str());
  return absl::OkStatus();
}

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "srdh-render: %s\n", std::string(s.message()).c_str());
  return 1;
}

void Report(const char* label, const Frame& f) {
  std::printf("%s: %dx%d, %zu primary hits, %zu shadow rays, tree %s v%llu%s, %.3f s", label, f.res, f.res, f.primary_hits, f.rays,
              f.tree.c_str(), (unsigned long long)f.version, f.counted ? " (binary, counted)" : "", f.seconds);
  if (f.counted && f.rays) std::printf(", %.2f steps/ray", double(f.traversal_steps) / f.rays);
  std::printf("\n");
}

void AddOptions(CLI::App& app, Options& o) {
  app.add_option("SCENE", o.scene, "scene file (.gltf, .glb, .obj) or a directory holding one, with view.json beside it")->required();
  app.add_option("--out", o.out, "output image: .png (tone-mapped to sRGB) or .exr (linear)")->required();
  app.add_option("--view", o.view, "view.json (default: beside the scene)");
  app.add_option("--res", o.res, "square resolution N (N x N pixels)")->capture_default_str()->check(CLI::Range(1, 8192));
  app.add_option("--spp", o.spp, "samples per pixel for quad and environment lights")->capture_default_str()->check(CLI::Range(1, 4096));
  app.add_option("--tree", o.tree, "which tree answers: " + client::JoinLabels(client::TreeLabels()))
      ->check(CLI::IsMember(client::TreeLabels()))->capture_default_str();
  app.add_option("--prerender", o.prerender, "the paper's pipeline: render, pre-render N x N, submit its shadow rays, rebuild, render again (0: off)")
      ->capture_default_str()->check(CLI::Range(0, 1024));
  app.add_option("--heatmap", o.heatmap, "also write traversal steps per pixel (binary counted traversal) as a PNG with a legend");
  app.add_flag("--local", o.local,
               "no server: the engine runs in this process (the srdh_local library). It answers as the server would, samples the "
               "frames' shadow rays and rebuilds in a background thread; --prerender rebuilds from the pre-render's rays first");
  app.add_flag("--attach", o.attach,
               "the scene uploaded, then answered in this process on the server's trees (WatchTree): the same answers as the "
               "server's for the same version, without the rays travelling; sampled rays and counts are reported to the server, "
               "which rebuilds")->excludes("--local");
  app.add_option("--threads", o.threads, "with --local or --attach: threads per query (0: every core)")->capture_default_str()->check(CLI::Range(0, 1024));
  app.add_option("--server", o.server, "host:port of srdh-server, or unix:PATH for its unix socket");
  app.add_option("--transport", o.transport,
                 "how shadow rays travel: auto (shared memory when the server is on this host and lets it, else in the "
                 "messages), shm (shared memory or an error), bytes (in the messages)")
      ->check(CLI::IsMember({"auto", "shm", "bytes"}))->capture_default_str();
  app.add_option("--batch-rays", o.batch_rays, "rays per batch on the streams")->capture_default_str()->check(CLI::Range(1, 1 << 22));
  app.add_option("--in-flight", o.in_flight, "batches outstanding at once")->capture_default_str()->check(CLI::Range(1, 1024));
  app.add_option("--tls-ca", o.tls_ca, "CA bundle: connect with TLS");
  app.add_option("--tls-cert", o.tls_cert, "client certificate (mutual TLS)");
  app.add_option("--tls-key", o.tls_key, "client key (mutual TLS)");
  app.add_option("--token", o.token, "bearer token (default: $SRDH_TOKEN)");
  app.add_flag("-q,--quiet", o.quiet, "no progress bar");
}

/// Before, pre-render, learn, after (--prerender), or one frame; then the images.
int RenderAndWrite(Visibility& vis, const Scene& scene, const View& view, const Options& o) {
  v1::Tree tree = client::ParseTree(o.tree);
  bool want_steps = !o.heatmap.empty() || o.prerender > 0;
  if (o.prerender > 0) {
    // Before: the full frame on the tree the scene has now, counted.
    auto before = Render(vis, scene, view, o, o.res, tree == v1::TREE_SRDH ? v1::TREE_AUTO : tree, true);
    if (!before.ok()) return Fail(before.status());
    Report("before", *before);
    auto pre = Render(vis, scene, view, o, o.prerender, v1::TREE_EMBREE, false);
    if (!pre.ok()) return Fail(pre.status());
    if (absl::Status s = vis.LearnFrom(pre->shadow_rays); !s.ok()) return Fail(s);
  }
  auto frame = Render(vis, scene, view, o, o.res, tree, want_steps);
  if (!frame.ok()) return Fail(frame.status());
  Report(o.prerender > 0 ? "after" : "frame", *frame);
  std::printf("shadow rays %s\n", vis.HowShadowRaysTravelled());
  if (o.prerender > 0 && tree == v1::TREE_AUTO) {
    // What auto answers with at full speed, after the rebuild timed the trees.
    auto fast = Render(vis, scene, view, o, o.res, v1::TREE_AUTO, false);
    if (fast.ok()) Report("auto, uncounted", *fast);
  }
  if (absl::Status s = WriteFrame(o.out, *frame); !s.ok()) return Fail(s);
  std::printf("image -> %s\n", o.out.c_str());
  if (!o.heatmap.empty())
    if (absl::Status s = WriteHeatmap(o.heatmap, *frame); !s.ok()) return Fail(s);
  return 0;
}

/// The scene uploaded, answered in this process on the server's trees (--attach).
int RenderAttached(client::Client& c, const std::string& target, const std::string& id, const Scene& scene, const View& view, const Options& o) {
  absl::StatusOr<Scene> copy = LoadScene(o.scene);  // visibility's own copy, as the server loaded it
  if (!copy.ok()) return Fail(copy.status());
  AttachOptions ao;
  ao.connect = {o.tls_ca, o.tls_cert, o.tls_key, client::TokenFrom(o.token)};
  ao.local.threads = 1;
  auto t0 = Clock::now();
  absl::StatusOr<std::unique_ptr<AttachedTracer>> t = AttachedTracer::Attach(target, id, std::move(*copy), ao);
  if (!t.ok()) return Fail(t.status());
  AttachedStats st = (*t)->Stats();
  std::printf("attached: version %llu (%s) in %.0f ms, %.1f MiB held\n", (unsigned long long)st.local.version, st.local.kind.c_str(),
              std::chrono::duration<double, std::milli>(Clock::now() - t0).count(), st.bytes_held / 1048576.0);
  int threads = o.threads > 0 ? o.threads : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  AttachedVisibility vis(std::move(*t), c, o, threads);
  return RenderAndWrite(vis, scene, view, o);
}

/// The scene uploaded to srdh-server, which answers every ray.
int RenderOnServer(const Scene& scene, const View& view, const Options& o) {
  std::string target = !o.server.empty() ? o.server : std::getenv("SRDH_SERVER") ? std::getenv("SRDH_SERVER") : "127.0.0.1:50051";
  client::ConnectOptions co{o.tls_ca, o.tls_cert, o.tls_key, client::TokenFrom(o.token)};
  co.transport = *client::ParseTransport(o.transport);
  auto conn = client::Client::Connect(target, co);
  if (!conn.ok()) return Fail(conn.status());
  client::Client& c = **conn;
  auto info = c.Upload(o.scene);
  if (!info.ok()) return Fail(absl::Status(info.status().code(), absl::StrCat("server ", target, ": ", info.status().message())));
  if (info->triangles() != scene.TriangleCount())
    return Fail(absl::FailedPreconditionError(absl::StrCat("the server's scene has ", info->triangles(), " triangles, the local one ", scene.TriangleCount())));
  std::printf("scene %s (%llu triangles) on %s\n", info->scene_id().c_str(), (unsigned long long)info->triangles(), target.c_str());
  if (o.attach) return RenderAttached(c, target, info->scene_id(), scene, view, o);
  ServerVisibility vis(c, info->scene_id(), o);
  return RenderAndWrite(vis, scene, view, o);
}

/// The engine in this process: the scene file read once more for it (visibility keeps no
/// shading data), answers on this process's threads.
int RenderLocally(const Scene& scene, const View& view, const Options& o) {
  absl::StatusOr<Scene> copy = LoadScene(o.scene);
  if (!copy.ok()) return Fail(copy.status());
  auto t0 = Clock::now();
  absl::StatusOr<std::unique_ptr<LocalTracer>> t = LocalTracer::Create(std::move(*copy));
  if (!t.ok()) return Fail(t.status());
  std::printf("scene %s (%zu triangles) in this process, trees built in %.0f ms\n", o.scene.c_str(), scene.TriangleCount(),
              std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  int threads = o.threads > 0 ? o.threads : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  LocalVisibility vis(std::move(*t), threads);
  return RenderAndWrite(vis, scene, view, o);
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-render: renders a scene's view with all visibility from srdh-server: primary hits through\n"
               "IntersectStream, shadow rays through OccludedStream, direct lighting to every light of view.json\n"
               "(point, quad, directional, environment). The server is --server, else $SRDH_SERVER, else 127.0.0.1:50051.\n"
               "With --local there is no server: the same engine runs in this process, answers the same, and learns from\n"
               "the frames' own rays (a share of them, into a bounded reservoir; rebuilt in a background thread).\n"
               "Examples:\n"
               "  srdh-render build/bundled-scenes/room --out room.png --res 512 --spp 8\n"
               "  srdh-render build/bundled-scenes/room --prerender 16 --out room.png --heatmap steps.png\n"
               "  srdh-render build/bundled-scenes/room --local --prerender 16 --out room.png\n"
               "  srdh-render scene.gltf --view view.json --out img.exr --tree embree"};
  Options o;
  AddOptions(app, o);
  CLI11_PARSE(app, argc, argv);
  std::string view_path = o.view;
  if (view_path.empty()) view_path = (fs::is_directory(o.scene) ? fs::path(o.scene) : fs::path(o.scene).parent_path()) / "view.json";
  absl::StatusOr<View> view = LoadView(view_path);
  if (!view.ok()) return Fail(absl::Status(view.status().code(), absl::StrCat(view.status().message(), " (give --view)")));
  if (view->lights.empty()) return Fail(absl::InvalidArgumentError(absl::StrCat(view_path, ": no lights to render with")));
  absl::StatusOr<Scene> scene = LoadScene(o.scene, LoadLimits{.shading = true});
  if (!scene.ok()) return Fail(scene.status());
  return o.local ? RenderLocally(*scene, *view, o) : RenderOnServer(*scene, *view, o);
}

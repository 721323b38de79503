// srdh-render: a renderer that asks srdh-server for all of its visibility. It reads the scene
// locally only for shading (geometric normals, each material's base colour), shoots primary rays through IntersectStream
// and every shadow ray through OccludedStream, and shades with next-event estimation to each
// light of the view. With --prerender N it runs the paper's pipeline in one command: render
// the full frame, render an N x N pre-render, submit its shadow rays, rebuild and wait, render
// the full frame again, and print steps per ray and wall time before and after.
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <numbers>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/client.h"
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
  int res = 256, spp = 4, prerender = 0, in_flight = 4;
  size_t batch_rays = 65536;
  float albedo = 0.8f;
  bool quiet = false;
};

struct Frame {
  int res = 0;
  std::vector<float> rgb;        ///< linear radiance, res * res * 3
  std::vector<uint32_t> steps;   ///< traversal steps of each pixel's shadow rays (with --heatmap)
  std::string shadow_rays;       ///< the frame's shadow rays, packed (what --prerender submits)
  size_t rays = 0, primary_hits = 0;
  uint64_t traversal_steps = 0;
  double seconds = 0;
  v1::Tree tree = v1::TREE_AUTO;
  v1::Layout layout = v1::LAYOUT_DEFAULT;
  uint64_t version = 0;
};

void Progress(const Options& o, const std::string& what, double fraction) {
  if (o.quiet || !isatty(STDERR_FILENO)) return;
  client::DrawProgressBar(stderr, absl::StrFormat("%-28s", what), fraction);
}

float Uniform(uint64_t key) { return static_cast<float>(SplitMix64(key) >> 40) * 0x1p-24f; }

/// One frame: primary hits from the service, shadow rays to every light (one sample for point
/// and directional lights, `spp` for quad and environment lights), their answers from the
/// service, and direct lighting from the unoccluded ones.
absl::StatusOr<Frame> Render(client::Client& c, const std::string& id, const Scene& scene, const View& view, const Options& o,
                             int res, v1::Tree tree, bool want_steps) {
  auto t0 = Clock::now();
  Frame f;
  f.res = res;
  size_t pixels = static_cast<size_t>(res) * res;
  f.rgb.assign(pixels * 3, 0.0f);
  std::vector<Ray> primary(pixels);
  for (int y = 0; y < res; ++y)
    for (int x = 0; x < res; ++x) primary[static_cast<size_t>(y) * res + x] = PrimaryRay(view.camera, res, x, y);
  Progress(o, absl::StrFormat("%dx%d primary hits", res, res), 0);
  auto hits = c.IntersectStreamed(id, std::string(reinterpret_cast<const char*>(primary.data()), primary.size() * sizeof(Ray)),
                                  o.batch_rays, o.in_flight);
  if (!hits.ok()) return hits.status();
  Progress(o, absl::StrFormat("%dx%d primary hits", res, res), 1);
  float diagonal = scene.ComputeBounds().Diagonal();
  Vec3 centre = scene.ComputeBounds().Center();
  // Per shadow ray: its pixel and the radiance it brings when unoccluded (albedo/pi * L * cos / pdf).
  std::vector<Ray> rays;
  std::vector<uint32_t> pixel_of;
  std::vector<float> weight;
  std::vector<Vec3> colour_of;  // the hit surface's base colour, per shadow ray
  for (size_t p = 0; p < pixels; ++p) {
    const client::Client::HitResult& h = (*hits)[p];
    if (h.triangle == Hit::kNone || h.triangle >= scene.TriangleCount()) continue;
    ++f.primary_hits;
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
        float cos_surface = Dot(n, r.dir);
        if (!(cos_surface > 0)) continue;
        float w = 0;
        switch (light.type) {
          case Light::Type::kPoint: {
            // Intensity such that the scene's centre receives irradiance 1.
            float d0 = Length(light.position - centre), d = Length(light.position - origin);
            w = cos_surface * (d0 * d0) / std::max(d * d, 1e-12f);
            break;
          }
          case Light::Type::kQuad: {
            // Radiance such that a patch facing the quad at the scene's centre receives ~1.
            Vec3 ln = Cross(light.edge1, light.edge2);
            float area_q = Length(ln);
            Vec3 target = light.corner + light.edge1 * s + light.edge2 * t;
            float d = Length(target - origin), d0 = Length(light.corner + (light.edge1 + light.edge2) * 0.5f - centre);
            float cos_light = area_q > 0 ? std::fabs(Dot(ln * (1.0f / area_q), r.dir)) : 0;
            w = cos_surface * cos_light * (d0 * d0) / std::max(d * d, 1e-12f) / samples;
            break;
          }
          case Light::Type::kDirectional: w = cos_surface; break;
          case Light::Type::kEnvironment: w = 1.0f / samples; break;  // cosine-weighted: cos/pdf = pi
        }
        rays.push_back(r);
        pixel_of.push_back(static_cast<uint32_t>(p));
        weight.push_back(w * o.albedo);
        colour_of.push_back(base);
      }
    }
  }
  f.rays = rays.size();
  f.shadow_rays.assign(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray));
  Progress(o, absl::StrFormat("%zu shadow rays", rays.size()), 0);
  auto occ = c.OccludedStreamed(id, f.shadow_rays, o.batch_rays, o.in_flight, tree, v1::KERNEL_FRONT_TO_BACK,
                                want_steps ? v1::LAYOUT_BINARY : v1::LAYOUT_DEFAULT, want_steps);
  if (!occ.ok()) return occ.status();
  Progress(o, absl::StrFormat("%zu shadow rays", rays.size()), 1);
  if (want_steps) f.steps.assign(pixels, 0);
  for (size_t i = 0; i < rays.size(); ++i) {
    if (want_steps) f.steps[pixel_of[i]] += occ->steps[i];
    if (occ->occluded[i]) continue;
    for (int ch = 0; ch < 3; ++ch) f.rgb[pixel_of[i] * 3 + ch] += weight[i] * colour_of[i][ch];
  }
  f.traversal_steps = occ->traversal_steps;
  f.tree = occ->tree;
  f.layout = occ->layout;
  f.version = occ->version;
  f.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  return f;
}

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
              client::TreeLabel(f.tree), (unsigned long long)f.version, f.layout == v1::LAYOUT_BINARY ? " (binary, counted)" : "", f.seconds);
  if (f.layout == v1::LAYOUT_BINARY && f.rays) std::printf(", %.2f steps/ray", double(f.traversal_steps) / f.rays);
  std::printf("\n");
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-render: renders a scene's view with all visibility from srdh-server: primary hits through\n"
               "IntersectStream, shadow rays through OccludedStream, direct lighting to every light of view.json\n"
               "(point, quad, directional, environment). The server is --server, else $SRDH_SERVER, else 127.0.0.1:50051.\n"
               "Examples:\n"
               "  srdh-render build/bundled-scenes/room --out room.png --res 512 --spp 8\n"
               "  srdh-render build/bundled-scenes/room --prerender 16 --out room.png --heatmap steps.png\n"
               "  srdh-render scene.gltf --view view.json --out img.exr --tree embree"};
  Options o;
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
  CLI11_PARSE(app, argc, argv);

  std::string scene_path = o.scene;
  std::string view_path = o.view;
  if (view_path.empty()) view_path = (fs::is_directory(scene_path) ? fs::path(scene_path) : fs::path(scene_path).parent_path()) / "view.json";
  absl::StatusOr<View> view = LoadView(view_path);
  if (!view.ok()) return Fail(absl::Status(view.status().code(), absl::StrCat(view.status().message(), " (give --view)")));
  if (view->lights.empty()) return Fail(absl::InvalidArgumentError(absl::StrCat(view_path, ": no lights to render with")));
  absl::StatusOr<Scene> scene = LoadScene(scene_path, LoadLimits{.shading = true});
  if (!scene.ok()) return Fail(scene.status());
  std::string target = !o.server.empty() ? o.server : std::getenv("SRDH_SERVER") ? std::getenv("SRDH_SERVER") : "127.0.0.1:50051";
  client::ConnectOptions co{o.tls_ca, o.tls_cert, o.tls_key, client::TokenFrom(o.token)};
  co.transport = *client::ParseTransport(o.transport);
  auto conn = client::Client::Connect(target, co);
  if (!conn.ok()) return Fail(conn.status());
  client::Client& c = **conn;
  auto info = c.Upload(scene_path);
  if (!info.ok()) return Fail(absl::Status(info.status().code(), absl::StrCat("server ", target, ": ", info.status().message())));
  if (info->triangles() != scene->TriangleCount())
    return Fail(absl::FailedPreconditionError(absl::StrCat("the server's scene has ", info->triangles(), " triangles, the local one ", scene->TriangleCount())));
  std::printf("scene %s (%llu triangles) on %s\n", info->scene_id().c_str(), (unsigned long long)info->triangles(), target.c_str());
  v1::Tree tree = client::ParseTree(o.tree);
  bool want_steps = !o.heatmap.empty() || o.prerender > 0;
  if (o.prerender > 0) {
    // Before: the full frame on the tree the scene has now, counted.
    auto before = Render(c, info->scene_id(), *scene, *view, o, o.res, tree == v1::TREE_SRDH ? v1::TREE_AUTO : tree, true);
    if (!before.ok()) return Fail(before.status());
    Report("before", *before);
    auto pre = Render(c, info->scene_id(), *scene, *view, o, o.prerender, v1::TREE_EMBREE, false);
    if (!pre.ok()) return Fail(pre.status());
    auto sub = c.SubmitRays(info->scene_id(), pre->shadow_rays);
    if (!sub.ok()) return Fail(sub.status());
    std::printf("pre-render %dx%d: %zu shadow rays submitted (ray set %llu)\n", o.prerender, o.prerender, pre->rays,
                (unsigned long long)sub->ray_set_size());
    auto job = c.Rebuild(info->scene_id());
    if (!job.ok()) return Fail(job.status());
    auto done = c.WatchRebuild(*job, [&](const v1::RebuildStatus& s) { Progress(o, "rebuilding", s.progress()); });
    if (!done.ok()) return Fail(done.status());
    if (done->phase() != v1::PHASE_DONE) return Fail(absl::AbortedError(absl::StrCat("rebuild ", v1::Phase_Name(done->phase()), ": ", done->error())));
    std::printf("rebuild: version %llu in %.0f ms (all-hits %.0f ms), predicted %.1f%% fewer steps on the ray set\n",
                (unsigned long long)done->version(), done->build_ms(), done->all_hits_ms(), 100 * done->predicted_step_reduction());
  }
  auto frame = Render(c, info->scene_id(), *scene, *view, o, o.res, tree, want_steps);
  if (!frame.ok()) return Fail(frame.status());
  Report(o.prerender > 0 ? "after" : "frame", *frame);
  std::printf("shadow rays %s\n", c.last_transport() == client::Transport::kShm ? "through shared memory" : "in messages");
  if (o.prerender > 0 && tree == v1::TREE_AUTO) {
    // What auto answers with at full speed, after the rebuild timed the trees.
    auto fast = Render(c, info->scene_id(), *scene, *view, o, o.res, v1::TREE_AUTO, false);
    if (fast.ok()) Report("auto, uncounted", *fast);
  }
  if (absl::Status s = WriteFrame(o.out, *frame); !s.ok()) return Fail(s);
  std::printf("image -> %s\n", o.out.c_str());
  if (!o.heatmap.empty())
    if (absl::Status s = WriteHeatmap(o.heatmap, *frame); !s.ok()) return Fail(s);
  return 0;
}

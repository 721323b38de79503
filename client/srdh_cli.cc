// srdh: the command-line client of srdh-server.
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstring>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <thread>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/client.h"
#include "client/mesh.h"
#include "client/progress.h"

namespace {

using namespace srdh;
using nlohmann::json;

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "srdh: error: %s: %s\n", absl::StatusCodeToString(s.code()).c_str(), std::string(s.message()).c_str());
  return 1;
}

/// The value of a name an option's check (IsMember of the enum's EnumLabels) let through.
int EnumValue(const google::protobuf::EnumDescriptor* e, const std::string& label) {
  return std::max(0, client::ParseEnumLabel(e, label));
}

// The child orders keep their own spellings (front-to-back, left: not front_to_back, left_first).
v1::Kernel ParseKernel(const std::string& k) {
  return k == "back-to-front" ? v1::KERNEL_BACK_TO_FRONT
         : k == "left"        ? v1::KERNEL_LEFT_FIRST
         : k == "right"       ? v1::KERNEL_RIGHT_FIRST
         : k == "random"      ? v1::KERNEL_RANDOM
                              : v1::KERNEL_FRONT_TO_BACK;
}


void PrintScene(const v1::SceneInfo& s) {
  std::printf("scene     %s  (%s)\n", s.scene_id().c_str(), s.name().c_str());
  std::printf("triangles %llu, version %llu, SRDH %s, ray set %llu, SAH build %.1f ms, memory %.1f MiB\n",
              (unsigned long long)s.triangles(), (unsigned long long)s.version(), s.has_srdh() ? "yes" : "no",
              (unsigned long long)s.ray_set_size(), s.sah_build_ms(), s.memory_bytes() / 1048576.0);
  for (const auto& ch : s.choices()) std::printf("chosen    %s\n", ch.c_str());
  for (const auto& w : s.warnings()) std::printf("warning   %s\n", w.c_str());
}

json StatsJson(const v1::GetStatsResponse& r) {
  json out = json::array();
  for (const auto& s : r.scenes()) {
    json trees = json::array(), rebuilds = json::array();
    for (const auto& t : s.trees())
      trees.push_back({{"version", t.version()}, {"tree", t.tree()}, {"queries", t.queries()}, {"rays", t.rays()},
                       {"occluded_fraction", t.occluded_fraction()}, {"traversal_steps", t.traversal_steps()},
                       {"steps_per_ray", t.counted_rays() ? json(t.steps_per_ray()) : json(nullptr)},  // null: not counted (Embree, wide)
                       {"counted_rays", t.counted_rays()}, {"rays_per_second", t.rays_per_second()},
                       {"latency_ms", {{"p50", t.latency().p50_ms()}, {"p90", t.latency().p90_ms()}, {"p99", t.latency().p99_ms()}}}});
    for (const auto& b : s.rebuilds())
      rebuilds.push_back({{"job_id", b.job_id()}, {"version", b.version()}, {"phase", v1::Phase_Name(b.phase())},
                          {"ray_set_size", b.ray_set_size()}, {"build_ms", b.build_ms()},
                          {"predicted_step_reduction", b.predicted_step_reduction()},
                          {"observed_step_reduction", b.observed_rays() ? json(b.observed_step_reduction()) : json(nullptr)},
                          {"observed_rays", b.observed_rays()}, {"error", b.error()}});
    json timings = json::array();
    for (const auto& t : s.timings())
      timings.push_back({{"tree", t.tree()}, {"layout", t.layout()}, {"rays_per_second", t.rays_per_second()}, {"sample_rays", t.sample_rays()}});
    out.push_back({{"scene_id", s.scene_id()}, {"name", s.name()}, {"ray_set_size", s.ray_set_size()},
                   {"rays_since_rebuild", s.rays_since_rebuild()}, {"auto_tree", s.auto_tree()}, {"auto_layout", s.auto_layout()},
                   {"auto_reason", s.auto_reason()}, {"simd", s.simd()},
                   {"timings", timings}, {"trees", trees}, {"rebuilds", rebuilds}});
  }
  return out;
}

void PrintStatsTable(const v1::GetStatsResponse& r) {
  // steps/ray is over the rays answered on the counted (binary) path; "-" when none were.
  std::printf("%-16s %7s %-6s %9s %12s %9s %10s %10s %9s %9s\n", "scene", "version", "tree", "queries", "rays", "occluded",
              "steps/ray", "Mrays/s", "p50 ms", "p99 ms");
  for (const auto& s : r.scenes()) {
    if (s.trees_size() == 0) std::printf("%-16.16s %7s %-6s %9s\n", s.scene_id().c_str(), "-", "-", "0");
    for (const auto& t : s.trees()) {
      std::string spr = t.counted_rays() ? absl::StrFormat("%.2f", t.steps_per_ray()) : "-";  // no counted rays: no steps
      std::printf("%-16.16s %7llu %-6s %9llu %12llu %8.1f%% %10s %10.2f %9.3f %9.3f\n", s.scene_id().c_str(),
                  (unsigned long long)t.version(), t.tree().c_str(), (unsigned long long)t.queries(), (unsigned long long)t.rays(),
                  100 * t.occluded_fraction(), spr.c_str(), t.rays_per_second() / 1e6, t.latency().p50_ms(), t.latency().p99_ms());
    }
    std::printf("%-16.16s auto answers with %s%s%s: %s\n", "", s.auto_tree().c_str(), s.auto_layout().empty() ? "" : " ",
                s.auto_layout().c_str(), s.auto_reason().c_str());
    for (const auto& t : s.timings())
      std::printf("%-16.16s   measured %-6s %-12s %8.2f Mrays/s on %llu rays%s\n", "", t.tree().c_str(), t.layout().c_str(),
                  t.rays_per_second() / 1e6, (unsigned long long)t.sample_rays(),
                  t.tree() == s.auto_tree() && t.layout() == s.auto_layout() ? "  <- auto" : "");
    for (const auto& b : s.rebuilds())
      std::printf("%-16.16s rebuild %s -> version %llu: %s, %llu rays, %.0f ms, predicted %.1f%% fewer steps, observed %s%s%s\n", "",
                  b.job_id().c_str(), (unsigned long long)b.version(), v1::Phase_Name(b.phase()).c_str(),
                  (unsigned long long)b.ray_set_size(), b.build_ms(), 100 * b.predicted_step_reduction(),
                  b.observed_rays() ? absl::StrFormat("%.1f%% on %llu live rays", 100 * b.observed_step_reduction(),
                                                      (unsigned long long)b.observed_rays()).c_str()
                                    : "n/a (no sampled traffic yet)",
                  b.error().empty() ? "" : ", ", b.error().c_str());
  }
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh: client of srdh-server, the srdh.v1 visibility service.\n"
               "The server is --server, else $SRDH_SERVER, else 127.0.0.1:50051.\n"
               "Examples:\n"
               "  id=$(srdh upload build/bundled-scenes/room | tail -n 1)\n"
               "  srdh query $id --rays view.rays --out view.occ --tree auto\n"
               "  srdh rays submit $id --rays prerender16.rays && srdh rebuild $id --wait\n"
               "  srdh stats $id --watch"};
  app.require_subcommand(1);
  std::string server, tls_ca, tls_cert, tls_key, token;
  std::string transport = "auto";
  app.add_option("--server", server, "host:port of srdh-server, or unix:PATH for its unix socket (--listen unix:PATH)");
  app.add_option("--transport", transport,
                 "how query sends rays: auto (shared memory when the server is on this host and lets it, else in the "
                 "messages), shm (shared memory or an error), bytes (in the messages)")
      ->check(CLI::IsMember({"auto", "shm", "bytes"}))->capture_default_str();
  app.add_option("--tls-ca", tls_ca, "PEM CA of the server's certificate: connect over TLS")->check(CLI::ExistingFile);
  app.add_option("--tls-cert", tls_cert, "PEM client certificate for mutual TLS (with --tls-key)")->check(CLI::ExistingFile);
  app.add_option("--tls-key", tls_key, "PEM private key of --tls-cert")->check(CLI::ExistingFile);
  app.add_option("--token", token, "bearer token (default: $SRDH_TOKEN); prefer the variable, a flag shows in ps");

  std::string scene_path, name;
  CLI::App* upload = app.add_subcommand("upload", "upload a scene (file, or directory holding one) with its companions; prints the id last");
  upload->add_option("SCENE", scene_path, ".gltf/.glb/.obj file or directory")->required();
  upload->add_option("--name", name, "a name for listings");
  std::string upload_precision = "default";
  upload->add_option("--precision", upload_precision,
                     "the scene's precision for queries that do not say: fast, robust (watertight), or the server's --precision; "
                     "uploading the same scene again with another value replaces it")
      ->check(CLI::IsMember(client::EnumLabels(v1::Precision_descriptor())))->capture_default_str();
  bool dry_run = false;
  upload->add_flag("--dry-run", dry_run, "print the scene's id (computed here, as the server will) without uploading or connecting");

  std::string mesh_positions, mesh_indices;
  bool mesh_raw = false;
  CLI::App* upload_mesh = app.add_subcommand(
      "upload-mesh", "upload raw triangles from two array files (a mesh made in memory, no scene file); prints the id last");
  upload_mesh->add_option("POSITIONS", mesh_positions, ".npy of float32 '<f4', shape (N, 3): x y z per vertex")->required();
  upload_mesh->add_option("INDICES", mesh_indices,
                          ".npy of uint32 '<u4' or int32 '<i4' (int64/uint64 taken when every value fits uint32), shape (M, 3): "
                          "triangle k's three vertex indices")->required();
  upload_mesh->add_option("--name", name, "a name for listings (default: mesh)");
  std::string mesh_precision = "default";
  upload_mesh->add_option("--precision", mesh_precision,
                          "the scene's precision for queries that do not say: fast, robust (watertight), or the server's --precision")
      ->check(CLI::IsMember(client::EnumLabels(v1::Precision_descriptor())))->capture_default_str();
  upload_mesh->add_flag("--raw", mesh_raw,
                        "the files are the wire's bytes, not .npy: POSITIONS little-endian float32 x y z, INDICES little-endian "
                        "uint32 triples (each a multiple of 12 bytes)");
  bool mesh_dry_run = false;
  upload_mesh->add_flag("--dry-run", mesh_dry_run, "print the mesh's id (computed here, as the server will) without uploading or connecting");
  upload_mesh->footer(
      "The files are checked before anything is sent: C-order arrays of those dtypes and shapes, no NaN or infinite\n"
      "coordinate, every index below N, at least one triangle, at most 64 MiB together (one message; larger meshes:\n"
      "upload an OBJ or glTF file). The id hashes the arrays' bytes, as the Python client's raw_scene_id_of does: the\n"
      "same triangles in an OBJ file get another id (that one hashes the file).\n"
      "Example (a unit quad):\n"
      "  python3 -c 'import numpy as np; np.save(\"p.npy\", np.array([[0,0,0],[1,0,0],[1,1,0],[0,1,0]], np.float32));\n"
      "              np.save(\"t.npy\", np.array([[0,1,2],[0,2,3]], np.uint32))'\n"
      "  id=$(srdh upload-mesh p.npy t.npy --name quad | tail -n 1)\n"
      "  srdh upload-mesh --raw p.f32 t.u32    # the same arrays as raw bytes (numpy: a.astype('<f4').tofile('p.f32'))");

  bool long_list = false;
  CLI::App* scenes = app.add_subcommand("scenes", "list the stored scene ids");
  scenes->add_flag("-l,--long", long_list, "with triangles, version and ray set");

  std::string id;
  CLI::App* scene = app.add_subcommand("scene", "one scene's figures");
  scene->add_option("SCENE_ID", id)->required();
  CLI::App* del = app.add_subcommand("delete", "delete a scene, its ray set and trees");
  del->add_option("SCENE_ID", id)->required();

  std::string rays_path, out_path, tree = "auto", kernel = "front-to-back", layout = "default", stats_json;
  size_t batch_rays = 65536;
  int in_flight = 4;
  CLI::App* query = app.add_subcommand("query", "answer shadow rays: one byte per ray in OUT (1 occluded)");
  query->add_option("SCENE_ID", id)->required();
  query->add_option("--rays", rays_path, "input .rays file (32-byte records)")->required();
  query->add_option("--out", out_path, "output .occ file")->required();
  query->add_option("--tree", tree, "auto: the best the server measured; srdh; sah (with --kernel); embree")
      ->check(CLI::IsMember(client::TreeLabels()))->capture_default_str();
  query->add_option("--kernel", kernel, "child order for --tree sah")
      ->check(CLI::IsMember({"front-to-back", "back-to-front", "left", "right", "random"}))->capture_default_str();
  query->add_option("--layout", layout, "default: wide (the fast path), binary for a --kernel the wide SAH tree does not keep, and "
                                       "with --tree auto the layout the server measured fastest; binary: the paper's counted "
                                       "traversal (steps/ray reported); wide: 8 or 4 wide by the server's CPU, one ray at a time; "
                                       "stream: the same wide tree walked by octant ray streams (the same answers, faster on "
                                       "coherent shadow rays)")
      ->check(CLI::IsMember(client::LayoutLabels()))->capture_default_str();
  std::string precision = "default";
  query->add_option("--precision", precision, "triangle test on our trees: fast, robust (watertight), or the server's default")
      ->check(CLI::IsMember(client::EnumLabels(v1::Precision_descriptor())))->capture_default_str();
  std::string alpha = "default";
  query->add_option("--alpha", alpha, "alpha-tested triangles: exact (masks honoured), opaque (solid: faster, wrong on foliage), "
                                     "or the server's default")
      ->check(CLI::IsMember(client::EnumLabels(v1::Alpha_descriptor())))->capture_default_str();
  std::string stats_mode = "default";
  query->add_option("--stats", stats_mode, "what the queries add to the server's statistics: sampled, exact (every ray's wide "
                                          "node visits, counted), off (nothing), or the server's default")
      ->check(CLI::IsMember(client::EnumLabels(v1::StatsMode_descriptor())))->capture_default_str();
  query->add_option("--batch-rays", batch_rays, "rays per batch on the stream")->capture_default_str()->check(CLI::Range(1, 1 << 24));
  query->add_option("--in-flight", in_flight, "batches outstanding at once (pipelining)")->capture_default_str()->check(CLI::Range(1, 1024));
  query->add_option("--stats-json", stats_json, "write rays, occluded, traversal_steps, seconds, tree, version");

  CLI::App* rays = app.add_subcommand("rays", "representative rays");
  rays->require_subcommand(1);
  CLI::App* submit = rays->add_subcommand("submit", "add rays to the scene's ray set (a bounded reservoir)");
  submit->add_option("SCENE_ID", id)->required();
  submit->add_option("--rays", rays_path, "input .rays file")->required();

  bool wait = false;
  CLI::App* rebuild = app.add_subcommand("rebuild", "start an SRDH rebuild from the scene's ray set");
  rebuild->add_option("SCENE_ID", id)->required();
  rebuild->add_flag("--wait", wait, "follow it to the end (a progress bar on a terminal, lines otherwise)");

  bool as_json = false, watch = false;
  double interval = 1.0;
  CLI::App* stats = app.add_subcommand("stats", "query statistics per scene and tree version");
  stats->add_option("SCENE_ID", id, "one scene (default: all)");
  stats->add_flag("--json", as_json, "JSON instead of a table");
  stats->add_flag("--watch", watch, "refresh like top until interrupted");
  stats->add_option("--interval", interval, "seconds between refreshes")->capture_default_str();

  CLI11_PARSE(app, argc, argv);
  if (*upload && dry_run) {
    auto id = client::Client::SceneIdOf(scene_path);
    if (!id.ok()) return Fail(id.status());
    std::printf("%s\n", id->c_str());
    return 0;
  }
  client::MeshArrays mesh;
  if (*upload_mesh) {
    absl::StatusOr<client::MeshArrays> read = client::ReadMeshFiles(mesh_positions, mesh_indices, mesh_raw);
    if (!read.ok()) return Fail(read.status());
    mesh = std::move(*read);
    if (absl::Status s = client::CheckMesh(mesh.positions_xyz, mesh.indices); !s.ok()) return Fail(s);
    if (mesh_dry_run) {
      std::printf("%s\n", client::RawSceneIdOf(mesh.positions_xyz, mesh.indices)->c_str());
      return 0;
    }
  }
  auto connected = client::Client::Connect(client::ServerAddress(server),
                                           {.tls_ca_file = tls_ca, .tls_cert_file = tls_cert, .tls_key_file = tls_key,
                                            .token = client::TokenFrom(token), .transport = *client::ParseTransport(transport)});
  if (!connected.ok()) return Fail(connected.status());
  client::Client& c = **connected;

  if (*upload || *upload_mesh) {
    bool tty = isatty(STDERR_FILENO);
    auto info = *upload_mesh
                    ? c.UploadMesh(mesh.positions_xyz, mesh.indices, name,
                                   static_cast<v1::Precision>(EnumValue(v1::Precision_descriptor(), mesh_precision)))
                    : c.Upload(scene_path, name, [&](uint64_t sent, uint64_t total) {
      if (tty) std::fprintf(stderr, "\rsrdh: uploading %.1f / %.1f MiB", sent / 1048576.0, total / 1048576.0);
    }, static_cast<v1::Precision>(EnumValue(v1::Precision_descriptor(), upload_precision)));
    if (tty && *upload) std::fprintf(stderr, "\n");
    if (!info.ok()) return Fail(info.status());
    PrintScene(*info);
    if (info->already_stored()) {
      if (!name.empty() && info->name() != name)
        std::printf("(already stored, under the name '%s': that name is kept, '%s' is not)\n", info->name().c_str(), name.c_str());
      else
        std::printf("(already stored, as '%s')\n", info->name().c_str());
    }
    std::printf("%s\n", info->scene_id().c_str());
  } else if (*scenes) {
    auto list = c.ListScenes();
    if (!list.ok()) return Fail(list.status());
    for (const auto& s : *list) {
      if (long_list && !s.resident())
        std::printf("%s  (not in this replica's memory: it loads on its first query)  %s\n", s.scene_id().c_str(), s.name().c_str());
      else if (long_list) std::printf("%s  %10llu triangles  v%llu  srdh=%s  rays=%llu  %s\n", s.scene_id().c_str(),
                                 (unsigned long long)s.triangles(), (unsigned long long)s.version(), s.has_srdh() ? "yes" : "no",
                                 (unsigned long long)s.ray_set_size(), s.name().c_str());
      else std::printf("%s\n", s.scene_id().c_str());
    }
  } else if (*scene) {
    auto s = c.GetScene(id);
    if (!s.ok()) return Fail(s.status());
    PrintScene(*s);
  } else if (*del) {
    if (absl::Status s = c.DeleteScene(id); !s.ok()) return Fail(s);
    std::printf("deleted %s\n", id.c_str());
  } else if (*query) {
    auto bytes = client::ReadFile(rays_path);
    if (!bytes.ok()) return Fail(bytes.status());
    auto t0 = std::chrono::steady_clock::now();
    auto r = c.OccludedStreamed(id, *bytes, batch_rays, in_flight, client::ParseTree(tree), ParseKernel(kernel),
                                 client::ParseLayout(layout), false,
                                 static_cast<v1::Precision>(EnumValue(v1::Precision_descriptor(), precision)),
                                 {.alpha = static_cast<v1::Alpha>(EnumValue(v1::Alpha_descriptor(), alpha)),
                                  .stats = static_cast<v1::StatsMode>(EnumValue(v1::StatsMode_descriptor(), stats_mode))});
    double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (!r.ok()) return Fail(r.status());
    {
      std::ofstream out(out_path, std::ios::binary);
      out.write(reinterpret_cast<const char*>(r->occluded.data()), r->occluded.size());
      out.close();
      if (!out) return Fail(absl::PermissionDeniedError(absl::StrCat(out_path, ": cannot write the answers: ", std::strerror(errno))));
    }
    uint64_t occluded = std::count(r->occluded.begin(), r->occluded.end(), 1);
    const char* layout_name = r->layout == v1::LAYOUT_DEFAULT ? "embree's" : client::LayoutLabel(r->layout);
    std::string steps = r->layout == v1::LAYOUT_BINARY && !r->occluded.empty()
                            ? absl::StrFormat("%.2f steps/ray", double(r->traversal_steps) / r->occluded.size())
                        : r->wide_nodes && !r->occluded.empty() ? absl::StrFormat("%.2f wide nodes/ray", double(r->wide_nodes) / r->occluded.size())
                                                                : std::string("steps not counted");
    std::printf("%zu rays, %llu occluded, tree %s v%llu (%s layout, %s precision, %s alpha), %s, %.3f s, %.2f Mrays/s, %s -> %s\n",
                r->occluded.size(), (unsigned long long)occluded, client::TreeLabel(r->tree), (unsigned long long)r->version, layout_name,
                r->precision == v1::PRECISION_ROBUST ? "robust" : "fast", r->alpha == v1::ALPHA_OPAQUE ? "opaque" : "exact", steps.c_str(), seconds,
                r->occluded.size() / seconds / 1e6, c.last_transport() == client::Transport::kShm ? "shared memory" : "in messages",
                out_path.c_str());
    if (!stats_json.empty()) {
      json j = {{"rays", r->occluded.size()}, {"occluded", occluded}, {"traversal_steps", r->traversal_steps},
                {"seconds", seconds}, {"tree", client::TreeLabel(r->tree)}, {"version", r->version}, {"layout", layout_name},
                {"transport", client::TransportName(c.last_transport())}};
      std::ofstream(stats_json) << j.dump(2) << "\n";
    }
  } else if (*submit) {
    auto bytes = client::ReadFile(rays_path);
    if (!bytes.ok()) return Fail(bytes.status());
    auto r = c.SubmitRays(id, *bytes);
    if (!r.ok()) return Fail(r.status());
    std::printf("%llu rays sent; ray set holds %llu of %llu\n", (unsigned long long)r->accepted(),
                (unsigned long long)r->ray_set_size(), (unsigned long long)r->capacity());
  } else if (*rebuild) {
    auto job = c.Rebuild(id);
    if (!job.ok()) return Fail(job.status());
    std::printf("rebuild job %s\n", job->c_str());
    if (!wait) return 0;
    bool tty = isatty(STDOUT_FILENO);
    int last_phase = -1;
    std::string last_note;
    auto final_status = c.WatchRebuild(*job, [&](const v1::RebuildStatus& s) {
      std::string phase = v1::Phase_Name(s.phase()).substr(6);
      if (!s.note().empty() && s.note() != last_note) std::printf("%s%s\n", tty ? "\n" : "", s.note().c_str());
      last_note = s.note();
      if (tty) {
        client::DrawProgressBar(stdout, "", s.progress(),
                                absl::StrFormat("%-10s %s", phase, s.eta_seconds() > 0 ? absl::StrFormat("ETA %.1f s   ", s.eta_seconds()) : "            "),
                                false);
      } else if (s.phase() != last_phase) {
        std::printf("%s %.0f%%\n", phase.c_str(), 100 * s.progress());
      }
      last_phase = s.phase();
    });
    if (tty) std::printf("\n");
    if (!final_status.ok()) return Fail(final_status.status());
    if (final_status->phase() != v1::PHASE_DONE)
      return Fail(absl::AbortedError(absl::StrCat("rebuild ", v1::Phase_Name(final_status->phase()), ": ", final_status->error())));
    std::printf("done: version %llu on replica %s, %llu rays, all-hits %.0f ms, build %.0f ms%s, predicted %.1f%% fewer steps on the ray set\n",
                (unsigned long long)final_status->version(), final_status->replica().c_str(), (unsigned long long)final_status->ray_set_size(),
                final_status->all_hits_ms(), final_status->build_ms(),
                final_status->restricted_subtrees() > 0
                    ? absl::StrCat(" (", final_status->restricted_subtrees(), " silent subtrees restricted from the SAH tree)").c_str()
                    : "",
                100 * final_status->predicted_step_reduction());
  } else if (*stats) {
    for (;;) {
      auto r = c.Stats(id);
      if (!r.ok()) return Fail(r.status());
      if (watch && !as_json) std::printf("\033[H\033[2J");  // clear, like top
      if (as_json) std::printf("%s\n", StatsJson(*r).dump(watch ? -1 : 2).c_str());
      else PrintStatsTable(*r);
      std::fflush(stdout);
      if (!watch) break;
      std::this_thread::sleep_for(std::chrono::milliseconds(static_cast<int>(interval * 1000)));
    }
  }
  return 0;
}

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
#include <optional>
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

/// Every value the command line sets, one field per option; the defaults are the options' defaults.
/// It outlives the CLI::App that writes into it (the app holds references to its fields).
struct Options {
  // Connection (the app's own options).
  std::string server, tls_ca, tls_cert, tls_key, token;
  std::string transport = "auto";
  // upload, upload-mesh (name is both's --name).
  std::string scene_path, name, upload_precision = "default";
  bool dry_run = false;
  std::string mesh_positions, mesh_indices, mesh_precision = "default";
  bool mesh_raw = false, mesh_dry_run = false;
  // scenes
  bool long_list = false;
  // SCENE_ID of scene, delete, query, rays submit, rebuild and stats.
  std::string id;
  // query (rays_path is rays submit's --rays too).
  std::string rays_path, out_path, tree = "auto", kernel = "front-to-back", layout = "default", stats_json;
  size_t batch_rays = 65536;
  int in_flight = 4;
  std::string precision = "default", alpha = "default", stats_mode = "default";
  // rebuild
  bool wait = false;
  // stats
  bool as_json = false, watch = false;
  double interval = 1.0;
};

/// The subcommands, to tell which one the command line named.
struct Commands {
  CLI::App* upload = nullptr;
  CLI::App* upload_mesh = nullptr;
  CLI::App* scenes = nullptr;
  CLI::App* scene = nullptr;
  CLI::App* del = nullptr;
  CLI::App* query = nullptr;
  CLI::App* submit = nullptr;
  CLI::App* rebuild = nullptr;
  CLI::App* stats = nullptr;
};

void AddConnectionOptions(CLI::App& app, Options& o) {
  app.add_option("--server", o.server, "host:port of srdh-server, or unix:PATH for its unix socket (--listen unix:PATH)");
  app.add_option("--transport", o.transport,
                 "how query sends rays: auto (shared memory when the server is on this host and lets it, else in the "
                 "messages), shm (shared memory or an error), bytes (in the messages)")
      ->check(CLI::IsMember({"auto", "shm", "bytes"}))->capture_default_str();
  app.add_option("--tls-ca", o.tls_ca, "PEM CA of the server's certificate: connect over TLS")->check(CLI::ExistingFile);
  app.add_option("--tls-cert", o.tls_cert, "PEM client certificate for mutual TLS (with --tls-key)")->check(CLI::ExistingFile);
  app.add_option("--tls-key", o.tls_key, "PEM private key of --tls-cert")->check(CLI::ExistingFile);
  app.add_option("--token", o.token, "bearer token (default: $SRDH_TOKEN); prefer the variable, a flag shows in ps");
}

CLI::App* AddUpload(CLI::App& app, Options& o) {
  CLI::App* upload = app.add_subcommand("upload", "upload a scene (file, or directory holding one) with its companions; prints the id last");
  upload->add_option("SCENE", o.scene_path, ".gltf/.glb/.obj file or directory")->required();
  upload->add_option("--name", o.name, "a name for listings");
  upload->add_option("--precision", o.upload_precision,
                     "the scene's precision for queries that do not say: fast, robust (watertight), or the server's --precision; "
                     "uploading the same scene again with another value replaces it")
      ->check(CLI::IsMember(client::EnumLabels(v1::Precision_descriptor())))->capture_default_str();
  upload->add_flag("--dry-run", o.dry_run, "print the scene's id (computed here, as the server will) without uploading or connecting");
  return upload;
}

CLI::App* AddUploadMesh(CLI::App& app, Options& o) {
  CLI::App* upload_mesh = app.add_subcommand(
      "upload-mesh", "upload raw triangles from two array files (a mesh made in memory, no scene file); prints the id last");
  upload_mesh->add_option("POSITIONS", o.mesh_positions, ".npy of float32 '<f4', shape (N, 3): x y z per vertex")->required();
  upload_mesh->add_option("INDICES", o.mesh_indices,
                          ".npy of uint32 '<u4' or int32 '<i4' (int64/uint64 taken when every value fits uint32), shape (M, 3): "
                          "triangle k's three vertex indices")->required();
  upload_mesh->add_option("--name", o.name, "a name for listings (default: mesh)");
  upload_mesh->add_option("--precision", o.mesh_precision,
                          "the scene's precision for queries that do not say: fast, robust (watertight), or the server's --precision")
      ->check(CLI::IsMember(client::EnumLabels(v1::Precision_descriptor())))->capture_default_str();
  upload_mesh->add_flag("--raw", o.mesh_raw,
                        "the files are the wire's bytes, not .npy: POSITIONS little-endian float32 x y z, INDICES little-endian "
                        "uint32 triples (each a multiple of 12 bytes)");
  upload_mesh->add_flag("--dry-run", o.mesh_dry_run, "print the mesh's id (computed here, as the server will) without uploading or connecting");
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
  return upload_mesh;
}

/// scenes, scene and delete, in that order.
void AddSceneCommands(CLI::App& app, Options& o, Commands& cmd) {
  cmd.scenes = app.add_subcommand("scenes", "list the stored scene ids");
  cmd.scenes->add_flag("-l,--long", o.long_list, "with triangles, version and ray set");
  cmd.scene = app.add_subcommand("scene", "one scene's figures");
  cmd.scene->add_option("SCENE_ID", o.id)->required();
  cmd.del = app.add_subcommand("delete", "delete a scene, its ray set and trees");
  cmd.del->add_option("SCENE_ID", o.id)->required();
}

CLI::App* AddQuery(CLI::App& app, Options& o) {
  CLI::App* query = app.add_subcommand("query", "answer shadow rays: one byte per ray in OUT (1 occluded)");
  query->add_option("SCENE_ID", o.id)->required();
  query->add_option("--rays", o.rays_path, "input .rays file (32-byte records)")->required();
  query->add_option("--out", o.out_path, "output .occ file")->required();
  query->add_option("--tree", o.tree, "auto: the best the server measured; srdh; sah (with --kernel); embree")
      ->check(CLI::IsMember(client::TreeLabels()))->capture_default_str();
  query->add_option("--kernel", o.kernel, "child order for --tree sah")
      ->check(CLI::IsMember({"front-to-back", "back-to-front", "left", "right", "random"}))->capture_default_str();
  query->add_option("--layout", o.layout, "default: wide (the fast path), binary for a --kernel the wide SAH tree does not keep, and "
                                         "with --tree auto the layout the server measured fastest; binary: the paper's counted "
                                         "traversal (steps/ray reported); wide: 8 or 4 wide by the server's CPU, one ray at a time; "
                                         "stream: the same wide tree walked by octant ray streams (the same answers, faster on "
                                         "coherent shadow rays)")
      ->check(CLI::IsMember(client::LayoutLabels()))->capture_default_str();
  query->add_option("--precision", o.precision, "triangle test on our trees: fast, robust (watertight), or the server's default")
      ->check(CLI::IsMember(client::EnumLabels(v1::Precision_descriptor())))->capture_default_str();
  query->add_option("--alpha", o.alpha, "alpha-tested triangles: exact (masks honoured), opaque (solid: faster, wrong on foliage), "
                                       "or the server's default")
      ->check(CLI::IsMember(client::EnumLabels(v1::Alpha_descriptor())))->capture_default_str();
  query->add_option("--stats", o.stats_mode, "what the queries add to the server's statistics: sampled, exact (every ray's wide "
                                            "node visits, counted), off (nothing), or the server's default")
      ->check(CLI::IsMember(client::EnumLabels(v1::StatsMode_descriptor())))->capture_default_str();
  query->add_option("--batch-rays", o.batch_rays, "rays per batch on the stream")->capture_default_str()->check(CLI::Range(1, 1 << 24));
  query->add_option("--in-flight", o.in_flight, "batches outstanding at once (pipelining)")->capture_default_str()->check(CLI::Range(1, 1024));
  query->add_option("--stats-json", o.stats_json, "write rays, occluded, traversal_steps, seconds, tree, version");
  return query;
}

/// rays (which needs one subcommand) and its submit; returns submit.
CLI::App* AddRaysSubmit(CLI::App& app, Options& o) {
  CLI::App* rays = app.add_subcommand("rays", "representative rays");
  rays->require_subcommand(1);
  CLI::App* submit = rays->add_subcommand("submit", "add rays to the scene's ray set (a bounded reservoir)");
  submit->add_option("SCENE_ID", o.id)->required();
  submit->add_option("--rays", o.rays_path, "input .rays file")->required();
  return submit;
}

CLI::App* AddRebuild(CLI::App& app, Options& o) {
  CLI::App* rebuild = app.add_subcommand("rebuild", "start an SRDH rebuild from the scene's ray set");
  rebuild->add_option("SCENE_ID", o.id)->required();
  rebuild->add_flag("--wait", o.wait, "follow it to the end (a progress bar on a terminal, lines otherwise)");
  return rebuild;
}

CLI::App* AddStats(CLI::App& app, Options& o) {
  CLI::App* stats = app.add_subcommand("stats", "query statistics per scene and tree version");
  stats->add_option("SCENE_ID", o.id, "one scene (default: all)");
  stats->add_flag("--json", o.as_json, "JSON instead of a table");
  stats->add_flag("--watch", o.watch, "refresh like top until interrupted");
  stats->add_option("--interval", o.interval, "seconds between refreshes")->capture_default_str();
  return stats;
}

/// Every option and subcommand, registered in the order --help lists them.
Commands AddCommands(CLI::App& app, Options& o) {
  app.require_subcommand(1);
  AddConnectionOptions(app, o);
  Commands cmd;
  cmd.upload = AddUpload(app, o);
  cmd.upload_mesh = AddUploadMesh(app, o);
  AddSceneCommands(app, o, cmd);
  cmd.query = AddQuery(app, o);
  cmd.submit = AddRaysSubmit(app, o);
  cmd.rebuild = AddRebuild(app, o);
  cmd.stats = AddStats(app, o);
  return cmd;
}

/// The steps before connecting: upload --dry-run prints the scene's id; upload-mesh reads and checks its
/// files into `mesh` (and with --dry-run prints the mesh's id). Returns the exit code when the command ends
/// here (done, or refused), nothing when it goes on to connect.
std::optional<int> RunBeforeConnecting(const Options& o, const Commands& cmd, client::MeshArrays& mesh) {
  if (*cmd.upload && o.dry_run) {
    auto id = client::Client::SceneIdOf(o.scene_path);
    if (!id.ok()) return Fail(id.status());
    std::printf("%s\n", id->c_str());
    return 0;
  }
  if (*cmd.upload_mesh) {
    absl::StatusOr<client::MeshArrays> read = client::ReadMeshFiles(o.mesh_positions, o.mesh_indices, o.mesh_raw);
    if (!read.ok()) return Fail(read.status());
    mesh = std::move(*read);
    if (absl::Status s = client::CheckMesh(mesh.positions_xyz, mesh.indices); !s.ok()) return Fail(s);
    if (o.mesh_dry_run) {
      std::printf("%s\n", client::RawSceneIdOf(mesh.positions_xyz, mesh.indices)->c_str());
      return 0;
    }
  }
  return std::nullopt;
}

/// upload and upload-mesh: the scene's figures, whether it was already stored, and its id on the last line.
int RunUpload(client::Client& c, const Options& o, const Commands& cmd, const client::MeshArrays& mesh) {
  bool tty = isatty(STDERR_FILENO);
  auto info = *cmd.upload_mesh
                  ? c.UploadMesh(mesh.positions_xyz, mesh.indices, o.name,
                                 static_cast<v1::Precision>(EnumValue(v1::Precision_descriptor(), o.mesh_precision)))
                  : c.Upload(o.scene_path, o.name, [&](uint64_t sent, uint64_t total) {
    if (tty) std::fprintf(stderr, "\rsrdh: uploading %.1f / %.1f MiB", sent / 1048576.0, total / 1048576.0);
  }, static_cast<v1::Precision>(EnumValue(v1::Precision_descriptor(), o.upload_precision)));
  if (tty && *cmd.upload) std::fprintf(stderr, "\n");
  if (!info.ok()) return Fail(info.status());
  PrintScene(*info);
  if (info->already_stored()) {
    if (!o.name.empty() && info->name() != o.name)
      std::printf("(already stored, under the name '%s': that name is kept, '%s' is not)\n", info->name().c_str(), o.name.c_str());
    else
      std::printf("(already stored, as '%s')\n", info->name().c_str());
  }
  std::printf("%s\n", info->scene_id().c_str());
  return 0;
}

int RunScenes(client::Client& c, const Options& o) {
  auto list = c.ListScenes();
  if (!list.ok()) return Fail(list.status());
  for (const auto& s : *list) {
    if (o.long_list && !s.resident())
      std::printf("%s  (not in this replica's memory: it loads on its first query)  %s\n", s.scene_id().c_str(), s.name().c_str());
    else if (o.long_list) std::printf("%s  %10llu triangles  v%llu  srdh=%s  rays=%llu  %s\n", s.scene_id().c_str(),
                                   (unsigned long long)s.triangles(), (unsigned long long)s.version(), s.has_srdh() ? "yes" : "no",
                                   (unsigned long long)s.ray_set_size(), s.name().c_str());
    else std::printf("%s\n", s.scene_id().c_str());
  }
  return 0;
}

int RunScene(client::Client& c, const Options& o) {
  auto s = c.GetScene(o.id);
  if (!s.ok()) return Fail(s.status());
  PrintScene(*s);
  return 0;
}

int RunDelete(client::Client& c, const Options& o) {
  if (absl::Status s = c.DeleteScene(o.id); !s.ok()) return Fail(s);
  std::printf("deleted %s\n", o.id.c_str());
  return 0;
}

/// query's summary line, and with --stats-json its figures as JSON.
void ReportQuery(const client::Client& c, const Options& o, const client::Client::StreamResult& r, double seconds) {
  uint64_t occluded = std::count(r.occluded.begin(), r.occluded.end(), 1);
  const char* layout_name = r.layout == v1::LAYOUT_DEFAULT ? "embree's" : client::LayoutLabel(r.layout);
  std::string steps = r.layout == v1::LAYOUT_BINARY && !r.occluded.empty()
                          ? absl::StrFormat("%.2f steps/ray", double(r.traversal_steps) / r.occluded.size())
                      : r.wide_nodes && !r.occluded.empty() ? absl::StrFormat("%.2f wide nodes/ray", double(r.wide_nodes) / r.occluded.size())
                                                            : std::string("steps not counted");
  std::printf("%zu rays, %llu occluded, tree %s v%llu (%s layout, %s precision, %s alpha), %s, %.3f s, %.2f Mrays/s, %s -> %s\n",
              r.occluded.size(), (unsigned long long)occluded, client::TreeLabel(r.tree), (unsigned long long)r.version, layout_name,
              r.precision == v1::PRECISION_ROBUST ? "robust" : "fast", r.alpha == v1::ALPHA_OPAQUE ? "opaque" : "exact", steps.c_str(), seconds,
              r.occluded.size() / seconds / 1e6, c.last_transport() == client::Transport::kShm ? "shared memory" : "in messages",
              o.out_path.c_str());
  if (!o.stats_json.empty()) {
    json j = {{"rays", r.occluded.size()}, {"occluded", occluded}, {"traversal_steps", r.traversal_steps},
              {"seconds", seconds}, {"tree", client::TreeLabel(r.tree)}, {"version", r.version}, {"layout", layout_name},
              {"transport", client::TransportName(c.last_transport())}};
    std::ofstream(o.stats_json) << j.dump(2) << "\n";
  }
}

/// query: the answers written to --out (one byte per ray), then the summary.
int RunQuery(client::Client& c, const Options& o) {
  auto bytes = client::ReadFile(o.rays_path);
  if (!bytes.ok()) return Fail(bytes.status());
  auto t0 = std::chrono::steady_clock::now();
  auto r = c.OccludedStreamed(o.id, *bytes, o.batch_rays, o.in_flight, client::ParseTree(o.tree), ParseKernel(o.kernel), false,
                               client::ParseLayout(o.layout),
                               static_cast<v1::Precision>(EnumValue(v1::Precision_descriptor(), o.precision)),
                               {.alpha = static_cast<v1::Alpha>(EnumValue(v1::Alpha_descriptor(), o.alpha)),
                                .stats = static_cast<v1::StatsMode>(EnumValue(v1::StatsMode_descriptor(), o.stats_mode))});
  double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (!r.ok()) return Fail(r.status());
  {
    std::ofstream out(o.out_path, std::ios::binary);
    out.write(reinterpret_cast<const char*>(r->occluded.data()), r->occluded.size());
    out.close();
    if (!out) return Fail(absl::PermissionDeniedError(absl::StrCat(o.out_path, ": cannot write the answers: ", std::strerror(errno))));
  }
  ReportQuery(c, o, *r, seconds);
  return 0;
}

int RunSubmit(client::Client& c, const Options& o) {
  auto bytes = client::ReadFile(o.rays_path);
  if (!bytes.ok()) return Fail(bytes.status());
  auto r = c.SubmitRays(o.id, *bytes);
  if (!r.ok()) return Fail(r.status());
  std::printf("%llu rays sent; ray set holds %llu of %llu\n", (unsigned long long)r->accepted(),
              (unsigned long long)r->ray_set_size(), (unsigned long long)r->capacity());
  return 0;
}

/// rebuild --wait: follows the job (a progress bar on a terminal, a line per phase otherwise) and prints how it
/// ended; a job that ends other than done is an error.
int WaitForRebuild(client::Client& c, const std::string& job) {
  bool tty = isatty(STDOUT_FILENO);
  int last_phase = -1;
  std::string last_note;
  auto final_status = c.WatchRebuild(job, [&](const v1::RebuildStatus& s) {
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
  return 0;
}

int RunRebuild(client::Client& c, const Options& o) {
  auto job = c.Rebuild(o.id);
  if (!job.ok()) return Fail(job.status());
  std::printf("rebuild job %s\n", job->c_str());
  if (!o.wait) return 0;
  return WaitForRebuild(c, *job);
}

/// stats: once, or with --watch every --interval seconds until interrupted.
int RunStats(client::Client& c, const Options& o) {
  for (;;) {
    auto r = c.Stats(o.id);
    if (!r.ok()) return Fail(r.status());
    if (o.watch && !o.as_json) std::printf("\033[H\033[2J");  // clear, like top
    if (o.as_json) std::printf("%s\n", StatsJson(*r).dump(o.watch ? -1 : 2).c_str());
    else PrintStatsTable(*r);
    std::fflush(stdout);
    if (!o.watch) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(static_cast<int>(o.interval * 1000)));
  }
  return 0;
}

/// Runs the one subcommand the command line named on a connected client; its exit code.
int RunConnected(client::Client& c, const Options& o, const Commands& cmd, const client::MeshArrays& mesh) {
  if (*cmd.upload || *cmd.upload_mesh) return RunUpload(c, o, cmd, mesh);
  if (*cmd.scenes) return RunScenes(c, o);
  if (*cmd.scene) return RunScene(c, o);
  if (*cmd.del) return RunDelete(c, o);
  if (*cmd.query) return RunQuery(c, o);
  if (*cmd.submit) return RunSubmit(c, o);
  if (*cmd.rebuild) return RunRebuild(c, o);
  if (*cmd.stats) return RunStats(c, o);
  return 0;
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
  Options o;
  Commands cmd = AddCommands(app, o);
  CLI11_PARSE(app, argc, argv);
  client::MeshArrays mesh;
  if (std::optional<int> done = RunBeforeConnecting(o, cmd, mesh)) return *done;
  auto connected = client::Client::Connect(client::ServerAddress(o.server),
                                           {.tls_ca_file = o.tls_ca, .tls_cert_file = o.tls_cert, .tls_key_file = o.tls_key,
                                            .token = client::TokenFrom(o.token), .transport = *client::ParseTransport(o.transport)});
  if (!connected.ok()) return Fail(connected.status());
  return RunConnected(**connected, o, cmd, mesh);
}

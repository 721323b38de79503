#include "rpc/convert.h"

#include <cstring>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"

namespace srdh::service {

namespace {
std::vector<std::string>& HiddenPrefixes() {
  static std::vector<std::string> prefixes;
  return prefixes;
}

template <class T>
std::string Bytes(const std::vector<T>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
}

void ToProto(const LatencyReport& l, v1::LatencyPercentiles* out) {
  out->set_p50_ms(l.p50_ms);
  out->set_p90_ms(l.p90_ms);
  out->set_p99_ms(l.p99_ms);
}

void ToProto(const TreeReport& r, v1::TreeStats* t) {
  t->set_version(r.version);
  t->set_tree(r.tree);
  t->set_queries(r.queries);
  t->set_rays(r.rays);
  t->set_occluded(r.occluded);
  t->set_occluded_fraction(r.occluded_fraction);
  t->set_traversal_steps(r.traversal_steps);
  t->set_steps_per_ray(r.steps_per_ray);
  t->set_rays_per_second(r.rays_per_second);
  t->set_busy_seconds(r.busy_seconds);
  ToProto(r.latency, t->mutable_latency());
  t->set_counted_rays(r.counted_rays);
  t->set_wide_nodes(r.wide_nodes);
  t->set_wide_counted_rays(r.wide_counted_rays);
  for (const BatchLatencyReport& b : r.by_batch) {
    v1::BatchLatency* bl = t->add_by_batch();
    bl->set_max_rays(b.max_rays);
    bl->set_batches(b.batches);
    ToProto(b.latency, bl->mutable_latency());
  }
}

}  // namespace

void HidePathsInMessages(const std::string& data_dir) {
  std::error_code ec;
  for (std::string p : {data_dir, std::filesystem::absolute(data_dir, ec).lexically_normal().string()}) {
    while (p.size() > 1 && p.back() == '/') p.pop_back();
    if (!p.empty() && p != "." ) HiddenPrefixes().push_back(p);
  }
}

grpc::Status ToGrpc(const absl::Status& s) {
  if (s.ok()) return grpc::Status::OK;
  std::string msg(s.message());
  for (const std::string& p : HiddenPrefixes())
    for (size_t at; (at = msg.find(p)) != std::string::npos;) msg.replace(at, p.size(), "<data-dir>");
  // gRPC puts the message in trailing metadata, whose hard limit turns a long message into
  // RESOURCE_EXHAUSTED "metadata size exceeds hard limit"; echoed input is cut here.
  if (msg.size() > kMaxStatusMessageBytes) msg = msg.substr(0, kMaxStatusMessageBytes) + "... (message truncated)";
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), msg);
}

absl::StatusOr<std::vector<Ray>> UnpackRays(const std::string& bytes, const char* field) {
  return ParseRays({reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size()}, field);
}

std::string PackBits(const std::vector<uint8_t>& occluded) {
  std::string bits((occluded.size() + 7) / 8, '\0');
  size_t i = 0;
  // Eight answers (bytes of 0 or 1) into one byte at a time: the multiply moves byte k's low
  // bit to bit 56 + k, and no two partial products meet.
  for (; i + 8 <= occluded.size(); i += 8) {
    uint64_t v;
    std::memcpy(&v, occluded.data() + i, 8);
    bits[i / 8] = static_cast<char>(((v & 0x0101010101010101ull) * 0x0102040810204080ull) >> 56);
  }
  for (; i < occluded.size(); ++i)
    if (occluded[i]) bits[i / 8] = static_cast<char>(bits[i / 8] | (1 << (i % 8)));
  return bits;
}

std::optional<Kernel> ToKernel(v1::Kernel k) {
  switch (k) {
    case v1::KERNEL_FRONT_TO_BACK: return Kernel::kFrontToBack;
    case v1::KERNEL_BACK_TO_FRONT: return Kernel::kBackToFront;
    case v1::KERNEL_LEFT_FIRST: return Kernel::kLeftFirst;
    case v1::KERNEL_RIGHT_FIRST: return Kernel::kRightFirst;
    case v1::KERNEL_RANDOM: return Kernel::kRandom;
    default: return std::nullopt;
  }
}


absl::StatusOr<std::optional<Precision>> ToPrecision(v1::Precision p, const char* field) {
  switch (p) {
    case v1::PRECISION_DEFAULT: return std::optional<Precision>();
    case v1::PRECISION_FAST: return std::optional<Precision>(Precision::kFast);
    case v1::PRECISION_ROBUST: return std::optional<Precision>(Precision::kRobust);
    default: return absl::InvalidArgumentError(absl::StrCat(field, ": unknown value ", static_cast<int>(p)));
  }
}

absl::Status ToQueryOptions(const v1::OccludedRequest& req, const QueryDefaults& defaults, QueryOptions* o) {
  o->scene_id = req.scene_id();
  o->tree = static_cast<TreeId>(req.tree());  // an unknown tree is the engine's to refuse
  if (req.tree() != v1::TREE_AUTO) {
    o->kernel = ToKernel(req.kernel());
    if (!o->kernel) return absl::InvalidArgumentError(absl::StrCat("kernel: unknown value ", static_cast<int>(req.kernel())));
  }
  switch (req.layout()) {
    case v1::LAYOUT_DEFAULT: break;
    case v1::LAYOUT_BINARY: o->layout = KindLayout::kBinary; break;
    case v1::LAYOUT_WIDE: o->layout = KindLayout::kWide; break;
    case v1::LAYOUT_STREAM: o->layout = KindLayout::kStream; break;
    default: return absl::InvalidArgumentError(absl::StrCat("layout: unknown value ", static_cast<int>(req.layout())));
  }
  o->want_steps = req.want_steps();
  absl::StatusOr<std::optional<Precision>> p = ToPrecision(req.precision(), "precision");
  if (!p.ok()) return p.status();
  o->precision = p->value_or(defaults.precision);
  switch (req.alpha()) {
    case v1::ALPHA_DEFAULT: o->alpha = defaults.alpha; break;
    case v1::ALPHA_EXACT: o->alpha = AlphaMode::kExact; break;
    case v1::ALPHA_OPAQUE: o->alpha = AlphaMode::kOpaque; break;
    default: return absl::InvalidArgumentError(absl::StrCat("alpha: unknown value ", static_cast<int>(req.alpha())));
  }
  switch (req.stats()) {
    case v1::STATS_DEFAULT: o->stats = defaults.stats; break;
    case v1::STATS_SAMPLED: o->stats = StatsMode::kSampled; break;
    case v1::STATS_EXACT: o->stats = StatsMode::kExact; break;
    case v1::STATS_OFF: o->stats = StatsMode::kOff; break;
    default: return absl::InvalidArgumentError(absl::StrCat("stats: unknown value ", static_cast<int>(req.stats())));
  }
  o->seed = req.batch() + 1;
  return absl::OkStatus();
}

void ToProto(const QueryResult& r, const QueryOptions& o, uint64_t version, uint32_t batch, v1::OccludedResponse* out) {
  v1::Layout layout = v1::LAYOUT_DEFAULT;  // Embree's
  switch (r.kind->layout) {
    case KindLayout::kBinary: layout = v1::LAYOUT_BINARY; break;
    case KindLayout::kWide: layout = v1::LAYOUT_WIDE; break;
    case KindLayout::kStream: layout = v1::LAYOUT_STREAM; break;
    case KindLayout::kEmbree: break;
  }
  out->set_occluded(PackBits(r.occluded));
  out->set_batch(batch);
  out->set_ray_count(static_cast<uint32_t>(r.occluded.size()));
  out->set_occluded_count(r.stats.occluded);
  out->set_traversal_steps(r.stats.counters.traversal_steps);
  for (uint32_t s : r.steps) out->add_steps(s);
  out->set_version(version);
  out->set_tree(static_cast<v1::Tree>(r.kind->tree));
  out->set_layout(layout);
  out->set_precision(r.precision == Precision::kRobust ? v1::PRECISION_ROBUST : v1::PRECISION_FAST);
  out->set_alpha(o.alpha == AlphaMode::kOpaque ? v1::ALPHA_OPAQUE : v1::ALPHA_EXACT);
  out->set_stats(static_cast<v1::StatsMode>(o.stats));
  out->set_wide_nodes(r.stats.wide_nodes);
}

void ToProto(const IntersectResult& r, bool packed_only, uint32_t batch, v1::IntersectResponse* out) {
  if (!packed_only)
    for (size_t i = 0; i < r.size(); ++i) {
      v1::HitRecord* rec = out->add_hits();
      rec->set_t(r.t[i]);
      rec->set_triangle(r.triangle[i]);
      if (!r.valid(i)) continue;
      rec->set_u(r.uv[2 * i]);
      rec->set_v(r.uv[2 * i + 1]);
      rec->add_normal(r.normal[3 * i]), rec->add_normal(r.normal[3 * i + 1]), rec->add_normal(r.normal[3 * i + 2]);
    }
  out->set_t(Bytes(r.t));
  out->set_triangle(Bytes(r.triangle));
  out->set_uv(Bytes(r.uv));
  out->set_normal(Bytes(r.normal));
  out->set_batch(batch);
}

void ToProto(const RebuildReport& s, v1::RebuildStatus* m) {
  m->set_job_id(s.job_id);
  m->set_scene_id(s.scene_id);
  m->set_phase(static_cast<v1::Phase>(s.phase));
  m->set_progress(s.progress);
  m->set_eta_seconds(s.eta_seconds);
  m->set_ray_set_size(s.ray_set_size);
  m->set_predicted_step_reduction(s.predicted_step_reduction);
  m->set_observed_step_reduction(s.observed_step_reduction);
  m->set_version(s.version);
  m->set_error(s.error);
  m->set_all_hits_ms(s.all_hits_ms);
  m->set_build_ms(s.build_ms);
  m->set_restricted_subtrees(s.restricted_subtrees);
  m->set_note(s.note);
  m->set_replica(s.replica);
}

void ToProto(const SceneReport& s, v1::SceneStats* ss) {
  ss->set_scene_id(s.scene_id);
  for (const TreeReport& t : s.trees) ToProto(t, ss->add_trees());
  ss->set_auto_tree(s.auto_tree);
  ss->set_auto_reason(s.auto_reason);
  ss->set_auto_layout(s.auto_layout);
  v1::AttachedStats* at = ss->mutable_attached();
  at->set_watchers(s.attached.watchers);
  at->set_rays_answered(s.attached.rays_answered);
  at->set_batches(s.attached.batches);
  at->set_rays_sampled(s.attached.rays_sampled);
  at->set_reports(s.attached.reports);
  at->set_bundles_sent(s.attached.bundles_sent);
  at->set_bundle_bytes_sent(s.attached.bundle_bytes_sent);
  for (const TreeTiming& tt : s.timings) {
    v1::TreeTiming* t = ss->add_timings();
    t->set_tree(tt.tree);
    t->set_layout(tt.layout);
    t->set_rays_per_second(tt.rays_per_second);
    t->set_sample_rays(tt.sample_rays);
  }
  ss->set_simd(s.simd);
  ss->set_name(s.name);
  ss->set_version(s.version);
  ss->set_ray_set_size(s.ray_set_size);
  ss->set_rays_since_rebuild(s.rays_since_rebuild);
  if (s.rebuild) ToProto(*s.rebuild, ss->mutable_rebuild());
  for (const RebuildRecordReport& r : s.rebuilds) {
    v1::RebuildRecord* rr = ss->add_rebuilds();
    rr->set_job_id(r.job_id);
    rr->set_version(r.version);
    rr->set_phase(static_cast<v1::Phase>(r.phase));
    rr->set_ray_set_size(r.ray_set_size);
    rr->set_build_ms(r.build_ms);
    rr->set_predicted_step_reduction(r.predicted_step_reduction);
    rr->set_error(r.error);
    rr->set_observed_rays(r.observed_rays);
    rr->set_observed_step_reduction(r.observed_step_reduction);
  }
}

void ToProto(const StatsReport& report, v1::GetStatsResponse* out) {
  for (const SceneReport& s : report.scenes) ToProto(s, out->add_scenes());
}

void ToProto(const ServerReport& server, v1::SharedMemoryStats* out) {
  out->set_regions(server.shm_regions);
  out->set_bytes(server.shm_bytes);
  out->set_batches(server.shm_batches);
  out->set_doorbell_batches(server.shm_doorbell_batches);
  out->set_doorbells(server.shm_doorbells);
}

void FillSceneInfo(const SceneEntry& e, v1::SceneInfo* out) {
  std::shared_ptr<const SceneSnapshot> s = e.Snapshot();
  out->set_scene_id(e.id());
  out->set_name(e.name());
  out->set_resident(true);
  out->set_memory_bytes(SnapshotBytes(*s) + e.LocalRaySetSize() * sizeof(Ray));
  out->set_triangles(s->scene->TriangleCount());
  Bounds3 b = s->scene->frame.BoundsToWorld(s->scene->ComputeBounds());
  for (int a = 0; a < 3; ++a) {
    out->mutable_bounds()->add_min(b.min[a]);
    out->mutable_bounds()->add_max(b.max[a]);
  }
  out->set_sah_build_ms(s->sah_build_ms);
  out->set_version(s->version);
  out->set_has_srdh(s->srdh != nullptr);
  out->set_ray_set_size(e.RaySetSize());
  out->set_scene_bytes(s->scene->MemoryBytes());
  out->set_tree_bytes(TreeBytesOfLayout(*s, KindLayout::kBinary));  // the binary trees, by the registry
  for (const std::string& w : e.warnings()) out->add_warnings(w);
  for (const std::string& c : DescribeSceneChoices(*s->scene)) out->add_choices(c);
  std::optional<Precision> p = e.DefaultPrecision();
  out->set_default_precision(!p ? v1::PRECISION_DEFAULT : *p == Precision::kRobust ? v1::PRECISION_ROBUST : v1::PRECISION_FAST);
  out->add_choices(!p ? "precision: the server's --precision for queries that do not say"
                      : *p == Precision::kRobust ? "precision: robust for queries that do not say (this scene's default, set at upload)"
                                                 : "precision: fast for queries that do not say (this scene's default, set at upload)");
}

// The engine's enums mirror srdh.v1's numbers, so that these casts are the conversion.
static_assert(static_cast<int>(TreeId::kAuto) == v1::TREE_AUTO && static_cast<int>(TreeId::kSrdh) == v1::TREE_SRDH &&
                  static_cast<int>(TreeId::kSah) == v1::TREE_SAH && static_cast<int>(TreeId::kEmbree) == v1::TREE_EMBREE,
              "TreeId mirrors srdh.v1.Tree");
static_assert(static_cast<int>(StatsMode::kSampled) == v1::STATS_SAMPLED && static_cast<int>(StatsMode::kExact) == v1::STATS_EXACT &&
                  static_cast<int>(StatsMode::kOff) == v1::STATS_OFF,
              "StatsMode mirrors srdh.v1.StatsMode");
static_assert(int{kPhaseQueued} == v1::PHASE_QUEUED && int{kPhaseAllHits} == v1::PHASE_ALL_HITS &&
                  int{kPhaseBuilding} == v1::PHASE_BUILDING && int{kPhaseEvaluating} == v1::PHASE_EVALUATING &&
                  int{kPhaseDone} == v1::PHASE_DONE && int{kPhaseFailed} == v1::PHASE_FAILED && int{kPhaseCancelled} == v1::PHASE_CANCELLED,
              "RebuildPhase mirrors srdh.v1.Phase");

}  // namespace srdh::service

#include "client/local_tracer.h"

#include <pthread.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"
#include "core/scene/frame.h"
#include "core/util/hash.h"
#include "engine/drift.h"
#include "engine/intersect.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "engine/traffic.h"

namespace srdh {
namespace {

/// The active rays of `c` as 32-byte rays, and the caller's index of each: without branches on
/// the mask (a ray is written at the next slot, which only an active one keeps), so that a mask
/// with no pattern costs no mispredictions.
void GatherColumns(const RayColumns& c, std::vector<Ray>& rays, std::vector<uint32_t>& index_of) {
  const size_t n = c.org_x.size();
  rays.resize(n);
  index_of.resize(n);
  size_t m = 0;
  for (size_t i = 0; i < n; ++i) {
    rays[m] = Ray{{c.org_x[i], c.org_y[i], c.org_z[i]}, c.tmin.empty() ? 0.0f : c.tmin[i], {c.dir_x[i], c.dir_y[i], c.dir_z[i]}, c.tmax[i]};
    index_of[m] = static_cast<uint32_t>(i);
    m += c.active.empty() || c.active[i] != 0;
  }
  rays.resize(m);
  index_of.resize(m);
}

using service::SceneSnapshot;
constexpr uint64_t kMinRebuildRays = 16;  // the server's --min-rays default
/// Sampled rays that the first snapshot's kinds are timed on before any rebuild.
constexpr uint64_t kTimingRays = 1024;

absl::Status CheckOptions(const LocalTracerOptions& o) {
  if (o.threads < 1) return absl::InvalidArgumentError(absl::StrCat("threads: ", o.threads, " is below 1"));
  if (!(o.sample_share >= 0 && o.sample_share <= 1))
    return absl::InvalidArgumentError(absl::StrCat("sample_share: ", o.sample_share, " is not in [0, 1]"));
  if (o.max_sampled_rays < kMinRebuildRays)
    return absl::InvalidArgumentError(absl::StrCat("max_sampled_rays: ", o.max_sampled_rays, " is below ", kMinRebuildRays));
  if (o.min_rebuild_rays < kMinRebuildRays || o.min_rebuild_rays > o.max_sampled_rays)
    return absl::InvalidArgumentError(absl::StrCat("min_rebuild_rays: ", o.min_rebuild_rays, " is not in [", kMinRebuildRays,
                                                   ", max_sampled_rays ", o.max_sampled_rays, "]"));
  if (!(o.rebuild_drift >= 0)) return absl::InvalidArgumentError(absl::StrCat("rebuild_drift: ", o.rebuild_drift, " is negative"));
  if (o.build_threads < 0 || o.rotate_passes < 0) return absl::InvalidArgumentError("build_threads and rotate_passes: negative");
  return absl::OkStatus();
}

/// `s` (whose message begins "ray I: ", I an index into a gathered batch) with I replaced by
/// the caller's index `index_of[I]`, and "rays: " before it.
absl::Status Renamed(const absl::Status& s, std::span<const uint32_t> index_of) {
  absl::string_view msg = s.message();
  size_t i = 0, digits = 0;
  if (absl::StartsWith(msg, "ray ")) {
    while (4 + digits < msg.size() && msg[4 + digits] >= '0' && msg[4 + digits] <= '9') i = i * 10 + (msg[4 + digits++] - '0');
    if (digits && i < index_of.size()) return absl::Status(s.code(), absl::StrCat("rays: ray ", index_of[i], msg.substr(4 + digits)));
  }
  return absl::Status(s.code(), absl::StrCat("rays: ", msg));
}

}  // namespace

absl::StatusOr<std::unique_ptr<LocalTracer>> LocalTracer::Create(std::span<const float> positions, std::span<const uint32_t> indices,
                                                                 const LocalTracerOptions& options) {
  if (positions.size() % 3 != 0)
    return absl::InvalidArgumentError(absl::StrCat("positions: ", positions.size(), " floats is not a whole number of x, y, z"));
  if (indices.size() % 3 != 0)
    return absl::InvalidArgumentError(absl::StrCat("indices: ", indices.size(), " indices is not a whole number of triangles"));
  Scene s;
  s.source = "positions and indices";
  s.positions.resize(positions.size() / 3);
  for (size_t i = 0; i < s.positions.size(); ++i) s.positions[i] = Vec3{positions[3 * i], positions[3 * i + 1], positions[3 * i + 2]};
  s.indices.assign(indices.begin(), indices.end());
  return Create(std::move(s), options);
}

absl::Status PrepareLocalScene(Scene& scene) {
  if (absl::Status s = scene.Validate(); !s.ok()) return absl::InvalidArgumentError(s.message());
  // As the server stores an upload: shading data dropped, the scene moved into its frame.
  std::vector<Vec3>().swap(scene.base_colour);
  std::vector<ColourTexture>().swap(scene.colour_textures);
  std::vector<uint32_t>().swap(scene.colour_texture);
  std::vector<std::array<float, 6>>().swap(scene.colour_uv);
  ApplySceneFrame(scene);
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<LocalTracer>> LocalTracer::Create(Scene scene, const LocalTracerOptions& options) {
  if (absl::Status s = CheckOptions(options); !s.ok()) return s;
  if (absl::Status s = PrepareLocalScene(scene); !s.ok()) return s;
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> first = service::MakeFirstSnapshot(std::make_shared<const Scene>(std::move(scene)));
  if (!first.ok()) return first.status();
  std::unique_ptr<LocalTracer> t(new LocalTracer(options));
  t->snap_ = std::move(*first);
  t->reservoir_.reserve(std::min<uint64_t>(options.max_sampled_rays, 4096));
  return t;
}

absl::StatusOr<std::unique_ptr<LocalTracer>> LocalTracer::CreateOver(std::shared_ptr<const SceneSnapshot> first, const LocalTracerOptions& options,
                                                                     SampleSink sink) {
  if (absl::Status s = CheckOptions(options); !s.ok()) return s;
  if (!first || !first->scene || !first->sah || !first->embree || !first->stats) return absl::InvalidArgumentError("first: not a whole snapshot");
  if (!sink) return absl::InvalidArgumentError("sink: null (attached mode sends its samples somewhere)");
  std::unique_ptr<LocalTracer> t(new LocalTracer(options));
  t->snap_ = std::move(first);
  t->sink_ = std::move(sink);
  return t;
}

absl::Status LocalTracer::Swap(std::shared_ptr<const SceneSnapshot> next) {
  if (!sink_) return absl::FailedPreconditionError("Swap: only an attached tracer takes its snapshots from outside");
  if (!next || !next->sah || !next->embree || !next->stats) return absl::InvalidArgumentError("next: not a whole snapshot");
  std::lock_guard<std::mutex> lock(snap_mu_);
  if (next->scene != snap_->scene) return absl::FailedPreconditionError("next: a snapshot of another scene");
  if (next->version <= snap_->version)
    return absl::FailedPreconditionError(absl::StrCat("version ", next->version, " does not follow ", snap_->version, " (a version never goes back)"));
  snap_ = std::move(next);
  return absl::OkStatus();
}

LocalTracer::~LocalTracer() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
    cancel_ = true;  // a build running winds down (SrdhBuildOptions::cancel)
  }
  wake_.notify_all();
  if (builder_.joinable()) builder_.join();
}

std::shared_ptr<const SceneSnapshot> LocalTracer::Snapshot() const {
  std::lock_guard<std::mutex> lock(snap_mu_);
  return snap_;
}

absl::Status LocalTracer::Occluded(std::span<const Ray> rays, uint8_t* occluded_out, const LocalQuery& q) {
  if (rays.empty()) return absl::OkStatus();
  if (!occluded_out) return absl::InvalidArgumentError("occluded_out: null");
  if (absl::Status s = ValidateRays(rays); !s.ok()) return Renamed(s, {});
  std::vector<Ray> local(rays.begin(), rays.end());
  return Answer(local, occluded_out, q, {});
}

absl::Status LocalTracer::Occluded(const RayColumns& c, uint8_t* occluded_out, const LocalQuery& q) {
  const size_t n = c.org_x.size();
  const std::pair<const char*, size_t> sizes[] = {{"org_y", c.org_y.size()}, {"org_z", c.org_z.size()}, {"dir_x", c.dir_x.size()},
                                                  {"dir_y", c.dir_y.size()}, {"dir_z", c.dir_z.size()}, {"tmax", c.tmax.size()}};
  for (const auto& [name, size] : sizes)
    if (size != n) return absl::InvalidArgumentError(absl::StrCat(name, ": ", size, " values for ", n, " rays (org_x's length)"));
  if (!c.tmin.empty() && c.tmin.size() != n) return absl::InvalidArgumentError(absl::StrCat("tmin: ", c.tmin.size(), " values for ", n, " rays"));
  if (!c.active.empty() && c.active.size() != n) return absl::InvalidArgumentError(absl::StrCat("active: ", c.active.size(), " flags for ", n, " rays"));
  if (n == 0) return absl::OkStatus();
  if (!occluded_out) return absl::InvalidArgumentError("occluded_out: null");
  std::vector<Ray> rays;
  std::vector<uint32_t> index_of;
  GatherColumns(c, rays, index_of);
  std::memset(occluded_out, 0, n);
  if (absl::Status s = ValidateRays(rays); !s.ok()) return Renamed(s, index_of);
  if (q.steps_out) std::fill(q.steps_out, q.steps_out + n, 0u);
  if (rays.empty()) return absl::OkStatus();
  std::vector<uint8_t> answers(rays.size());
  std::vector<uint32_t> steps(q.steps_out ? rays.size() : 0);
  LocalQuery gathered = q;
  if (q.steps_out) gathered.steps_out = steps.data();
  if (absl::Status s = Answer(rays, answers.data(), gathered, index_of); !s.ok()) return s;
  for (size_t j = 0; j < index_of.size(); ++j) occluded_out[index_of[j]] = answers[j];
  for (size_t j = 0; j < steps.size(); ++j) q.steps_out[index_of[j]] = steps[j];
  return absl::OkStatus();
}

absl::Status LocalTracer::Answer(std::vector<Ray>& rays, uint8_t* occluded_out, const LocalQuery& q, std::span<const uint32_t> index_of) {
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();  // held for this call: a swap meanwhile frees it after
  SceneFrame::Moves moves;  // a miss from beyond float's range is not sampled
  if (absl::Status f = snap->scene->frame.ToLocal(rays, &moves); !f.ok()) return Renamed(f, index_of);
  service::QueryOptions o;
  o.scene_id = "local";
  o.tree = q.tree;
  o.precision = q.precision.value_or(options_.precision);
  o.alpha = q.alpha.value_or(options_.alpha);
  o.threads = q.threads > 0 ? q.threads : options_.threads;
  o.want_steps = q.steps_out != nullptr;
  absl::StatusOr<service::QueryResult> r = service::AnswerOccluded(*snap, rays, o, std::chrono::steady_clock::now());
  if (!r.ok()) return r.status();
  std::memcpy(occluded_out, r->occluded.data(), r->occluded.size());
  if (q.steps_out) std::memcpy(q.steps_out, r->steps.data(), r->steps.size() * sizeof(uint32_t));
  if (q.info) *q.info = {service::TreeIdName(r->kind->tree), r->kind->name, snap->version, r->stats.counters.traversal_steps};
  rays_answered_.fetch_add(rays.size(), std::memory_order_relaxed);
  if (options_.learn && q.sample && options_.sample_share > 0) {
    service::DropRays(moves.misses, &rays);
    Learn(*snap, rays);
  }
  return absl::OkStatus();
}

absl::Status LocalTracer::Intersect(std::span<const Ray> rays, Hit* hits_out, int threads) {
  if (rays.empty()) return absl::OkStatus();
  if (!hits_out) return absl::InvalidArgumentError("hits_out: null");
  if (absl::Status s = ValidateRays(rays); !s.ok()) return Renamed(s, {});
  std::vector<Ray> local(rays.begin(), rays.end());
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();
  SceneFrame::Moves moves;
  if (absl::Status f = snap->scene->frame.ToLocal(local, &moves); !f.ok()) return Renamed(f, {});
  service::IntersectResult r = service::AnswerIntersect(*snap, local, threads > 0 ? threads : options_.threads);
  if (absl::Status s = service::HitsToWorld(moves, &r); !s.ok()) return Renamed(s, {});
  for (size_t i = 0; i < r.size(); ++i) hits_out[i] = Hit{r.t[i], r.triangle[i], r.uv[2 * i], r.uv[2 * i + 1]};
  return absl::OkStatus();
}

void LocalTracer::Learn(const SceneSnapshot& snap, std::span<const Ray> rays) {
  std::vector<Ray> sample = service::SampleRays(rays, options_.sample_share);
  if (sample.empty()) return;
  if (sink_) {  // attached: the server keeps the ray set, judges drift and rebuilds
    sink_(sample);
    std::lock_guard<std::mutex> lock(mu_);
    sampled_ += sample.size();
    return;
  }
  // The gain on live rays, window by window: what drift is judged by.
  if (options_.rebuild_drift > 0) service::ObserveSteps(snap, sample, std::min<uint64_t>(4096, options_.min_rebuild_rays));
  std::lock_guard<std::mutex> lock(mu_);
  AddToReservoir(sample, false);
  MaybeRebuild(snap);
}

absl::Status LocalTracer::SubmitRays(std::span<const Ray> rays) {
  if (absl::Status s = ValidateRays(rays); !s.ok()) return Renamed(s, {});
  std::vector<Ray> local(rays.begin(), rays.end());
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();
  SceneFrame::Moves moves;  // the ray set lives in the scene's frame, as the server's
  if (absl::Status f = snap->scene->frame.ToLocal(local, &moves); !f.ok()) return Renamed(f, {});
  service::DropRays(moves.misses, &local);
  if (sink_) {
    sink_(local);
    return absl::OkStatus();
  }
  std::lock_guard<std::mutex> lock(mu_);
  AddToReservoir(local, true);
  if (options_.learn) MaybeRebuild(*snap);
  return absl::OkStatus();
}

void LocalTracer::AddToReservoir(std::span<const Ray> rays, bool whole) {
  for (const Ray& r : rays) {
    ++seen_;
    if (reservoir_.size() < options_.max_sampled_rays) {
      reservoir_.push_back(r);
      ++fresh_;
      continue;
    }
    // Algorithm R: the ray replaces a uniformly chosen one with probability cap / seen.
    rng_ = SplitMix64(rng_);
    uint64_t j = rng_ % seen_;
    if (j < reservoir_.size()) {
      reservoir_[j] = r;
      ++fresh_;
    }
  }
  if (!whole) sampled_ += rays.size();
}

void LocalTracer::MaybeRebuild(const SceneSnapshot& snap) {
  if (pending_ || building_ || stop_) return;
  const uint64_t held = reservoir_.size();
  if (!snap.srdh && trained_on_ == 0) {
    if (held >= options_.min_rebuild_rays) return AskRebuild();
    if (!timed_ && snap.timings.empty() && held >= std::min(kTimingRays, options_.min_rebuild_rays)) {
      timed_ = timing_pending_ = true;
      StartBuilder();
    }
    return;
  }
  // Doubled since the last build, or drifted (DecideRebuild's drift rule alone).
  if (fresh_ >= std::max(options_.min_rebuild_rays, trained_on_)) return AskRebuild();
  service::RebuildPolicy drift{.auto_rebuild_min_rays = UINT64_MAX, .rebuild_drift = options_.rebuild_drift,
                               .drift_window_rays = std::min<uint64_t>(4096, options_.min_rebuild_rays)};
  if (service::DecideRebuild(drift, held, fresh_, snap).rebuild()) AskRebuild();
}

void LocalTracer::AskRebuild() {
  pending_ = true;
  StartBuilder();
}

void LocalTracer::StartBuilder() {
  if (!builder_.joinable()) builder_ = std::thread([this] { BuilderLoop(); });
  wake_.notify_one();
}

absl::Status LocalTracer::Rebuild() {
  if (sink_) return absl::FailedPreconditionError("attached: the server rebuilds (Rebuild on the server, or let its ray set grow)");
  std::lock_guard<std::mutex> lock(mu_);
  if (reservoir_.size() < kMinRebuildRays)
    return absl::FailedPreconditionError(absl::StrCat("the reservoir holds ", reservoir_.size(), " rays; a rebuild needs at least ", kMinRebuildRays,
                                                      " (query with learn on, or SubmitRays)"));
  AskRebuild();
  return absl::OkStatus();
}

bool LocalTracer::WaitForRebuild(std::chrono::milliseconds timeout) {
  std::unique_lock<std::mutex> lock(mu_);
  return idle_.wait_for(lock, timeout, [&] { return !pending_ && !building_; });
}

void LocalTracer::BuilderLoop() {
  pthread_setname_np(pthread_self(), "srdh-learn");  // what a profiler or `top -H` shows
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    wake_.wait(lock, [&] { return stop_ || pending_ || timing_pending_; });
    if (stop_) break;
    if (timing_pending_ && !pending_) {  // a rebuild asked meanwhile times the kinds itself
      timing_pending_ = false;
      std::vector<Ray> rays = reservoir_;
      lock.unlock();
      TimeFirstSnapshot(std::move(rays));
      lock.lock();
      continue;
    }
    timing_pending_ = false;
    pending_ = false;
    building_ = true;
    std::vector<Ray> rays = reservoir_;  // what this build trains on
    trained_on_ = rays.size();
    fresh_ = 0;
    lock.unlock();
    BuildOnce(std::move(rays));
    lock.lock();
    building_ = false;
    idle_.notify_all();
  }
  pending_ = building_ = false;
  idle_.notify_all();
}

void LocalTracer::TimeFirstSnapshot(std::vector<Ray> rays) {
  std::shared_ptr<const SceneSnapshot> base = Snapshot();
  if (base->srdh || !base->timings.empty()) return;
  auto timed = std::make_shared<SceneSnapshot>(*base);  // the same trees and version, shared
  service::ChooseAutoTree(*timed, rays);
  std::lock_guard<std::mutex> lock(snap_mu_);
  if (snap_ == base) snap_ = std::move(timed);  // only this thread swaps
}

void LocalTracer::BuildOnce(std::vector<Ray> rays) {
  std::shared_ptr<const SceneSnapshot> base = Snapshot();
  service::NextSnapshotOptions o{.threads = options_.build_threads, .rotate_passes = options_.rotate_passes, .refine = options_.refine,
                                 .restrict_silent = options_.restrict_silent, .wide_for_rays = options_.wide_for_rays, .cancel = &cancel_};
  service::NextSnapshotReport report;
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> next = service::BuildNextSnapshot(*base, std::move(rays), o, &report);
  if (next.ok()) {
    service::SetVersion(**next, base->version + 1);  // only this thread swaps: base is still the current one
    std::lock_guard<std::mutex> lock(snap_mu_);
    snap_ = std::move(*next);
  }
  std::lock_guard<std::mutex> lock(mu_);
  last_all_hits_ms_ = report.all_hits_ms;
  if (next.ok()) {
    ++done_;
    last_build_ms_ = report.build_ms;
    last_reduction_ = report.PredictedStepReduction();
  } else if (!cancel_) {
    ++failed_;
    last_error_ = std::string(next.status().message());
  }
}

LocalTracerStats LocalTracer::Stats() const {
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();
  LocalTracerStats s;
  s.version = snap->version;
  const service::TreeKind* k = service::AutoKind(*snap);
  if (k) {
    s.tree = service::TreeIdName(k->tree);
    s.kind = k->name;
    s.layout = k->layout_name(*snap);
  }
  s.auto_reason = snap->auto_reason;
  s.rays_answered = rays_answered_.load(std::memory_order_relaxed);
  std::lock_guard<std::mutex> lock(mu_);
  s.rays_sampled = sampled_;
  s.reservoir_rays = reservoir_.size();
  s.fresh_rays = fresh_;
  s.rebuilds_done = done_;
  s.rebuilds_failed = failed_;
  s.last_error = last_error_;
  s.last_build_ms = last_build_ms_;
  s.last_all_hits_ms = last_all_hits_ms_;
  s.last_predicted_step_reduction = last_reduction_;
  s.rebuilding = pending_ || building_;
  s.bytes_held = service::SnapshotBytes(*snap) + reservoir_.capacity() * sizeof(Ray);
  return s;
}

}  // namespace srdh

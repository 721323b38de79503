#include "client/local_tracer.h"

#include <pthread.h>
#include <xmmintrin.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_check.h"
#include "core/rays/ray_io.h"
#include "core/scene/frame.h"
#include "core/util/hash.h"
#include "engine/intersect.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"

namespace srdh {
namespace {

/// The rays of [begin, end) of `in` that a call traces, and the caller's index of each: every
/// one, or (with `skip_invalid`) those that pass the checks, without a branch on them (a ray is
/// written at the next slot, which only a kept one keeps).
void GatherRays(std::span<const Ray> in, size_t begin, size_t end, bool skip_invalid, std::vector<Ray>& rays, std::vector<uint32_t>& index_of) {
  rays.resize(end - begin);
  index_of.resize(end - begin);
  size_t m = 0;
  for (size_t i = begin; i < end; ++i) {
    rays[m] = in[i];
    index_of[m] = static_cast<uint32_t>(i);
    m += !skip_invalid || RayPassesChecks(rays[m]);
  }
  rays.resize(m);
  index_of.resize(m);
}

/// GatherRays for columns (and their `active` mask), four rays at a time in SSE2 (seven or eight column loads, the checks
/// on the columns as they are, two 4x4 transposes, two stores a ray), the rest one at a time.
template <bool kTmin, bool kActive, bool kSkip>
size_t GatherColumns(const RayColumns& c, size_t begin, size_t end, Ray* rays, uint32_t* index_of) {
  size_t m = 0, i = begin;
  for (; i + 4 <= end; i += 4) {
    __m128 a0 = _mm_loadu_ps(&c.org_x[i]), a1 = _mm_loadu_ps(&c.org_y[i]), a2 = _mm_loadu_ps(&c.org_z[i]);
    __m128 a3 = kTmin ? _mm_loadu_ps(&c.tmin[i]) : _mm_setzero_ps();
    __m128 b0 = _mm_loadu_ps(&c.dir_x[i]), b1 = _mm_loadu_ps(&c.dir_y[i]), b2 = _mm_loadu_ps(&c.dir_z[i]), b3 = _mm_loadu_ps(&c.tmax[i]);
    int keep = kSkip ? RaysPassChecks4(a0, a1, a2, a3, b0, b1, b2, b3) : 0xf;
    if constexpr (kActive)
      keep &= (c.active[i] != 0) | (c.active[i + 1] != 0) << 1 | (c.active[i + 2] != 0) << 2 | (c.active[i + 3] != 0) << 3;
    _MM_TRANSPOSE4_PS(a0, a1, a2, a3);  // a_k: ox oy oz tmin of ray i + k
    _MM_TRANSPOSE4_PS(b0, b1, b2, b3);  // b_k: dx dy dz tmax
    const __m128 o[4] = {a0, a1, a2, a3}, d[4] = {b0, b1, b2, b3};
    for (int k = 0; k < 4; ++k) {
      _mm_storeu_ps(&rays[m].org.x, o[k]);
      _mm_storeu_ps(&rays[m].dir.x, d[k]);
      index_of[m] = static_cast<uint32_t>(i + k);
      m += (keep >> k) & 1;
    }
  }
  for (; i < end; ++i) {
    rays[m] = Ray{{c.org_x[i], c.org_y[i], c.org_z[i]}, kTmin ? c.tmin[i] : 0.0f, {c.dir_x[i], c.dir_y[i], c.dir_z[i]}, c.tmax[i]};
    index_of[m] = static_cast<uint32_t>(i);
    m += (!kActive || c.active[i] != 0) & (!kSkip || RayPassesChecks(rays[m]));
  }
  return m;
}

using GatherFn = size_t (*)(const RayColumns&, size_t, size_t, Ray*, uint32_t*);

/// The GatherColumns that fits the columns and the call.
GatherFn GatherFor(const RayColumns& c, bool skip_invalid) {
  static constexpr GatherFn kFns[8] = {&GatherColumns<false, false, false>, &GatherColumns<false, false, true>, &GatherColumns<false, true, false>,
                                       &GatherColumns<false, true, true>,   &GatherColumns<true, false, false>,  &GatherColumns<true, false, true>,
                                       &GatherColumns<true, true, false>,   &GatherColumns<true, true, true>};
  return kFns[(c.tmin.empty() ? 0 : 4) + (c.active.empty() ? 0 : 2) + (skip_invalid ? 1 : 0)];
}

using service::SceneSnapshot;
constexpr uint64_t kMinRebuildRays = 16;  // the server's --min-rays default
/// Sampled rays that the first snapshot's kinds are timed on before any rebuild.
constexpr uint64_t kTimingRays = 1024;
/// Observed rays (LearningPolicy::ObservedPart of each call's sample) that may wait for the
/// background thread; past them, a call's are not observed.
constexpr size_t kMaxObserveQueue = 8192;

/// The server's learning policy with the tracer's share and drift: live rays observed in
/// windows of min_rebuild_rays (at most 4096). Growth is the tracer's own rule (MaybeRebuild).
service::LearningOptions LearningOf(const LocalTracerOptions& o) {
  return {.sample_traffic = o.sample_share,
          .rebuild = {.auto_rebuild = o.learn, .auto_rebuild_min_rays = o.min_rebuild_rays, .rebuild_drift = o.rebuild_drift,
                      .drift_window_rays = std::min<uint64_t>(4096, o.min_rebuild_rays)}};
}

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

}  // namespace

struct LocalTracer::Arena {
  explicit Arena(int threads) : arena(threads) {}
  tbb::task_arena arena;
};

LocalTracer::LocalTracer(const LocalTracerOptions& options)
    : options_(options), arena_(options.threads > 1 ? std::make_unique<Arena>(options.threads) : nullptr), learning_(LearningOf(options)) {
  if (arena_)
    on_arena_ = [arena = arena_.get()](size_t tasks, const std::function<void(size_t)>& body) {
      arena->arena.execute([&] { tbb::parallel_for(size_t{0}, tasks, [&](size_t i) { body(i); }); });
    };
}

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

absl::Status LocalTracer::Answer(size_t n, const LocalQuery& q, const service::GatherBlock& gather, uint8_t* occluded_out) {
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();  // held for the call: a swap meanwhile frees it after
  service::BlockedCall call;
  call.options.scene_id = "local";
  call.options.tree = q.tree;
  call.options.precision = q.precision.value_or(options_.precision);
  call.options.alpha = q.alpha.value_or(options_.alpha);
  call.options.want_steps = q.steps_out != nullptr;
  call.options.threads = q.threads > 0 ? q.threads : options_.threads;
  call.checked = q.skip_invalid;  // the gather kept only the rays that pass
  call.sample_fraction = options_.learn && q.sample ? options_.sample_share : 0;
  call.parallel_for = options_.parallel_for ? options_.parallel_for : call.options.threads == options_.threads ? on_arena_ : ParallelFor();
  absl::StatusOr<service::BlockedResult> r =
      service::AnswerOccludedInBlocks(*snap, n, call, gather, occluded_out, q.steps_out, std::chrono::steady_clock::now());
  if (!r.ok()) return r.status();
  if (q.info && r->kind) *q.info = {service::TreeIdName(r->kind->tree), r->kind->name, snap->version, r->stats.counters.traversal_steps};
  rays_answered_.fetch_add(r->stats.rays, std::memory_order_relaxed);
  if (!r->sampled.empty()) Learn(snap, r->sampled);
  return absl::OkStatus();
}

absl::Status LocalTracer::Occluded(std::span<const Ray> rays, uint8_t* occluded_out, const LocalQuery& q) {
  if (rays.empty()) return absl::OkStatus();
  if (!occluded_out) return absl::InvalidArgumentError("occluded_out: null");
  return Answer(rays.size(), q, [&](size_t b, size_t e, std::vector<Ray>& out, std::vector<uint32_t>& index_of) {
    GatherRays(rays, b, e, q.skip_invalid, out, index_of);
  }, occluded_out);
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
  const GatherFn gather = GatherFor(c, q.skip_invalid);
  return Answer(n, q, [&](size_t b, size_t e, std::vector<Ray>& out, std::vector<uint32_t>& index_of) {
    out.resize(e - b);
    index_of.resize(e - b);
    const size_t m = gather(c, b, e, out.data(), index_of.data());
    out.resize(m);
    index_of.resize(m);
  }, occluded_out);
}

absl::Status LocalTracer::Intersect(std::span<const Ray> rays, Hit* hits_out, int threads) {
  if (rays.empty()) return absl::OkStatus();
  if (!hits_out) return absl::InvalidArgumentError("hits_out: null");
  if (absl::Status s = ValidateRays(rays); !s.ok()) return service::RenamedToCall(s, {});
  std::vector<Ray> local(rays.begin(), rays.end());
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();
  SceneFrame::Moves moves;
  if (absl::Status f = snap->scene->frame.ToLocal(local, &moves); !f.ok()) return service::RenamedToCall(f, {});
  service::IntersectResult r = service::AnswerIntersect(*snap, local, threads > 0 ? threads : options_.threads);
  if (absl::Status s = service::HitsToWorld(moves, &r); !s.ok()) return service::RenamedToCall(s, {});
  for (size_t i = 0; i < r.size(); ++i) hits_out[i] = Hit{r.t[i], r.triangle[i], r.uv[2 * i], r.uv[2 * i + 1]};
  return absl::OkStatus();
}

void LocalTracer::Learn(const std::shared_ptr<const SceneSnapshot>& snap, std::span<const Ray> sample) {
  if (sink_) {  // attached: the server keeps the ray set, judges drift and rebuilds
    sink_(sample);
    std::lock_guard<std::mutex> lock(mu_);
    sampled_ += sample.size();
    return;
  }
  std::lock_guard<std::mutex> lock(mu_);
  if (options_.rebuild_drift > 0 && snap->srdh) QueueObservation(snap, sample);
  AddToReservoir(sample, false);
  MaybeRebuild(*snap);
}

void LocalTracer::QueueObservation(const std::shared_ptr<const SceneSnapshot>& snap, std::span<const Ray> sample) {
  if (observe_snap_ != snap) {  // a new version: what waits was answered on the last one
    observe_snap_ = snap;
    observe_.clear();
  }
  if (observe_.size() >= kMaxObserveQueue) return;  // the background thread is behind: this call's are not observed
  const std::vector<Ray> part = service::LearningPolicy::ObservedPart(sample);
  observe_.insert(observe_.end(), part.begin(), part.end());
  StartBuilder();
}

void LocalTracer::ObserveQueued(std::unique_lock<std::mutex>& lock) {
  std::shared_ptr<const SceneSnapshot> snap = std::move(observe_snap_);
  std::vector<Ray> rays = std::move(observe_);
  observe_snap_.reset();
  observe_.clear();
  lock.unlock();
  learning_.Observe(*snap, rays);  // the gain on live rays, window by window: what drift is judged by
  lock.lock();
}

absl::Status LocalTracer::SubmitRays(std::span<const Ray> rays) {
  if (absl::Status s = ValidateRays(rays); !s.ok()) return service::RenamedToCall(s, {});
  std::vector<Ray> local(rays.begin(), rays.end());
  std::shared_ptr<const SceneSnapshot> snap = Snapshot();
  SceneFrame::Moves moves;  // the ray set lives in the scene's frame, as the server's
  if (absl::Status f = snap->scene->frame.ToLocal(local, &moves); !f.ok()) return service::RenamedToCall(f, {});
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
  // Doubled since the last build, or drifted (the learning policy's drift rule).
  if (fresh_ >= std::max(options_.min_rebuild_rays, trained_on_)) return AskRebuild();
  if (learning_.Drifted(fresh_, snap).rebuild()) AskRebuild();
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
    wake_.wait(lock, [&] { return stop_ || pending_ || timing_pending_ || !observe_.empty(); });
    if (stop_) break;
    if (!observe_.empty() && !pending_ && !timing_pending_) {
      ObserveQueued(lock);
      continue;
    }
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

#include "rpc/srdh_service.h"

#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <system_error>
#include <thread>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"
#include "engine/blocks.h"
#include "engine/intersect.h"
#include "engine/tree_bundle.h"
#include "rebuild/rebuild_stats.h"
#include "rpc/convert.h"
#include "rpc/doorbell.h"

namespace srdh::service {
namespace {

using Clock = std::chrono::steady_clock;

absl::Status CheckBatch(size_t rays, const ServerLimits& limits) {
  if (rays > limits.max_rays_per_batch)
    return absl::ResourceExhaustedError(absl::StrCat("rays per batch limit: ", rays, " rays exceeds --max-rays-per-batch ", limits.max_rays_per_batch));
  return absl::OkStatus();
}

// The gRPC-only handlers' shorthands for their call's RequestOrigin.
LoadCancel CallGone(grpc::ServerContext* ctx) { return RequestOrigin::Call(*ctx).LoadCancelled(); }
absl::Status LoadStatus(grpc::ServerContext* ctx, absl::Status s) { return RequestOrigin::Call(*ctx).LoadStatus(std::move(s)); }
absl::Status Cancelled(grpc::ServerContext* ctx) { return RequestOrigin::Call(*ctx).Cancelled(); }

/// A bidirectional batch stream: each request answered in order; later requests may leave
/// the scene id out; the first bad batch ends the call, naming its batch number.
template <class Request, class Response, class Answer>
grpc::Status ServeStream(grpc::ServerReaderWriter<Response, Request>* stream, StreamTable::Handle& h, Answer answer) {
  Request req;
  std::string scene;
  while (h.Wait(true, [&] { return stream->Read(&req); })) {
    if (req.scene_id().empty()) req.set_scene_id(scene);
    scene = req.scene_id();
    Response out;
    absl::Status s = answer(req, &out);
    if (!s.ok()) return ToGrpc(absl::Status(s.code(), absl::StrCat("batch ", req.batch(), ": ", s.message())));
    if (!h.Wait(false, [&] { return stream->Write(out); })) break;
  }
  return h.Finish(grpc::Status::OK);
}

/// Counts a handler in flight for its duration.
class InFlight {
 public:
  explicit InFlight(std::atomic<uint64_t>& n) : n_(n) { n_.fetch_add(1, std::memory_order_relaxed); }
  ~InFlight() { n_.fetch_sub(1, std::memory_order_relaxed); }

 private:
  std::atomic<uint64_t>& n_;
};

}  // namespace

// --- Callers and streams --------------------------------------------------------------------

SrdhService::SrdhService(SceneStore& store, RebuildManager& rebuilds, StatsReporter& stats, ServiceOptions options, Authorizer auth)
    : store_(store), rebuilds_(rebuilds), stats_(stats), options_(options), learning_(options.learning), auth_(std::move(auth)),
      streams_(options.stream_idle_seconds, options.max_streams_per_client), region_calls_(options.regions, options.shared_memory) {
  stats_.SetAttached([this](const std::string& scene_id) { return attached_.Of(scene_id); });
  stats_.AddServer([this](ServerReport& r) { FillServerReport(r); });
}

absl::StatusOr<Caller> SrdhService::Admit(grpc::ServerContext* ctx, const char* method) const {
  const MethodRole* m = FindMethodRole(method);
  if (!m) return absl::InternalError(absl::StrCat(method, ": no role is given for this method"));  // rpc_test keeps the table whole
  return Authenticate(auth_, ctx, m->role, method);
}

absl::StatusOr<std::unique_ptr<StreamTable::Handle>> SrdhService::OpenStream(grpc::ServerContext* ctx, const char* method, Caller* caller) {
  absl::StatusOr<Caller> c = Admit(ctx, method);
  if (!c.ok()) return c.status();
  if (caller) *caller = *c;
  return streams_.Open(*ctx, c->identity, method);
}

void SrdhService::FillServerReport(ServerReport& r) const {
  r.calls_in_flight = calls_in_flight_.load(std::memory_order_relaxed);
  r.handler_threads = static_cast<uint64_t>(std::max(0, options_.max_threads));
  r.streams_open = streams_.open();
  r.streams_refused = streams_.refused();
  r.streams_idle_ended = streams_.idle_ended();
  r.sample_clamped = sample_clamped_.load(std::memory_order_relaxed);
  r.shm_regions = region_calls_.regions();
  r.shm_bytes = region_calls_.bytes();
  r.shm_doorbells = region_calls_.doorbells();
  r.shm_batches = shm_batches_.load(std::memory_order_relaxed);
  r.shm_doorbell_batches = doorbell_batches_.load(std::memory_order_relaxed);
}

// --- Scenes ---------------------------------------------------------------------------------

grpc::Status SrdhService::UploadScene(grpc::ServerContext* ctx, grpc::ServerReader<v1::UploadSceneChunk>* reader, v1::SceneInfo* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "UploadScene");
  if (!h.ok()) return ToGrpc(h.status());
  absl::StatusOr<std::unique_ptr<PendingUpload>> up = store_.StartUpload();
  if (!up.ok()) return ToGrpc(up.status());
  v1::UploadSceneChunk chunk;
  bool first = true;
  while ((*h)->Wait(true, [&] { return reader->Read(&chunk); })) {
    absl::Status s;
    if (first) {
      if (!chunk.has_header()) return ToGrpc(absl::InvalidArgumentError("the first chunk must be the header"));
      const v1::UploadHeader& h = chunk.header();
      if (h.files_size() == 0 && !h.positions().empty()) {
        // Moved, not copied: the upload writes them to its files, and nothing of them stays
        // in memory through the load.
        v1::UploadHeader* m = chunk.mutable_header();
        s = (*up)->BeginRaw(std::move(*m->mutable_positions()), std::move(*m->mutable_indices()), h.name());
      } else {
        std::vector<StoredFile> files;
        for (const auto& f : h.files()) files.push_back({f.path(), f.size()});
        s = (*up)->Begin(h.main_file(), std::move(files), h.name());
      }
      absl::StatusOr<std::optional<Precision>> p = ToPrecision(h.default_precision(), "default_precision");
      if (!p.ok()) return ToGrpc(p.status());
      if (*p) (*up)->SetDefaultPrecision(**p);
      first = false;
    } else if (chunk.has_data()) {
      s = (*up)->Append(chunk.data().path(), chunk.data().data());
    } else {
      s = absl::InvalidArgumentError("a header after the first chunk");
    }
    if (!s.ok()) return ToGrpc(s);
    if (absl::Status c = Cancelled(ctx); !c.ok()) return (*h)->Finish(ToGrpc(c));
  }
  if (grpc::Status idle = (*h)->Finish(grpc::Status::OK); !idle.ok()) return idle;  // ended idle: nothing is committed
  if (first) return ToGrpc(absl::InvalidArgumentError("empty upload: no header"));
  v1::UploadSceneChunk().Swap(&chunk);  // the last chunk's buffers freed before the load, which the budget counts
  bool already = false;
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Commit(std::move(*up), &already, CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  FillSceneInfo(**e, out);
  out->set_already_stored(already);
  return grpc::Status::OK;
}

grpc::Status SrdhService::ListScenes(grpc::ServerContext* ctx, const v1::ListScenesRequest*, v1::ListScenesResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::StatusOr<Caller> c = Admit(ctx, "ListScenes"); !c.ok()) return ToGrpc(c.status());
  // Every stored scene; those not in this replica's memory with their id and name only.
  for (const SceneStore::Listed& l : store_.Catalog()) {
    v1::SceneInfo* info = out->add_scenes();
    if (l.loaded) {
      FillSceneInfo(*l.loaded, info);
    } else {
      info->set_scene_id(l.id);
      info->set_name(l.name);
    }
  }
  return grpc::Status::OK;
}

grpc::Status SrdhService::GetScene(grpc::ServerContext* ctx, const v1::GetSceneRequest* req, v1::SceneInfo* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::StatusOr<Caller> c = Admit(ctx, "GetScene"); !c.ok()) return ToGrpc(c.status());
  auto e = store_.Get(req->scene_id(), CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  FillSceneInfo(**e, out);
  return grpc::Status::OK;
}

grpc::Status SrdhService::DeleteScene(grpc::ServerContext* ctx, const v1::DeleteSceneRequest* req, v1::DeleteSceneResponse*) {
  InFlight in_flight(calls_in_flight_);
  if (absl::StatusOr<Caller> c = Admit(ctx, "DeleteScene"); !c.ok()) return ToGrpc(c.status());
  absl::Status s = LoadStatus(ctx, store_.Delete(req->scene_id(), CallGone(ctx)));
  if (s.ok()) rebuilds_.CancelScene(req->scene_id());  // its running rebuild stops and lets go of the scene
  return ToGrpc(s);
}

// --- Queries --------------------------------------------------------------------------------

double SrdhService::SampleShareOf(const RequestOrigin& from, const v1::OccludedRequest& req, const Caller& caller, bool* clamp_noted) {
  // Sampling a query's rays in writes the ray set (and may start a rebuild): SubmitRays'
  // role. Below it, a caller samples at most what the server's --sample-traffic does; the
  // query is answered all the same, and its trailing metadata says what applied.
  SampleShare share = learning_.Share(req.sample_fraction(), caller.role);
  if (!share.clamped) return share.applied;
  sample_clamped_.fetch_add(1, std::memory_order_relaxed);
  if (!*clamp_noted)
    *clamp_noted = from.AddTrailingMetadata(
        kSampleClampedKey, absl::StrCat("asked ", share.asked, ", applied ", share.applied, " (--sample-traffic): sampling more needs the write role"));
  if (LogAllowed(last_clamp_log_ns_))
    std::fprintf(stderr, "srdh-server: %s (role %s) asked sample_fraction %g; lowered to --sample-traffic %g (%llu such requests since start)\n",
                 caller.identity.c_str(), RoleName(caller.role), share.asked, share.applied, (unsigned long long)sample_clamped_.load());
  return share.applied;
}

void SrdhService::LearnFrom(const std::shared_ptr<SceneEntry>& e, const SceneSnapshot& snap, std::span<const Ray> sample, StatsMode stats) {
  if (stats != StatsMode::kOff) learning_.Observe(snap, LearningPolicy::ObservedPart(sample));
  e->AddRays(sample, store_.limits().ray_set_cap).IgnoreError();  // written at the next SubmitRays, rebuild or shutdown; NOT_FOUND once deleted
  MaybeAutoRebuild(e);
}

namespace {
/// A batch's rays as the request carries them: 32-byte records where they lie (the client's
/// region, or the request's bytes), not yet copied or checked.
absl::StatusOr<std::span<const uint8_t>> BytesOf(const std::string& field) {
  if (field.size() % sizeof(Ray) != 0)
    return absl::InvalidArgumentError(absl::StrCat("rays: ", field.size(), " bytes is not a whole number of 32-byte rays"));
  return std::span<const uint8_t>(reinterpret_cast<const uint8_t*>(field.data()), field.size());
}
}  // namespace

absl::StatusOr<QueryResult> SrdhService::AnswerBatch(const SceneSnapshot& snap, std::span<const uint8_t> bytes, const QueryOptions& o,
                                                     double fraction, Clock::time_point t0, std::vector<Ray>* sample) const {
  const size_t n = bytes.size() / sizeof(Ray);
  if (n < options_.parallel_batch_rays) {  // on the handler's thread: copied whole, checked, moved, traced
    absl::StatusOr<std::vector<Ray>> rays = ParseRays(bytes, "rays");
    if (!rays.ok()) return rays.status();
    SceneFrame::Moves moves;  // a miss from beyond float's range is not sampled
    // Identity for nearly every ray; a refusal named as the blocks name theirs ("rays: ray I: ...").
    if (absl::Status f = snap.scene->frame.ToLocal(*rays, &moves); !f.ok()) return RenamedToCall(f, {});
    absl::StatusOr<QueryResult> r = AnswerOccluded(snap, *rays, o, t0);
    if (r.ok() && fraction > 0) {
      DropRays(moves.misses, &*rays);
      *sample = learning_.Sample(*rays, fraction);
    }
    return r;
  }
  // In blocks on --threads cores, each copied out of the request or the region, checked, moved
  // and traced on one thread (engine/blocks.h): the client may rewrite the region meanwhile,
  // and only the copy is checked and traced.
  QueryResult r;
  r.occluded.resize(n);
  if (o.want_steps) r.steps.resize(n);
  BlockedCall call{.options = o, .sample_fraction = fraction};
  const GatherBlock gather = [&](size_t b, size_t e, std::vector<Ray>& rays, std::vector<uint32_t>& index_of) {
    rays.resize(e - b);
    std::memcpy(rays.data(), bytes.data() + b * sizeof(Ray), (e - b) * sizeof(Ray));
    index_of.resize(e - b);
    for (size_t i = b; i < e; ++i) index_of[i - b] = static_cast<uint32_t>(i);
  };
  absl::StatusOr<BlockedResult> blocked = AnswerOccludedInBlocks(snap, n, call, gather, r.occluded.data(), o.want_steps ? r.steps.data() : nullptr, t0);
  if (!blocked.ok()) return blocked.status();
  r.kind = blocked->kind;
  r.precision = blocked->precision;
  r.stats = blocked->stats;
  *sample = std::move(blocked->sampled);
  return r;
}

absl::Status SrdhService::ServeOccluded(const RequestOrigin& from, const v1::OccludedRequest& req, v1::OccludedResponse* out,
                                        const Caller& caller, bool* clamp_noted) {
  auto t0 = Clock::now();
  absl::StatusOr<std::shared_ptr<SceneEntry>> entry = store_.Get(req.scene_id(), from.LoadCancelled());
  if (!entry.ok()) return from.LoadStatus(entry.status());
  std::shared_ptr<Region> region;  // held for this call: an unregister meanwhile unmaps after it
  absl::StatusOr<std::span<const uint8_t>> bytes;
  if (req.has_shm()) {
    absl::StatusOr<std::shared_ptr<Region>> r = SharedRegion(from, req, caller);
    if (!r.ok()) return r.status();
    region = std::move(*r);
    if (absl::Status s = CheckBatch(req.shm().ray_count(), store_.limits()); !s.ok()) return s;
    bytes = region->RayBytes(req.shm().rays_offset(), req.shm().ray_count());
  } else {
    if (absl::Status s = CheckBatch(req.rays().size() / sizeof(Ray), store_.limits()); !s.ok()) return s;
    bytes = BytesOf(req.rays());
  }
  if (!bytes.ok()) return bytes.status();
  std::shared_ptr<const SceneSnapshot> snap = (*entry)->Snapshot();  // held for this call
  if (!(req.sample_fraction() >= 0 && req.sample_fraction() <= 1))  // NaN fails both
    return absl::InvalidArgumentError(absl::StrCat("sample_fraction: ", req.sample_fraction(), " is not in [0, 1]"));
  QueryOptions o;
  QueryDefaults defaults{(*entry)->DefaultPrecision().value_or(options_.precision), options_.alpha, options_.stats};
  if (absl::Status s = ToQueryOptions(req, defaults, &o); !s.ok()) return s;
  o.threads = ThreadsFor(bytes->size() / sizeof(Ray));
  // The deadline is checked here too, not only through IsCancelled(): gRPC's timer may fire
  // after a fast batch is done, and a passed deadline must not answer OK.
  o.cancelled = [from] { return from.Gone(); };
  const double fraction = SampleShareOf(from, req, caller, clamp_noted);
  auto t1 = Clock::now();
  std::vector<Ray> sample;
  absl::StatusOr<QueryResult> r = AnswerBatch(*snap, *bytes, o, fraction, t0, &sample);
  if (!r.ok() && r.status().code() == absl::StatusCode::kCancelled && from.DeadlinePassed())
    return absl::DeadlineExceededError("the call's deadline passed before its rays were answered");
  if (!r.ok()) return r.status();
  auto t2 = Clock::now();
  ToProto(*r, o, snap->version, req.batch(), out);
  if (region) {
    if (absl::Status s = region->WriteAnswers(req.shm().answers_offset(), out->occluded()); !s.ok()) return s;
    out->clear_occluded();
    (from.kind() == RequestOrigin::Kind::kDoorbell ? doorbell_batches_ : shm_batches_).fetch_add(1, std::memory_order_relaxed);
  }
  if (req.want_timing()) {
    auto ms = [](Clock::time_point a, Clock::time_point b) { return std::chrono::duration<double, std::milli>(b - a).count(); };
    auto t3 = Clock::now();
    out->mutable_timing()->set_unpack_ms(ms(t0, t1));
    out->mutable_timing()->set_trace_ms(ms(t1, t2));
    out->mutable_timing()->set_pack_ms(ms(t2, t3));
    out->mutable_timing()->set_handler_ms(ms(t0, t3));
  }
  if (!sample.empty()) LearnFrom(*entry, *snap, sample, o.stats);
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<Region>> SrdhService::SharedRegion(const RequestOrigin& from, const v1::OccludedRequest& req,
                                                                  const Caller& caller) const {
  if (!req.rays().empty()) return absl::InvalidArgumentError("rays and shm: a batch names its rays one way");
  if (!options_.shared_memory) return absl::FailedPreconditionError("shm: shared memory is off on this server (--shared-memory false)");
  if (!from.Local()) return absl::PermissionDeniedError(absl::StrCat("shm: only over a unix socket or loopback, not from ", from.Peer()));
  absl::StatusOr<std::shared_ptr<Region>> region = region_calls_.Find(req.shm().region_id(), caller.identity);
  if (!region.ok()) return region.status();
  const v1::SharedBatch& b = req.shm();
  if (b.ray_count() > (*region)->size() / sizeof(Ray) || !WithinRegion((*region)->size(), b.answers_offset(), (b.ray_count() + 7) / 8))
    return absl::OutOfRangeError(absl::StrCat("shm: the answers of ", b.ray_count(), " rays at byte ", b.answers_offset(),
                                              " do not lie within region ", b.region_id(), " of ", (*region)->size(), " bytes"));
  return region;
}

grpc::Status SrdhService::Occluded(grpc::ServerContext* ctx, const v1::OccludedRequest* req, v1::OccludedResponse* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<Caller> caller = Admit(ctx, "Occluded");
  if (!caller.ok()) return ToGrpc(caller.status());
  bool clamp_noted = false;
  return ToGrpc(ServeOccluded(RequestOrigin::Call(*ctx), *req, out, *caller, &clamp_noted));
}

grpc::Status SrdhService::OccludedStream(grpc::ServerContext* ctx, grpc::ServerReaderWriter<v1::OccludedResponse, v1::OccludedRequest>* stream) {
  InFlight in_flight(calls_in_flight_);
  Caller caller;
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "OccludedStream", &caller);
  if (!h.ok()) return ToGrpc(h.status());
  bool clamp_noted = false;
  const RequestOrigin from = RequestOrigin::Call(*ctx);
  return ServeStream(stream, **h, [&](const v1::OccludedRequest& req, v1::OccludedResponse* out) {
    return ServeOccluded(from, req, out, caller, &clamp_noted);
  });
}

absl::Status SrdhService::ServeIntersect(const RequestOrigin& from, const v1::IntersectRequest& req, v1::IntersectResponse* out) {
  absl::StatusOr<std::shared_ptr<SceneEntry>> entry = store_.Get(req.scene_id(), from.LoadCancelled());
  if (!entry.ok()) return from.LoadStatus(entry.status());
  if (absl::Status s = CheckBatch(req.rays().size() / sizeof(Ray), store_.limits()); !s.ok()) return s;
  absl::StatusOr<std::vector<Ray>> rays = UnpackRays(req.rays(), "rays");
  if (!rays.ok()) return rays.status();
  std::shared_ptr<const SceneSnapshot> snap = (*entry)->Snapshot();
  SceneFrame::Moves moves;
  if (absl::Status f = snap->scene->frame.ToLocal(*rays, &moves); !f.ok()) return f;  // t is the same in both frames
  IntersectResult hits = AnswerIntersect(*snap, *rays, ThreadsFor(rays->size()));
  if (absl::Status s = HitsToWorld(moves, &hits); !s.ok()) return s;
  ToProto(hits, req.packed_only(), req.batch(), out);
  return from.Cancelled();
}

grpc::Status SrdhService::Intersect(grpc::ServerContext* ctx, const v1::IntersectRequest* req, v1::IntersectResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::StatusOr<Caller> c = Admit(ctx, "Intersect"); !c.ok()) return ToGrpc(c.status());
  return ToGrpc(ServeIntersect(RequestOrigin::Call(*ctx), *req, out));
}

grpc::Status SrdhService::IntersectStream(grpc::ServerContext* ctx, grpc::ServerReaderWriter<v1::IntersectResponse, v1::IntersectRequest>* stream) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "IntersectStream");
  if (!h.ok()) return ToGrpc(h.status());
  const RequestOrigin from = RequestOrigin::Call(*ctx);
  return ServeStream(stream, **h, [&](const v1::IntersectRequest& req, v1::IntersectResponse* out) { return ServeIntersect(from, req, out); });
}

// --- Ray sets and rebuilds ------------------------------------------------------------------

void SrdhService::MaybeAutoRebuild(const std::shared_ptr<SceneEntry>& e) {
  if (!learning_.auto_rebuild() || rebuilds_.Busy(e->id())) return;
  std::shared_ptr<const SceneSnapshot> snap = e->Snapshot();
  RebuildDecision d = learning_.Decide(e->RaySetSize(), e->RaysSinceBuild(), *snap);
  if (d.why == RebuildDecision::kDrift)
    std::fprintf(stderr, "srdh-server: scene %s v%llu: the step reduction on live rays fell from %.1f%% to %.1f%%: rebuilding\n",
                 e->id().c_str(), (unsigned long long)snap->version, 100 * d.baseline, 100 * d.last_window);
  if (d.rebuild()) rebuilds_.Start(e).IgnoreError();
}

grpc::Status SrdhService::SubmitRays(grpc::ServerContext* ctx, grpc::ServerReader<v1::SubmitRaysRequest>* reader, v1::SubmitRaysResponse* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "SubmitRays");
  if (!h.ok()) return ToGrpc(h.status());
  v1::SubmitRaysRequest req;
  std::shared_ptr<SceneEntry> entry;
  std::vector<Ray> staged;
  uint64_t index = 0;
  // All or nothing: every message is checked and staged first; the set changes (in memory
  // and on disk, in that order of durability) only when the whole stream was good.
  const uint64_t max_rays = std::max(store_.limits().max_rays_per_batch, store_.limits().ray_set_cap);
  while ((*h)->Wait(true, [&] { return reader->Read(&req); })) {
    if (!entry) {
      absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Get(req.scene_id(), CallGone(ctx));
      if (!e.ok()) return ToGrpc(e.status());
      entry = *e;
    } else if (!req.scene_id().empty() && req.scene_id() != entry->id()) {
      return ToGrpc(absl::InvalidArgumentError(absl::StrCat("message ", index, ": scene_id differs from the stream's first; one stream feeds one scene")));
    }
    absl::StatusOr<std::vector<Ray>> rays = UnpackRays(req.rays(), absl::StrCat("message ", index, " rays").c_str());
    if (!rays.ok()) return ToGrpc(rays.status());
    // The ray set is kept in the scene's frame, as the trees are.
    SceneFrame::Moves moves;  // a miss from beyond float's range teaches nothing: dropped
    if (absl::Status f = entry->Snapshot()->scene->frame.ToLocal(*rays, &moves); !f.ok())
      return ToGrpc(absl::InvalidArgumentError(absl::StrCat("message ", index, " rays: ", f.message())));
    DropRays(moves.misses, &*rays);
    if (staged.size() + rays->size() > max_rays)
      return ToGrpc(absl::ResourceExhaustedError(absl::StrCat("message ", index, ": one SubmitRays call takes at most ", max_rays,
                                                              " rays (max of --max-rays-per-batch and --ray-set-cap); nothing was applied")));
    staged.insert(staged.end(), rays->begin(), rays->end());
    ++index;
    if (absl::Status c = Cancelled(ctx); !c.ok()) return (*h)->Finish(ToGrpc(c));
  }
  if (grpc::Status idle = (*h)->Finish(grpc::Status::OK); !idle.ok()) return idle;  // ended idle: nothing was applied
  if (!entry) return ToGrpc(absl::InvalidArgumentError("scene_id: no message named a scene"));
  absl::StatusOr<uint64_t> size = entry->AddRaysDurably(staged, store_.limits().ray_set_cap);  // durable before we say so
  if (!size.ok()) return ToGrpc(size.status());
  out->set_accepted(staged.size());
  out->set_ray_set_size(*size);
  out->set_capacity(store_.limits().ray_set_cap);
  MaybeAutoRebuild(entry);
  return grpc::Status::OK;
}

grpc::Status SrdhService::Rebuild(grpc::ServerContext* ctx, const v1::RebuildRequest* req, v1::RebuildResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::StatusOr<Caller> c = Admit(ctx, "Rebuild"); !c.ok()) return ToGrpc(c.status());
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Get(req->scene_id(), CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  absl::StatusOr<std::string> job = rebuilds_.Start(*e);
  if (!job.ok()) return ToGrpc(job.status());
  out->set_job_id(*job);
  return grpc::Status::OK;
}

grpc::Status SrdhService::WatchRebuild(grpc::ServerContext* ctx, const v1::WatchRebuildRequest* req, grpc::ServerWriter<v1::RebuildStatus>* writer) {
  InFlight in_flight(calls_in_flight_);
  // The client sends nothing after its request: only a Write it does not take counts as idle.
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "WatchRebuild");
  if (!h.ok()) return ToGrpc(h.status());
  uint64_t seen = std::numeric_limits<uint64_t>::max();
  double last_progress = -1;
  for (;;) {
    if (ctx->IsCancelled()) return (*h)->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "watch cancelled"));
    absl::StatusOr<JobStatus> s = rebuilds_.Wait(req->job_id(), seen, Clock::now() + std::chrono::milliseconds(250));
    if (!s.ok()) return ToGrpc(s.status());
    if (s->seq != seen || s->progress != last_progress) {
      v1::RebuildStatus m;
      ToProto(ReportJob(store_, *s), &m);
      if (!(*h)->Wait(false, [&] { return writer->Write(m); })) return (*h)->Finish(grpc::Status::OK);
      seen = s->seq;
      last_progress = s->progress;
    }
    if (s->Final()) return grpc::Status::OK;
  }
}

// --- Statistics -----------------------------------------------------------------------------

grpc::Status SrdhService::GetStats(grpc::ServerContext* ctx, const v1::GetStatsRequest* req, v1::GetStatsResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::StatusOr<Caller> c = Admit(ctx, "GetStats"); !c.ok()) return ToGrpc(c.status());
  if (!req->scene_id().empty() && !store_.Has(req->scene_id()))
    return ToGrpc(absl::NotFoundError(absl::StrCat("scene '", req->scene_id().substr(0, 100), "' not found")));
  StatsReport report = stats_.Report(req->scene_id());
  ToProto(report, out);
  ToProto(report.server, out->mutable_shm());
  return grpc::Status::OK;
}

// --- Shared memory --------------------------------------------------------------------------

grpc::Status SrdhService::RegisterRegion(grpc::ServerContext* ctx,
                                         grpc::ServerReaderWriter<v1::RegisterRegionResponse, v1::RegisterRegionRequest>* stream) {
  InFlight in_flight(calls_in_flight_);
  Caller caller;
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "RegisterRegion", &caller);
  if (!h.ok()) return ToGrpc(h.status());
  // A rung batch is Occluded's: the caller was admitted here (the write role, above
  // Occluded's), and tokens do not change while the server runs.
  return region_calls_.Serve(ctx, stream, **h, caller, [this, caller](const v1::OccludedRequest& r, v1::OccludedResponse* out) {
    bool clamp_noted = false;  // stays so: a doorbell's answer has no metadata to note it in
    return ServeOccluded(RequestOrigin::Doorbell(r.shm().region_id()), r, out, caller, &clamp_noted);
  });
}

void SrdhService::EndRegions() { region_calls_.EndAll(); }

}  // namespace srdh::service

// --- Attached clients -----------------------------------------------------------------------

namespace srdh::service {
namespace {

constexpr auto kWatchPoll = std::chrono::milliseconds(100);

}  // namespace

grpc::Status SrdhService::WatchTree(grpc::ServerContext* ctx, const v1::WatchTreeRequest* req, grpc::ServerWriter<v1::TreeUpdate>* writer) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, "WatchTree");
  if (!h.ok()) return ToGrpc(h.status());
  absl::StatusOr<std::shared_ptr<SceneEntry>> first = store_.Get(req->scene_id(), CallGone(ctx));
  if (!first.ok()) return ToGrpc(LoadStatus(ctx, first.status()));
  const std::string id = (*first)->id();
  first->reset();  // held only while sending: the store may evict the scene between versions
  attached_.Count(id, [](AttachedReport& a) { ++a.watchers; });
  // At once, so that a client knows the watch is taken before any version is due.
  ctx->AddInitialMetadata("srdh-watch", std::to_string(req->after_version()));
  writer->SendInitialMetadata();
  struct Leave {
    SrdhService* s;
    std::string id;
    ~Leave() { s->attached_.Count(id, [](AttachedReport& a) { --a.watchers; }); }
  } leave{this, id};
  uint64_t sent = req->after_version();
  while (!ctx->IsCancelled()) {
    absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Get(id, CallGone(ctx));
    if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));  // deleted: NOT_FOUND ends the watch
    std::shared_ptr<const SceneSnapshot> snap = (*e)->Snapshot();
    e->reset();
    if (snap->version > sent) {
      std::shared_ptr<const std::vector<uint8_t>> b = attached_.Bundle(id, *snap);
      if (b->size() > kMaxTreeBundleBytes)
        return ToGrpc(absl::ResourceExhaustedError(absl::StrCat("version ", snap->version, "'s tree bundle of ", b->size(), " bytes is over 4 GiB")));
      // Counted before the write: the client may read the bundle and ask for the stats before
      // the write returns here. A write that fails takes the count back.
      const auto count = [&](int64_t n) {
        attached_.Count(id, [&](AttachedReport& a) {
          a.bundles_sent += n;
          a.bundle_bytes_sent += n * static_cast<int64_t>(b->size());
        });
      };
      count(1);
      if (!SendTreeBundle(writer, **h, snap->version, *b)) {
        count(-1);
        return (*h)->Finish(grpc::Status::OK);
      }
      sent = snap->version;
    }
    std::this_thread::sleep_for(kWatchPoll);
  }
  return (*h)->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "watch cancelled"));
}

grpc::Status SrdhService::ReportTraffic(grpc::ServerContext* ctx, const v1::ReportTrafficRequest* req, v1::ReportTrafficResponse* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<Caller> caller = Admit(ctx, "ReportTraffic");
  if (!caller.ok()) return ToGrpc(caller.status());
  if (req->client().size() > 128) return ToGrpc(absl::InvalidArgumentError("client: over 128 bytes"));
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Get(req->scene_id(), CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  if (absl::Status s = CheckBatch(req->sampled_rays().size() / sizeof(Ray), store_.limits()); !s.ok()) return ToGrpc(s);
  absl::StatusOr<std::vector<Ray>> rays = UnpackRays(req->sampled_rays(), "sampled_rays");
  if (!rays.ok()) return ToGrpc(rays.status());
  // Sampled rays write the ray set: below the write role, at most what --sample-traffic would
  // have sampled of the rays reported answered (as Occluded's sample_fraction is clamped).
  if (uint64_t kept = learning_.ReportedKept(rays->size(), req->rays_answered(), caller->role); kept < rays->size()) {
    rays->resize(kept);
    sample_clamped_.fetch_add(1, std::memory_order_relaxed);
  }
  std::shared_ptr<const SceneSnapshot> snap = (*e)->Snapshot();
  if (!rays->empty()) {
    learning_.Observe(*snap, *rays);  // live traffic, as a query's sample
    (*e)->AddRays(*rays, store_.limits().ray_set_cap).IgnoreError();
    MaybeAutoRebuild(*e);
  }
  attached_.Count((*e)->id(), [&](AttachedReport& a) {
    a.rays_answered += req->rays_answered();
    a.batches += req->batches();
    a.rays_sampled += rays->size();
    ++a.reports;
  });
  out->set_rays_accepted(rays->size());
  out->set_ray_set_size((*e)->RaySetSize());
  out->set_version(snap->version);
  return grpc::Status::OK;
}

}  // namespace srdh::service

#include "service/srdh_service.h"

#include <grpc/grpc.h>

#include "core/util/hash.h"

#include <chrono>
#include <cstdio>
#include <limits>

#include "absl/strings/str_cat.h"
#include "core/bvh/traverse.h"
#include "core/embree/device.h"
#include "core/trace.h"
#include "service/convert.h"
#include "engine/query_engine.h"
#include <algorithm>

namespace srdh::service {
namespace {

using Clock = std::chrono::steady_clock;

absl::Status CheckBatch(size_t rays, const ServerLimits& limits) {
  if (rays > limits.max_rays_per_batch)
    return absl::ResourceExhaustedError(absl::StrCat("rays per batch limit: ", rays, " rays exceeds --max-rays-per-batch ", limits.max_rays_per_batch));
  return absl::OkStatus();
}

/// What a scene load asks while it runs: whether the call has gone (cancelled, or its
/// deadline passed).
LoadCancel CallGone(grpc::ServerContext* ctx) {
  if (!ctx) return nullptr;
  return [ctx] { return ctx->IsCancelled() || ctx->deadline() <= std::chrono::system_clock::now(); };
}

/// A load stopped because its call's deadline passed answers DEADLINE_EXCEEDED.
absl::Status LoadStatus(grpc::ServerContext* ctx, absl::Status s) {
  if (s.code() == absl::StatusCode::kCancelled && ctx && ctx->deadline() <= std::chrono::system_clock::now())
    return absl::DeadlineExceededError(absl::StrCat("the call's deadline passed: ", s.message()));
  return s;
}

absl::Status Cancelled(grpc::ServerContext* ctx) {
  if (ctx && ctx->IsCancelled()) return absl::CancelledError("the call was cancelled or its deadline passed");
  return absl::OkStatus();
}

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

/// Whether a log line of a kind last written at `last` (steady ns) may be written now: at
/// most one a minute, so that a client repeating a refused thing cannot flood the log.
bool LogAllowed(std::atomic<int64_t>& last) {
  int64_t now = Clock::now().time_since_epoch().count(), prev = last.load(std::memory_order_relaxed);
  constexpr int64_t kMinute = std::chrono::duration_cast<Clock::duration>(std::chrono::minutes(1)).count();
  return (prev == 0 || now - prev >= kMinute) && last.compare_exchange_strong(prev, now);
}

}  // namespace

// --- StreamTable ---------------------------------------------------------------------------

StreamTable::StreamTable(double idle_seconds, int max_per_client) : idle_seconds_(idle_seconds), max_per_client_(max_per_client) {
  if (idle_seconds_ > 0) watchdog_ = std::thread([this] { Watch(); });
}

StreamTable::~StreamTable() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
  }
  cv_.notify_all();
  if (watchdog_.joinable()) watchdog_.join();
}

int64_t StreamTable::Now() { return Clock::now().time_since_epoch().count(); }

absl::StatusOr<std::unique_ptr<StreamTable::Handle>> StreamTable::Open(grpc::ServerContext* ctx, const std::string& identity, const char* rpc) {
  auto e = std::make_shared<Entry>();
  e->ctx = ctx;
  e->identity = identity;
  e->rpc = rpc;
  {
    std::lock_guard<std::mutex> lock(mu_);
    int& held = per_client_[identity];
    if (max_per_client_ > 0 && held >= max_per_client_) {
      if (held == 0) per_client_.erase(identity);
      refused_.fetch_add(1, std::memory_order_relaxed);
      return absl::ResourceExhaustedError(absl::StrCat("streams per client limit: ", rpc, ": this client (", identity, ") holds ", held,
                                                       " streams open, --max-streams-per-client ", max_per_client_,
                                                       "; finish or close one first"));
    }
    ++held;
    entries_.emplace(e.get(), e);
  }
  return std::make_unique<Handle>(*this, std::move(e));
}

void StreamTable::Close(const std::shared_ptr<Entry>& e) {
  std::lock_guard<std::mutex> lock(mu_);  // the watchdog ends calls under it: the context lives until here
  entries_.erase(e.get());
  auto it = per_client_.find(e->identity);
  if (it != per_client_.end() && --it->second <= 0) per_client_.erase(it);
}

uint64_t StreamTable::open() const {
  std::lock_guard<std::mutex> lock(mu_);
  return entries_.size();
}

std::string StreamTable::IdleMessage(const Entry& e) const {
  return absl::StrCat(e.rpc, ": idle for ", idle_seconds_, " s (", e.reading ? "no message from the client" : "the client took no answer",
                      "; --stream-idle-seconds ", idle_seconds_, "): the stream was ended to free its handler thread; open a new one when there is work");
}

void StreamTable::Watch() {
  const int64_t idle_ns = static_cast<int64_t>(idle_seconds_ * 1e9);
  const auto period = std::chrono::duration<double>(std::clamp(idle_seconds_ / 4, 0.05, 1.0));
  std::atomic<int64_t> last_log{0};
  std::unique_lock<std::mutex> lock(mu_);
  while (!cv_.wait_for(lock, period, [&] { return stopping_; })) {
    const int64_t now = Now();
    uint64_t ended = 0;
    std::string example;
    for (auto& [p, e] : entries_) {
      int64_t since = e->waiting_since_ns.load(std::memory_order_relaxed);
      if (since == 0 || now - since < idle_ns || e->ended_idle) continue;
      e->ended_idle = true;
      std::string message = IdleMessage(*e);
      // What TryCancel does, with a status that says why (TryCancel's is a bare CANCELLED).
      if (grpc_call* call = e->ctx ? e->ctx->c_call() : nullptr) grpc_call_cancel_with_status(call, GRPC_STATUS_DEADLINE_EXCEEDED, message.c_str(), nullptr);
      idle_ended_.fetch_add(1, std::memory_order_relaxed);
      if (ended++ == 0) example = absl::StrCat(e->rpc, " of ", e->identity);
    }
    if (ended > 0 && LogAllowed(last_log))
      std::fprintf(stderr, "srdh-server: %llu stream(s) idle past --stream-idle-seconds %g ended (e.g. %s); %llu since start\n",
                   (unsigned long long)ended, idle_seconds_, example.c_str(), (unsigned long long)idle_ended_.load());
  }
}

StreamTable::Handle::~Handle() { table_.Close(e_); }

grpc::Status StreamTable::Handle::Finish(grpc::Status s) const {
  if (e_->ended_idle) return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, table_.IdleMessage(*e_));
  return s;
}

// --- SrdhService ----------------------------------------------------------------------------

absl::StatusOr<std::unique_ptr<StreamTable::Handle>> SrdhService::OpenStream(grpc::ServerContext* ctx, Role needed, const char* what,
                                                                             Caller* caller) {
  absl::StatusOr<Caller> c = auth_.Authenticate(ctx, needed, what);
  if (!c.ok()) return c.status();
  if (caller) *caller = *c;
  return streams_.Open(ctx, c->identity, what);
}

CallCounts SrdhService::Counts() const {
  CallCounts c;
  c.calls_in_flight = calls_in_flight_.load(std::memory_order_relaxed);
  c.streams_open = streams_.open();
  c.streams_refused = streams_.refused();
  c.streams_idle_ended = streams_.idle_ended();
  c.sample_clamped = sample_clamped_.load(std::memory_order_relaxed);
  return c;
}

grpc::Status SrdhService::UploadScene(grpc::ServerContext* ctx, grpc::ServerReader<v1::UploadSceneChunk>* reader, v1::SceneInfo* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, Role::kWrite, "UploadScene");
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
        s = (*up)->BeginRaw(h.positions(), h.indices(), h.name());
      } else {
        std::vector<StoredFile> files;
        for (const auto& f : h.files()) files.push_back({f.path(), f.size()});
        s = (*up)->Begin(h.main_file(), std::move(files), h.name());
      }
      switch (h.default_precision()) {
        case v1::PRECISION_DEFAULT: break;
        case v1::PRECISION_FAST: (*up)->SetDefaultPrecision(Precision::kFast); break;
        case v1::PRECISION_ROBUST: (*up)->SetDefaultPrecision(Precision::kRobust); break;
        default:
          return ToGrpc(absl::InvalidArgumentError(absl::StrCat("default_precision: unknown value ", static_cast<int>(h.default_precision()))));
      }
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
  bool already = false;
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Commit(std::move(*up), &already, CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  FillSceneInfo(**e, out);
  out->set_already_stored(already);
  return grpc::Status::OK;
}

grpc::Status SrdhService::ListScenes(grpc::ServerContext* ctx, const v1::ListScenesRequest*, v1::ListScenesResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::Status a = auth_.Check(ctx, Role::kQuery, "ListScenes"); !a.ok()) return ToGrpc(a);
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
  if (absl::Status a = auth_.Check(ctx, Role::kQuery, "GetScene"); !a.ok()) return ToGrpc(a);
  auto e = store_.Get(req->scene_id(), CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  FillSceneInfo(**e, out);
  return grpc::Status::OK;
}

grpc::Status SrdhService::DeleteScene(grpc::ServerContext* ctx, const v1::DeleteSceneRequest* req, v1::DeleteSceneResponse*) {
  InFlight in_flight(calls_in_flight_);
  if (absl::Status a = auth_.Check(ctx, Role::kAdmin, "DeleteScene"); !a.ok()) return ToGrpc(a);
  absl::Status s = LoadStatus(ctx, store_.Delete(req->scene_id(), CallGone(ctx)));
  if (s.ok()) rebuilds_.CancelScene(req->scene_id());  // its running rebuild stops and lets go of the scene
  return ToGrpc(s);
}

absl::Status SrdhService::AnswerOccluded(grpc::ServerContext* ctx, const v1::OccludedRequest& req, v1::OccludedResponse* out,
                                         const Caller& caller, bool* clamp_noted) {
  auto t0 = Clock::now();
  absl::StatusOr<std::shared_ptr<SceneEntry>> entry = store_.Get(req.scene_id(), CallGone(ctx));
  if (!entry.ok()) return LoadStatus(ctx, entry.status());
  if (absl::Status s = CheckBatch(req.rays().size() / sizeof(Ray), store_.limits()); !s.ok()) return s;
  absl::StatusOr<std::vector<Ray>> rays = UnpackRays(req.rays(), "rays");
  if (!rays.ok()) return rays.status();
  std::shared_ptr<const SceneSnapshot> snap = (*entry)->Snapshot();  // held for this call
  if (absl::Status f = snap->scene->frame.ToLocal(*rays); !f.ok()) return f;  // identity for nearly every scene
  if (!(req.sample_fraction() >= 0 && req.sample_fraction() <= 1))  // NaN fails both
    return absl::InvalidArgumentError(absl::StrCat("sample_fraction: ", req.sample_fraction(), " is not in [0, 1]"));
  QueryOptions o;
  o.scene_id = req.scene_id();
  o.tree = static_cast<TreeId>(req.tree());
  if (req.tree() != v1::TREE_AUTO) {
    o.kernel = ToKernel(req.kernel());
    if (!o.kernel) return absl::InvalidArgumentError(absl::StrCat("kernel: unknown value ", static_cast<int>(req.kernel())));
  }
  switch (req.layout()) {
    case v1::LAYOUT_DEFAULT: break;
    case v1::LAYOUT_BINARY: o.layout = KindLayout::kBinary; break;
    case v1::LAYOUT_WIDE: o.layout = KindLayout::kWide; break;
    case v1::LAYOUT_STREAM: o.layout = KindLayout::kStream; break;
    default: return absl::InvalidArgumentError(absl::StrCat("layout: unknown value ", static_cast<int>(req.layout())));
  }
  o.want_steps = req.want_steps();
  switch (req.precision()) {
    case v1::PRECISION_DEFAULT: o.precision = (*entry)->DefaultPrecision().value_or(options_.precision); break;
    case v1::PRECISION_FAST: o.precision = Precision::kFast; break;
    case v1::PRECISION_ROBUST: o.precision = Precision::kRobust; break;
    default: return absl::InvalidArgumentError(absl::StrCat("precision: unknown value ", static_cast<int>(req.precision())));
  }
  switch (req.alpha()) {
    case v1::ALPHA_DEFAULT: o.alpha = options_.alpha; break;
    case v1::ALPHA_EXACT: o.alpha = AlphaMode::kExact; break;
    case v1::ALPHA_OPAQUE: o.alpha = AlphaMode::kOpaque; break;
    default: return absl::InvalidArgumentError(absl::StrCat("alpha: unknown value ", static_cast<int>(req.alpha())));
  }
  switch (req.stats()) {
    case v1::STATS_DEFAULT: o.stats = options_.stats; break;
    case v1::STATS_SAMPLED: o.stats = StatsMode::kSampled; break;
    case v1::STATS_EXACT: o.stats = StatsMode::kExact; break;
    case v1::STATS_OFF: o.stats = StatsMode::kOff; break;
    default: return absl::InvalidArgumentError(absl::StrCat("stats: unknown value ", static_cast<int>(req.stats())));
  }
  o.seed = req.batch() + 1;
  o.threads = rays->size() >= options_.parallel_batch_rays ? options_.threads : 1;
  // The deadline is checked here too, not only through IsCancelled(): gRPC's timer may fire
  // after a fast batch is done, and a passed deadline must not answer OK.
  auto deadline_passed = [ctx] { return ctx && ctx->deadline() <= std::chrono::system_clock::now(); };
  o.cancelled = [ctx, deadline_passed] { return ctx && (ctx->IsCancelled() || deadline_passed()); };
  absl::StatusOr<QueryResult> r = srdh::service::AnswerOccluded(*snap, *rays, o, t0);
  if (!r.ok() && r.status().code() == absl::StatusCode::kCancelled && deadline_passed())
    return absl::DeadlineExceededError("the call's deadline passed before its rays were answered");
  if (!r.ok()) return r.status();
  const std::vector<uint8_t>& occ = r->occluded;
  const std::vector<uint32_t>& steps = r->steps;
  const TraceStats& st = r->stats;
  v1::Tree tree = static_cast<v1::Tree>(r->kind->tree);
  v1::Layout layout = v1::LAYOUT_DEFAULT;  // Embree's
  switch (r->kind->layout) {
    case KindLayout::kBinary: layout = v1::LAYOUT_BINARY; break;
    case KindLayout::kWide: layout = v1::LAYOUT_WIDE; break;
    case KindLayout::kStream: layout = v1::LAYOUT_STREAM; break;
    case KindLayout::kEmbree: break;
  }
  out->set_occluded(PackBits(occ));
  out->set_batch(req.batch());
  out->set_ray_count(static_cast<uint32_t>(rays->size()));
  out->set_occluded_count(st.occluded);
  out->set_traversal_steps(st.counters.traversal_steps);
  for (uint32_t s : steps) out->add_steps(s);
  out->set_version(snap->version);
  out->set_tree(tree);
  out->set_layout(layout);
  out->set_precision(tree == v1::TREE_EMBREE || o.precision == Precision::kRobust ? v1::PRECISION_ROBUST : v1::PRECISION_FAST);
  out->set_alpha(o.alpha == AlphaMode::kOpaque ? v1::ALPHA_OPAQUE : v1::ALPHA_EXACT);
  out->set_stats(static_cast<v1::StatsMode>(o.stats));
  out->set_wide_nodes(st.wide_nodes);
  double fraction = req.sample_fraction() > 0 ? req.sample_fraction() : options_.sample_traffic;
  // Sampling a query's rays in writes the ray set (and may start a rebuild): SubmitRays'
  // role. Below it, a caller samples at most what the server's --sample-traffic does; the
  // query is answered all the same, and its trailing metadata says what applied.
  if (static_cast<int>(caller.role) < static_cast<int>(Role::kWrite) && fraction > options_.sample_traffic) {
    sample_clamped_.fetch_add(1, std::memory_order_relaxed);
    if (ctx && !*clamp_noted) {
      ctx->AddTrailingMetadata(kSampleClampedKey, absl::StrCat("asked ", fraction, ", applied ", options_.sample_traffic,
                                                                " (--sample-traffic): sampling more needs the write role"));
      *clamp_noted = true;
    }
    if (LogAllowed(last_clamp_log_ns_))
      std::fprintf(stderr, "srdh-server: %s (role %s) asked sample_fraction %g; lowered to --sample-traffic %g (%llu such requests since start)\n",
                   caller.identity.c_str(), RoleName(caller.role), fraction, options_.sample_traffic,
                   (unsigned long long)sample_clamped_.load());
    fraction = options_.sample_traffic;
  }
  if (fraction > 0 && !rays->empty()) {
    // Each ray independently with probability `fraction` (a hash of a per-call salt and its
    // index): a fixed stride would keep one light of every pixel when it divides the number
    // of lights.
    static std::atomic<uint64_t> calls{0};
    uint64_t salt = SplitMix64(calls.fetch_add(1, std::memory_order_relaxed) + 0x5a17);
    double p = std::min(1.0, fraction);
    std::vector<Ray> sample;
    for (size_t i = 0; i < rays->size(); ++i)
      if (static_cast<double>(SplitMix64(salt ^ i) >> 11) * 0x1p-53 < p) sample.push_back((*rays)[i]);
    if (o.stats != StatsMode::kOff) ObserveSteps(*snap, sample);
    (*entry)->AddRays(sample, store_.limits().ray_set_cap).IgnoreError();  // written at the next SubmitRays, rebuild or shutdown; NOT_FOUND once deleted
    MaybeAutoRebuild(*entry);
  }
  return absl::OkStatus();
}

grpc::Status SrdhService::Occluded(grpc::ServerContext* ctx, const v1::OccludedRequest* req, v1::OccludedResponse* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<Caller> caller = auth_.Authenticate(ctx, Role::kQuery, "Occluded");
  if (!caller.ok()) return ToGrpc(caller.status());
  bool clamp_noted = false;
  return ToGrpc(AnswerOccluded(ctx, *req, out, *caller, &clamp_noted));
}

grpc::Status SrdhService::OccludedStream(grpc::ServerContext* ctx, grpc::ServerReaderWriter<v1::OccludedResponse, v1::OccludedRequest>* stream) {
  InFlight in_flight(calls_in_flight_);
  Caller caller;
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, Role::kQuery, "OccludedStream", &caller);
  if (!h.ok()) return ToGrpc(h.status());
  bool clamp_noted = false;
  return ServeStream(stream, **h, [&](const v1::OccludedRequest& req, v1::OccludedResponse* out) {
    return AnswerOccluded(ctx, req, out, caller, &clamp_noted);
  });
}

absl::Status SrdhService::AnswerIntersect(grpc::ServerContext* ctx, const v1::IntersectRequest& req, v1::IntersectResponse* out) {
  absl::StatusOr<std::shared_ptr<SceneEntry>> entry = store_.Get(req.scene_id(), CallGone(ctx));
  if (!entry.ok()) return LoadStatus(ctx, entry.status());
  if (absl::Status s = CheckBatch(req.rays().size() / sizeof(Ray), store_.limits()); !s.ok()) return s;
  absl::StatusOr<std::vector<Ray>> rays = UnpackRays(req.rays(), "rays");
  if (!rays.ok()) return rays.status();
  std::shared_ptr<const SceneSnapshot> snap = (*entry)->Snapshot();
  if (absl::Status f = snap->scene->frame.ToLocal(*rays); !f.ok()) return f;  // t is the same in both frames
  std::vector<Hit> found(rays->size());
  snap->sah_wide->Intersect(*snap->scene, *rays, {.threads = rays->size() >= options_.parallel_batch_rays ? options_.threads : 1}, found.data());
  size_t n = found.size();
  std::vector<float> t(n), uv(2 * n), normal(3 * n, 0.0f);
  std::vector<uint32_t> tri(n);
  for (size_t i = 0; i < n; ++i) {
    const Hit& h = found[i];
    bool valid = h.Valid();
    t[i] = valid ? h.t : std::numeric_limits<float>::infinity();
    tri[i] = valid ? h.triangle : Hit::kNone;
    uv[2 * i] = valid ? h.u : 0;
    uv[2 * i + 1] = valid ? h.v : 0;
    if (valid) {
      Vec3 nrm = Normalize(Cross(snap->scene->Vertex(h.triangle, 1) - snap->scene->Vertex(h.triangle, 0),
                                 snap->scene->Vertex(h.triangle, 2) - snap->scene->Vertex(h.triangle, 0)));
      normal[3 * i] = nrm.x, normal[3 * i + 1] = nrm.y, normal[3 * i + 2] = nrm.z;
    }
    if (req.packed_only()) continue;
    v1::HitRecord* rec = out->add_hits();
    rec->set_t(t[i]);
    rec->set_triangle(tri[i]);
    if (!valid) continue;
    rec->set_u(h.u);
    rec->set_v(h.v);
    rec->add_normal(normal[3 * i]), rec->add_normal(normal[3 * i + 1]), rec->add_normal(normal[3 * i + 2]);
  }
  auto bytes = [](const auto& v) { return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(v[0])); };
  out->set_t(bytes(t));
  out->set_triangle(bytes(tri));
  out->set_uv(bytes(uv));
  out->set_normal(bytes(normal));
  out->set_batch(req.batch());
  return Cancelled(ctx);
}

grpc::Status SrdhService::Intersect(grpc::ServerContext* ctx, const v1::IntersectRequest* req, v1::IntersectResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::Status a = auth_.Check(ctx, Role::kQuery, "Intersect"); !a.ok()) return ToGrpc(a);
  return ToGrpc(AnswerIntersect(ctx, *req, out));
}

grpc::Status SrdhService::IntersectStream(grpc::ServerContext* ctx, grpc::ServerReaderWriter<v1::IntersectResponse, v1::IntersectRequest>* stream) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, Role::kQuery, "IntersectStream");
  if (!h.ok()) return ToGrpc(h.status());
  return ServeStream(stream, **h, [&](const v1::IntersectRequest& req, v1::IntersectResponse* out) { return AnswerIntersect(ctx, req, out); });
}

void SrdhService::ObserveSteps(const SceneSnapshot& snap, std::span<const Ray> sample) {
  if (!snap.srdh || !snap.stats || sample.empty()) return;
  ObservedSteps& o = snap.stats->observed;
  if (o.Rays() >= ObservedSteps::kMaxRays) return;
  std::vector<uint8_t> occ(sample.size());
  uint64_t srdh = TraceOccluded(*snap.srdh, *snap.scene, sample, {.kernel = Kernel::kStored, .threads = 1}, occ.data()).counters.traversal_steps;
  uint64_t sah = TraceOccluded(*snap.sah, *snap.scene, sample, {.kernel = snap.sah_kernel, .threads = 1}, occ.data()).counters.traversal_steps;
  o.Add(sample.size(), srdh, sah, options_.drift_window_rays);
}

void SrdhService::MaybeAutoRebuild(const std::shared_ptr<SceneEntry>& e) {
  if (!options_.auto_rebuild || rebuilds_.Busy(e->id())) return;
  uint64_t size = e->RaySetSize(), fresh = e->RaysSinceBuild();
  if (fresh >= std::max<uint64_t>(options_.auto_rebuild_min_rays, size / 4)) {
    rebuilds_.Start(e).IgnoreError();
    return;
  }
  // Drift: the traffic has moved away from what the tree was trained on (a camera that
  // moved). The staleness curve (tests/bench/RESULTS.md) says how the SRDH tree's gain fades
  // with the camera's distance; once the latest window of sampled live rays shows a gain more
  // than --rebuild-drift below the first window's, and a window of fresh rays has come into
  // the ray set, rebuild.
  std::shared_ptr<const SceneSnapshot> snap = e->Snapshot();
  if (!snap->srdh || !snap->stats || options_.rebuild_drift <= 0 || fresh < options_.drift_window_rays) return;
  const ObservedSteps& o = snap->stats->observed;
  std::optional<double> drift = o.Drift();
  if (drift && *drift > options_.rebuild_drift) {
    std::fprintf(stderr, "srdh-server: scene %s v%llu: the step reduction on live rays fell from %.1f%% to %.1f%%: rebuilding\n",
                 e->id().c_str(), (unsigned long long)snap->version, 100 * o.Baseline(), 100 * o.LastWindow());
    rebuilds_.Start(e).IgnoreError();
  }
}

grpc::Status SrdhService::SubmitRays(grpc::ServerContext* ctx, grpc::ServerReader<v1::SubmitRaysRequest>* reader, v1::SubmitRaysResponse* out) {
  InFlight in_flight(calls_in_flight_);
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, Role::kWrite, "SubmitRays");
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
    if (absl::Status f = entry->Snapshot()->scene->frame.ToLocal(*rays); !f.ok())
      return ToGrpc(absl::InvalidArgumentError(absl::StrCat("message ", index, " rays: ", f.message())));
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
  if (absl::Status a = auth_.Check(ctx, Role::kWrite, "Rebuild"); !a.ok()) return ToGrpc(a);
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = store_.Get(req->scene_id(), CallGone(ctx));
  if (!e.ok()) return ToGrpc(LoadStatus(ctx, e.status()));
  absl::StatusOr<std::string> job = rebuilds_.Start(*e);
  if (!job.ok()) return ToGrpc(job.status());
  out->set_job_id(*job);
  return grpc::Status::OK;
}

void SrdhService::FillRebuildStatus(const JobStatus& s, v1::RebuildStatus* m) const {
  m->set_job_id(s.job_id);
  m->set_scene_id(s.scene_id);
  m->set_phase(static_cast<v1::Phase>(s.phase));
  m->set_progress(s.progress);
  m->set_eta_seconds(s.eta_seconds);
  m->set_ray_set_size(s.ray_set_size);
  m->set_predicted_step_reduction(s.predicted_step_reduction);
  if (s.phase == v1::PHASE_DONE)
    if (std::shared_ptr<SceneEntry> e = store_.Find(s.scene_id))
      for (const auto& v : e->History())
        if (v->version == s.version) m->set_observed_step_reduction(v->observed.Reduction());
  m->set_version(s.version);
  m->set_error(s.error);
  m->set_all_hits_ms(s.all_hits_ms);
  m->set_build_ms(s.build_ms);
  m->set_note(s.note);
  m->set_replica(store_.replica());
}

grpc::Status SrdhService::WatchRebuild(grpc::ServerContext* ctx, const v1::WatchRebuildRequest* req, grpc::ServerWriter<v1::RebuildStatus>* writer) {
  InFlight in_flight(calls_in_flight_);
  // The client sends nothing after its request: only a Write it does not take counts as idle.
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> h = OpenStream(ctx, Role::kQuery, "WatchRebuild");
  if (!h.ok()) return ToGrpc(h.status());
  uint64_t seen = std::numeric_limits<uint64_t>::max();
  double last_progress = -1;
  for (;;) {
    if (ctx->IsCancelled()) return (*h)->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "watch cancelled"));
    absl::StatusOr<JobStatus> s = rebuilds_.Wait(req->job_id(), seen, Clock::now() + std::chrono::milliseconds(250));
    if (!s.ok()) return ToGrpc(s.status());
    if (s->seq != seen || s->progress != last_progress) {
      v1::RebuildStatus m;
      FillRebuildStatus(*s, &m);
      if (!(*h)->Wait(false, [&] { return writer->Write(m); })) return (*h)->Finish(grpc::Status::OK);
      seen = s->seq;
      last_progress = s->progress;
    }
    if (s->Final()) return grpc::Status::OK;
  }
}

void SrdhService::CollectStats(const std::string& scene_id, v1::GetStatsResponse* out) const {
  for (const auto& e : store_.List()) {
    if (!scene_id.empty() && e->id() != scene_id) continue;
    v1::SceneStats* ss = out->add_scenes();
    ss->set_scene_id(e->id());
    for (const auto& vs : e->History()) {
      std::vector<std::pair<const char*, const TreeCounters*>> trees;  // one entry per tree, in the registry's order
      for (const TreeKind& k : TreeKinds()) {
        const TreeCounters* c = &((*vs).*(k.counters));
        if (std::none_of(trees.begin(), trees.end(), [&](const auto& t) { return t.second == c; })) trees.push_back({TreeIdName(k.tree), c});
      }
      for (auto [name, c] : trees) {
        uint64_t q = c->queries.load();
        if (q == 0) continue;
        v1::TreeStats* t = ss->add_trees();
        uint64_t rays = c->rays.load(), occ = c->occluded.load(), steps = c->traversal_steps.load(), ns = c->busy_ns.load();
        t->set_version(vs->version);
        t->set_tree(name);
        t->set_queries(q);
        t->set_rays(rays);
        t->set_occluded(occ);
        t->set_occluded_fraction(rays ? double(occ) / rays : 0);
        t->set_traversal_steps(steps);
        t->set_steps_per_ray(rays ? double(steps) / rays : 0);
        t->set_rays_per_second(ns ? rays / (ns / 1e9) : 0);
        t->set_busy_seconds(ns / 1e9);
        t->mutable_latency()->set_p50_ms(c->latency.QuantileMs(0.5));
        t->mutable_latency()->set_p90_ms(c->latency.QuantileMs(0.9));
        t->mutable_latency()->set_p99_ms(c->latency.QuantileMs(0.99));
        uint64_t counted = c->counted_rays.load();
        t->set_counted_rays(counted);
        t->set_wide_nodes(c->wide_nodes.load());
        t->set_wide_counted_rays(c->wide_counted_rays.load());
        for (size_t b = 0; b < c->latency_by_batch.size(); ++b) {
          uint64_t n = c->latency_by_batch[b].Count();
          if (n == 0) continue;
          v1::BatchLatency* bl = t->add_by_batch();
          bl->set_max_rays(TreeCounters::kBatchClasses[b] == ~0ull ? 0 : TreeCounters::kBatchClasses[b]);
          bl->set_batches(n);
          bl->mutable_latency()->set_p50_ms(c->latency_by_batch[b].QuantileMs(0.5));
          bl->mutable_latency()->set_p90_ms(c->latency_by_batch[b].QuantileMs(0.9));
          bl->mutable_latency()->set_p99_ms(c->latency_by_batch[b].QuantileMs(0.99));
        }
        t->set_steps_per_ray(counted ? double(steps) / counted : 0);
      }
    }
    std::shared_ptr<const SceneSnapshot> snap = e->Snapshot();
    ss->set_auto_tree(TreeName(static_cast<v1::Tree>(snap->auto_tree)));
    ss->set_auto_reason(snap->auto_reason);
    const TreeKind* auto_kind = AutoKind(*snap);
    ss->set_auto_layout(auto_kind && auto_kind->available(*snap) ? auto_kind->layout_name(*snap) : "");
    for (const TreeTiming& tt : snap->timings) {
      v1::TreeTiming* t = ss->add_timings();
      t->set_tree(tt.tree);
      t->set_layout(tt.layout);
      t->set_rays_per_second(tt.rays_per_second);
      t->set_sample_rays(tt.sample_rays);
    }
    ss->set_simd(std::string(SimdPathName(ActiveSimdPath())));
    ss->set_name(e->name());
    ss->set_version(snap->version);
    ss->set_ray_set_size(e->RaySetSize());
    ss->set_rays_since_rebuild(e->RaysSinceBuild());
    if (std::optional<JobStatus> j = rebuilds_.Latest(e->id())) FillRebuildStatus(*j, ss->mutable_rebuild());
    for (const RebuildRecord& r : e->Rebuilds()) {
      v1::RebuildRecord* rr = ss->add_rebuilds();
      rr->set_job_id(r.job_id);
      rr->set_version(r.version);
      rr->set_phase(static_cast<v1::Phase>(r.phase));
      rr->set_ray_set_size(r.ray_set_size);
      rr->set_build_ms(r.build_ms);
      rr->set_predicted_step_reduction(r.predicted_step_reduction);
      rr->set_error(r.error);
      for (const auto& v : e->History())
        if (v->version == r.version && r.phase == v1::PHASE_DONE) {
          rr->set_observed_rays(v->observed.Rays());
          rr->set_observed_step_reduction(v->observed.Reduction());
        }
    }
  }
}

grpc::Status SrdhService::GetStats(grpc::ServerContext* ctx, const v1::GetStatsRequest* req, v1::GetStatsResponse* out) {
  InFlight in_flight(calls_in_flight_);
  if (absl::Status a = auth_.Check(ctx, Role::kQuery, "GetStats"); !a.ok()) return ToGrpc(a);
  if (!req->scene_id().empty()) {
    if (!store_.Has(req->scene_id())) return ToGrpc(absl::NotFoundError(absl::StrCat("scene '", req->scene_id().substr(0, 100), "' not found")));
  }
  CollectStats(req->scene_id(), out);
  return grpc::Status::OK;
}

}  // namespace srdh::service

#include "client/attached_tracer.h"

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <optional>

#include "absl/strings/str_cat.h"
#include "engine/tree_bundle.h"

namespace srdh {
namespace {

using Clock = std::chrono::steady_clock;

absl::Status FromGrpc(const grpc::Status& s) {
  return s.ok() ? absl::OkStatus() : absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

/// Before the first version is in, errors that another try would meet again.
bool Fatal(const absl::Status& s) {
  switch (s.code()) {
    case absl::StatusCode::kNotFound:
    case absl::StatusCode::kPermissionDenied:
    case absl::StatusCode::kUnauthenticated:
    case absl::StatusCode::kInvalidArgument:
    case absl::StatusCode::kFailedPrecondition:
    case absl::StatusCode::kUnimplemented: return true;
    default: return false;
  }
}

/// One version's chunks put back together, each checked against the ones before.
class BundleAssembler {
 public:
  explicit BundleAssembler(uint64_t max_bytes) : max_(max_bytes) {}
  /// The whole bundle once `m` is its last chunk; a chunk out of order or over the bound, or
  /// a version that ends without its last chunk, drops the version (`error` says why) until the
  /// next one begins.
  std::optional<std::string> Take(const v1::TreeUpdate& m, std::string* error) {
    if (m.offset() == 0) {
      if (!skipping_)  // the version before never sent its last chunk
        *error = absl::StrCat("version ", version_, ": truncated, ", buf_.size(), " bytes and no last chunk before version ", m.version());
      buf_.clear();
      version_ = m.version();
      skipping_ = m.bundle_bytes() > max_;
      if (skipping_) *error += absl::StrCat("version ", m.version(), ": a tree bundle of ", m.bundle_bytes(), " bytes is over max_bundle_bytes ", max_);
      else buf_.reserve(m.bundle_bytes());
    }
    if (skipping_) return std::nullopt;
    if (m.version() != version_ || m.offset() != buf_.size() || m.bundle_bytes() < buf_.size() + m.data().size()) {
      *error = absl::StrCat("version ", m.version(), ": chunk at ", m.offset(), " out of order or past the bundle's ", m.bundle_bytes(), " bytes");
      skipping_ = true;
      buf_ = std::string();
      return std::nullopt;
    }
    buf_.append(m.data());
    if (!m.last()) return std::nullopt;
    std::string out;
    out.swap(buf_);
    skipping_ = true;  // the next version starts at offset 0
    if (out.size() != m.bundle_bytes()) {
      *error = absl::StrCat("version ", m.version(), ": truncated, ", out.size(), " of ", m.bundle_bytes(), " bytes");
      return std::nullopt;
    }
    return out;
  }
  uint64_t version() const { return version_; }
  uint64_t held() const { return buf_.capacity(); }

 private:
  const uint64_t max_;
  std::string buf_;
  uint64_t version_ = 0;
  bool skipping_ = true;
};

}  // namespace

absl::StatusOr<std::unique_ptr<AttachedTracer>> AttachedTracer::Attach(const std::string& target, const std::string& scene_id, Scene scene,
                                                                       const AttachOptions& options) {
  if (scene_id.empty()) return absl::InvalidArgumentError("scene_id: empty");
  if (options.max_queued_rays == 0 || options.max_report_rays == 0) return absl::InvalidArgumentError("max_queued_rays, max_report_rays: 0");
  if (absl::Status s = PrepareLocalScene(scene); !s.ok()) return s;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(target, options.connect);
  if (!c.ok()) return c.status();
  std::unique_ptr<AttachedTracer> t(new AttachedTracer(std::move(*c), scene_id, std::make_shared<const Scene>(std::move(scene)), options));
  t->watcher_ = std::thread([p = t.get()] { p->WatchLoop(); });
  {
    std::unique_lock<std::mutex> lock(t->mu_);
    t->cv_.wait_for(lock, options.first_tree_timeout, [&] { return t->tracer_ || !t->fatal_.ok(); });
    if (!t->tracer_) {
      absl::Status s = !t->fatal_.ok() ? t->fatal_
                                       : absl::UnavailableError(absl::StrCat("no tree version of scene ", scene_id, " from ", target, " within ",
                                                                             options.first_tree_timeout.count(), " ms: ", t->last_error_));
      lock.unlock();
      return s;  // the destructor stops the watch
    }
  }
  t->reporter_ = std::thread([p = t.get()] { p->ReportLoop(); });
  return t;
}

absl::StatusOr<std::unique_ptr<AttachedTracer>> AttachedTracer::Attach(const std::string& target, const std::string& scene_id,
                                                                       std::span<const float> positions, std::span<const uint32_t> indices,
                                                                       const AttachOptions& options) {
  if (positions.size() % 3 != 0 || indices.size() % 3 != 0)
    return absl::InvalidArgumentError("positions and indices: lengths not multiples of 3 (x, y, z per vertex; 3 indices per triangle)");
  Scene s;
  s.source = "positions and indices";
  s.positions.resize(positions.size() / 3);
  for (size_t i = 0; i < s.positions.size(); ++i) s.positions[i] = Vec3{positions[3 * i], positions[3 * i + 1], positions[3 * i + 2]};
  s.indices.assign(indices.begin(), indices.end());
  return Attach(target, scene_id, std::move(s), options);
}

AttachedTracer::~AttachedTracer() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
    if (watch_ctx_) watch_ctx_->TryCancel();
  }
  cv_.notify_all();
  if (watcher_.joinable()) watcher_.join();
  if (reporter_.joinable()) reporter_.join();
  if (tracer_) ReportOnce(std::chrono::milliseconds(500)).IgnoreError();  // what was answered since the last report
}

absl::Status AttachedTracer::Occluded(std::span<const Ray> rays, uint8_t* occluded_out, const LocalQuery& q) {
  calls_.fetch_add(1, std::memory_order_relaxed);
  return tracer_->Occluded(rays, occluded_out, q);
}

absl::Status AttachedTracer::Occluded(const RayColumns& rays, uint8_t* occluded_out, const LocalQuery& q) {
  calls_.fetch_add(1, std::memory_order_relaxed);
  return tracer_->Occluded(rays, occluded_out, q);
}

absl::Status AttachedTracer::Intersect(std::span<const Ray> rays, Hit* hits_out, int threads) { return tracer_->Intersect(rays, hits_out, threads); }

absl::Status AttachedTracer::SubmitRays(std::span<const Ray> rays) { return tracer_->SubmitRays(rays); }

void AttachedTracer::Enqueue(std::span<const Ray> rays) {
  std::lock_guard<std::mutex> lock(mu_);
  for (const Ray& r : rays) {
    if (queue_.size() >= options_.max_queued_rays) {
      queue_.pop_front();  // the oldest go first: the newest rays are the camera's now
      ++dropped_;
    }
    queue_.push_back(r);
  }
}

bool AttachedTracer::Pause(std::chrono::milliseconds d) {
  std::unique_lock<std::mutex> lock(mu_);
  return !cv_.wait_for(lock, d, [&] { return stop_; });
}

bool AttachedTracer::WaitForVersion(uint64_t version, std::chrono::milliseconds timeout) {
  std::unique_lock<std::mutex> lock(mu_);
  return cv_.wait_for(lock, timeout, [&] { return tracer_ && tracer_->Snapshot()->version >= version; });
}

void AttachedTracer::WatchLoop() {
  std::chrono::milliseconds backoff = options_.backoff_min;
  for (bool first = true;; first = false) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (stop_) return;
      if (!first) ++reconnects_;
    }
    bool was_connected = false;
    absl::Status s = ReadStream(&was_connected);
    {
      std::lock_guard<std::mutex> lock(mu_);
      connected_ = false;
      if (stop_) return;
      if (!s.ok()) last_error_ = absl::StrCat("watch: ", absl::StatusCodeToString(s.code()), ": ", s.message());
      if (!tracer_ && Fatal(s)) {
        fatal_ = s;
        cv_.notify_all();
        return;
      }
    }
    if (was_connected) backoff = options_.backoff_min;
    if (!Pause(backoff)) return;
    backoff = std::min(backoff * 2, options_.backoff_max);
  }
}

absl::Status AttachedTracer::ReadStream(bool* was_connected) {
  grpc::ClientContext ctx;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stop_) return absl::CancelledError("stopped");
    watch_ctx_ = &ctx;
  }
  v1::WatchTreeRequest req;
  req.set_scene_id(scene_id_);
  req.set_after_version(tracer_ ? tracer_->Snapshot()->version : 0);  // only this thread sets tracer_
  std::unique_ptr<grpc::ClientReader<v1::TreeUpdate>> reader = client_->stub().WatchTree(&ctx, req);
  reader->WaitForInitialMetadata();
  if (ctx.GetServerInitialMetadata().count("srdh-watch")) {  // the server took the watch
    std::lock_guard<std::mutex> lock(mu_);
    connected_ = *was_connected = true;
  }
  BundleAssembler assembler(options_.max_bundle_bytes);
  v1::TreeUpdate m;
  absl::Status fatal;
  while (fatal.ok() && reader->Read(&m)) {
    std::string error;
    std::optional<std::string> bundle = assembler.Take(m, &error);
    {
      std::lock_guard<std::mutex> lock(mu_);
      receiving_bytes_ = assembler.held();
      server_version_ = std::max(server_version_, m.version());
      if (!error.empty()) {
        ++refused_;
        last_error_ = absl::StrCat("refused: ", error);
      }
    }
    if (!bundle) continue;
    absl::Status s = Apply(*bundle, assembler.version());
    if (!tracer_ && Fatal(s)) {
      fatal = s;
      ctx.TryCancel();
    }
  }
  absl::Status s = FromGrpc(reader->Finish());
  std::lock_guard<std::mutex> lock(mu_);
  watch_ctx_ = nullptr;
  receiving_bytes_ = 0;
  return fatal.ok() ? s : fatal;
}

absl::Status AttachedTracer::Apply(const std::string& bundle, uint64_t version) {
  std::span<const uint8_t> bytes(reinterpret_cast<const uint8_t*>(bundle.data()), bundle.size());
  absl::StatusOr<service::DecodedBundle> d = service::DecodeTreeBundle(bytes, *scene_, scene_id_);
  absl::Status s = d.status();
  std::shared_ptr<const service::SceneSnapshot> current = tracer_ ? tracer_->Snapshot() : nullptr;
  if (s.ok() && d->version != version) s = absl::DataLossError(absl::StrCat("tree bundle: version ", d->version, ", its chunks said ", version));
  if (s.ok() && current && d->version <= current->version)
    s = absl::DataLossError(absl::StrCat("tree bundle: version ", d->version, " goes back (", current->version, " answers)"));
  std::string checksum = s.ok() ? d->sah_checksum : "";
  std::shared_ptr<const service::SceneSnapshot> next;
  if (s.ok()) {
    absl::StatusOr<std::shared_ptr<service::SceneSnapshot>> snap = service::SnapshotFromBundle(std::move(*d), scene_, current.get(), sah_checksum_);
    if (snap.ok()) next = std::move(*snap);
    else s = snap.status();
  }
  if (s.ok() && !tracer_) {
    absl::StatusOr<std::unique_ptr<LocalTracer>> t =
        LocalTracer::CreateOver(std::move(next), options_.local, [this](std::span<const Ray> r) { Enqueue(r); });
    s = t.status();
    std::lock_guard<std::mutex> lock(mu_);
    if (t.ok()) tracer_ = std::move(*t);
  } else if (s.ok()) {
    s = tracer_->Swap(std::move(next));
  }
  std::lock_guard<std::mutex> lock(mu_);
  if (s.ok()) {
    ++received_;
    sah_checksum_ = checksum;
  } else {
    ++refused_;
    last_error_ = absl::StrCat("version ", version, " refused, ", current ? absl::StrCat("version ", current->version, " answers on") : "none yet",
                               ": ", s.message());
    std::fprintf(stderr, "srdh attached: scene %s: %s\n", scene_id_.c_str(), last_error_.c_str());
  }
  cv_.notify_all();
  return s;
}

void AttachedTracer::ReportLoop() {
  while (Pause(options_.report_every)) ReportOnce(std::chrono::milliseconds(5000)).IgnoreError();
}

absl::Status AttachedTracer::Flush() { return ReportOnce(std::chrono::milliseconds(5000)); }

absl::Status AttachedTracer::ReportOnce(std::chrono::milliseconds deadline) {
  std::lock_guard<std::mutex> one(report_mu_);
  const uint64_t answered_now = tracer_->Stats().rays_answered, calls_now = calls_.load(std::memory_order_relaxed);
  std::vector<Ray> rays;
  uint64_t answered, calls;
  {
    std::lock_guard<std::mutex> lock(mu_);
    answered = answered_now - reported_answered_;
    calls = calls_now - reported_calls_;
    size_t n = std::min<size_t>(queue_.size(), options_.max_report_rays);
    rays.assign(queue_.begin(), queue_.begin() + n);
    queue_.erase(queue_.begin(), queue_.begin() + n);
  }
  if (answered == 0 && rays.empty()) return absl::OkStatus();
  v1::ReportTrafficRequest req;
  req.set_scene_id(scene_id_);
  req.set_version(tracer_->Snapshot()->version);
  req.set_rays_answered(answered);
  req.set_batches(calls);
  req.set_sampled_rays(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray));
  req.set_client(options_.client_name.substr(0, 128));
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + deadline);
  v1::ReportTrafficResponse resp;
  absl::Status s = FromGrpc(client_->stub().ReportTraffic(&ctx, req, &resp));
  std::lock_guard<std::mutex> lock(mu_);
  if (!s.ok()) {
    // Kept for the next report, within the queue's bound (the oldest dropped first).
    queue_.insert(queue_.begin(), rays.begin(), rays.end());
    while (queue_.size() > options_.max_queued_rays) {
      queue_.pop_front();
      ++dropped_;
    }
    ++reports_failed_;
    last_error_ = absl::StrCat("report: ", absl::StatusCodeToString(s.code()), ": ", s.message());
    return s;
  }
  reported_answered_ += answered;
  reported_calls_ += calls;
  sent_ += resp.rays_accepted();
  ++reports_;
  return absl::OkStatus();
}

AttachedStats AttachedTracer::Stats() const {
  AttachedStats s;
  s.local = tracer_->Stats();
  std::lock_guard<std::mutex> lock(mu_);
  s.connected = connected_;
  s.reconnects = reconnects_;
  s.versions_received = received_;
  s.bundles_refused = refused_;
  s.server_version = std::max(server_version_, s.local.version);
  s.last_error = last_error_;
  s.queued_rays = queue_.size();
  s.dropped_rays = dropped_;
  s.rays_reported = reported_answered_;
  s.rays_sent = sent_;
  s.reports = reports_;
  s.reports_failed = reports_failed_;
  s.bytes_held = s.local.bytes_held + queue_.size() * sizeof(Ray) + receiving_bytes_;
  return s;
}

}  // namespace srdh

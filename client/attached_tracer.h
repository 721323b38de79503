// The engine in the renderer's own process on the server's trees ("attached" mode): the
// embedded library's tracer (client/local_tracer.h) that never rebuilds, fed each tree version
// srdh-server publishes for the scene through WatchTree (docs/service.md, "Attached
// clients"). It answers on the caller's threads exactly as the server answers on that
// version; it samples a share of its rays into a bounded queue and sends them, with its
// answered-ray counts, through ReportTraffic, so that the server's ray set learns from them and
// GetStats, /metrics and the dashboard show this traffic; the server rebuilds.
//
// Faults (docs/clients.md, "Attached"): a bundle that fails any check is refused and the tracer
// keeps answering on its last good version; with the server gone it keeps answering, keeps at
// most `max_queued_rays` sampled rays (the oldest dropped first), and reconnects with
// exponential backoff; Stats() says which. Linked to gRPC: the srdh_attached target, apart
// from srdh_local.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/client.h"
#include "client/local_tracer.h"

namespace srdh {

struct AttachOptions {
  /// threads, precision, alpha; with `learn`, each call samples `sample_share` of its rays for
  /// the server. The rebuild options are not read: the server rebuilds.
  LocalTracerOptions local{.sample_share = 0.01};  ///< 0.01: the server's --sample-traffic default
  client::ConnectOptions connect;      ///< TLS and the token (the query role suffices)
  uint64_t max_queued_rays = 65536;    ///< sampled rays waiting for the server; beyond, the oldest are dropped
  uint64_t max_report_rays = 65536;    ///< sampled rays in one ReportTraffic call
  std::chrono::milliseconds report_every{250};
  std::chrono::milliseconds backoff_min{100}, backoff_max{5000};  ///< reconnecting: doubled from min up to max
  std::chrono::milliseconds first_tree_timeout{120000};           ///< Attach waits this long for the first version
  uint64_t max_bundle_bytes = uint64_t{1} << 32;                  ///< a bigger tree bundle is refused
  std::string client_name = "srdh-attached";                      ///< in the server's log
};

struct AttachedStats {
  LocalTracerStats local;       ///< the version answering, its tree and kind, rays answered and sampled
  bool connected = false;       ///< the WatchTree stream is open now
  uint64_t reconnects = 0;      ///< streams opened after the first
  uint64_t versions_received = 0, bundles_refused = 0;
  uint64_t server_version = 0;  ///< the newest version the server sent (above local.version only after a refusal)
  std::string last_error;       ///< of the last refused bundle, lost stream or failed report
  uint64_t queued_rays = 0, dropped_rays = 0;  ///< sampled rays waiting; dropped because the queue was full
  uint64_t rays_reported = 0, rays_sent = 0, reports = 0, reports_failed = 0;
  uint64_t bytes_held = 0;      ///< the snapshot (scene and trees), the queue, and a bundle being received
};

class AttachedTracer {
 public:
  /// Attaches to scene `scene_id` on `target` (host:port, unix:PATH, a list), with `scene` the
  /// client's own copy of it (as loaded from the same files the server holds; checked against
  /// the server's by digest: FAILED_PRECONDITION when it is not the same, bit for bit). Returns
  /// once the first version is in; UNAVAILABLE when none came within first_tree_timeout.
  static absl::StatusOr<std::unique_ptr<AttachedTracer>> Attach(const std::string& target, const std::string& scene_id, Scene scene,
                                                                const AttachOptions& options = {});
  static absl::StatusOr<std::unique_ptr<AttachedTracer>> Attach(const std::string& target, const std::string& scene_id,
                                                                std::span<const float> positions, std::span<const uint32_t> indices,
                                                                const AttachOptions& options = {});
  /// Ends the watch, sends a last report (briefly), joins the threads.
  ~AttachedTracer();
  AttachedTracer(const AttachedTracer&) = delete;
  AttachedTracer& operator=(const AttachedTracer&) = delete;

  /// As LocalTracer's: answers on the newest version received. Safe from many threads.
  absl::Status Occluded(std::span<const Ray> rays, uint8_t* occluded_out, const LocalQuery& q = {});
  absl::Status Occluded(const RayColumns& rays, uint8_t* occluded_out, const LocalQuery& q = {});
  absl::Status Intersect(std::span<const Ray> rays, Hit* hits_out, int threads = 0);
  /// Queues `rays` whole for the server's ray set (sent with the next report; SubmitRays' role
  /// is not needed, but below the write role the server takes at most --sample-traffic of the
  /// rays reported answered).
  absl::Status SubmitRays(std::span<const Ray> rays);
  /// Sends a report now: the rays answered since the last and up to max_report_rays queued rays.
  absl::Status Flush();
  /// Waits until a version of at least `version` answers; false when `timeout` passed first.
  bool WaitForVersion(uint64_t version, std::chrono::milliseconds timeout);
  AttachedStats Stats() const;
  std::shared_ptr<const service::SceneSnapshot> Snapshot() const { return tracer_->Snapshot(); }
  const std::string& scene_id() const { return scene_id_; }

 private:
  AttachedTracer(std::unique_ptr<client::Client> c, std::string scene_id, std::shared_ptr<const Scene> scene, const AttachOptions& o)
      : client_(std::move(c)), scene_id_(std::move(scene_id)), scene_(std::move(scene)), options_(o) {}
  void Enqueue(std::span<const Ray> rays);
  /// The watch: one WatchTree stream after another, with backoff between, until stopped.
  void WatchLoop();
  /// Reads one stream's chunks and applies each whole bundle; returns the stream's status.
  /// `was_connected`: the server took the watch.
  absl::Status ReadStream(bool* was_connected);
  /// Decodes and swaps in one bundle, or refuses it (the last good version keeps answering).
  absl::Status Apply(const std::string& bundle, uint64_t version);
  void ReportLoop();
  absl::Status ReportOnce(std::chrono::milliseconds deadline);
  /// Sleeps `d` unless stopped first; false when stopped.
  bool Pause(std::chrono::milliseconds d);

  std::unique_ptr<client::Client> client_;
  const std::string scene_id_;
  const std::shared_ptr<const Scene> scene_;
  const AttachOptions options_;
  std::unique_ptr<LocalTracer> tracer_;  // set by the first bundle, before Attach returns
  std::atomic<uint64_t> calls_{0};

  mutable std::mutex mu_;  // everything below
  std::condition_variable cv_;
  bool stop_ = false, connected_ = false;
  grpc::ClientContext* watch_ctx_ = nullptr;  // the open stream's, to cancel it
  absl::Status fatal_;  // a first bundle refused for good (another scene's copy, no such scene)
  std::string sah_checksum_, last_error_;
  uint64_t reconnects_ = 0, received_ = 0, refused_ = 0, server_version_ = 0, receiving_bytes_ = 0;
  std::deque<Ray> queue_;
  uint64_t dropped_ = 0, reported_answered_ = 0, reported_calls_ = 0, sent_ = 0, reports_ = 0, reports_failed_ = 0;
  std::mutex report_mu_;  // one report at a time
  std::thread watcher_, reporter_;
};

}  // namespace srdh

// The srdh C++ client: upload scenes, query (blocking and pipelined), submit rays, rebuild
// and watch, stats. It speaks srdh.v1 and knows nothing of the server's core.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::client {

/// The server address: `flag` if set, else $SRDH_SERVER, else 127.0.0.1:50051.
std::string ServerAddress(const std::string& flag);

/// The files an upload of `path` sends: the scene file (or the one scene file in a
/// directory) first, then the companions it names that exist (.bin and images of a glTF,
/// .mtl files and their textures of an OBJ), with paths relative to the scene file.
struct UploadPlan {
  std::string root;                 ///< directory the paths are relative to
  std::string main_file;
  std::vector<std::string> files;   ///< main file first
};
absl::StatusOr<UploadPlan> PlanUpload(const std::string& path);

absl::StatusOr<std::string> ReadFile(const std::string& path);

/// How a client connects: TLS (server CA, and a client certificate for mutual TLS) and a
/// bearer token. Empty fields: plaintext, no token.
/// Set on every call's context: a deadline (0: none) and extra metadata (key, value).
struct CallOptions {
  double timeout_seconds = 0;
  std::vector<std::pair<std::string, std::string>> metadata;
};

/// How Occluded and OccludedStreamed carry rays and answers. kAuto: through a shared-memory
/// region (client/shm.h) when the target is this host (a unix: target, or loopback) and the
/// server lets it be registered, else in the messages; kShm: shared memory or an error;
/// kBytes: in the messages always.
enum class Transport { kAuto, kShm, kBytes };
/// "auto", "shm", "bytes"; INVALID_ARGUMENT for anything else.
absl::StatusOr<Transport> ParseTransport(const std::string& name);
const char* TransportName(Transport t);

class SharedRegion;

struct ConnectOptions {
  std::string tls_ca_file;    ///< PEM CA that signed the server's certificate; turns TLS on
  std::string tls_cert_file;  ///< PEM client certificate (mutual TLS), with tls_key_file
  std::string tls_key_file;
  std::string token;          ///< sent as `authorization: Bearer TOKEN` on every call
  int max_message_bytes = 64 << 20;  ///< large enough for big ray batches (gRPC's default is 4 MiB)
  CallOptions call;                  ///< the per-call deadline and metadata
  Transport transport = Transport::kAuto;
};

/// gRPC's name for `target`. A comma-separated list of replicas ("10.0.0.1:50051,10.0.0.2:50051")
/// becomes the ipv4:/ipv6: resolver's list; anything else is passed as given
/// (dns:///srdh-headless:50051 resolves every ready pod behind a headless Service).
std::string ChannelTarget(const std::string& target);

/// The service config every channel gets: round_robin over all the addresses the target
/// resolves to, and the idempotent calls (Occluded, Intersect, GetScene, ListScenes, GetStats,
/// WatchRebuild, UploadScene: content-addressed) retried on UNAVAILABLE, as when a replica
/// dies or drains. SubmitRays, Rebuild and DeleteScene are not retried.
const std::string& ServiceConfigJson();

/// The token: `flag` if set, else $SRDH_TOKEN, else none.
std::string TokenFrom(const std::string& flag);

/// The approximations a query may ask for besides precision (srdh.v1.Alpha, StatsMode).
struct QueryModes {
  v1::Alpha alpha = v1::ALPHA_DEFAULT;
  v1::StatsMode stats = v1::STATS_DEFAULT;
};

class Client {
 public:
  /// A plaintext channel with large enough messages for big ray batches. `target`: host:port,
  /// a comma-separated list of them, or any gRPC target (ChannelTarget).
  explicit Client(const std::string& target, int max_message_bytes = 64 << 20);
  ~Client();
  /// A channel per `options`; fails when a TLS file cannot be read.
  static absl::StatusOr<std::unique_ptr<Client>> Connect(const std::string& target, const ConnectOptions& options);

  /// The id the server will give the scene at `path` (the same companion files Upload sends),
  /// computed here without uploading: core/util/scene_id.h documents how.
  static absl::StatusOr<std::string> SceneIdOf(const std::string& path);

  /// `default_precision`: the scene's precision for its queries that do not say (DEFAULT:
  /// the server's); uploading stored content again with another value replaces it.
  absl::StatusOr<v1::SceneInfo> Upload(const std::string& path, const std::string& name = "",
                                       std::function<void(uint64_t sent, uint64_t total)> progress = nullptr,
                                       v1::Precision default_precision = v1::PRECISION_DEFAULT);
  absl::StatusOr<v1::SceneInfo> UploadRaw(const std::string& positions, const std::string& indices, const std::string& name = "");
  /// Raw triangles from memory: positions x y z per vertex, indices three per triangle
  /// (triangle k = indices[3k .. 3k+2]), sent as one message. Checked first (CheckMesh in
  /// client/mesh.h: INVALID_ARGUMENT naming the problem, nothing sent); the id is the one
  /// RawSceneIdOf computes, a hash of the arrays' bytes, not the id of an OBJ or glTF file of
  /// the same triangles. `name` empty: "mesh". The server's limits (--max-triangles,
  /// --max-scene-mib) come back as RESOURCE_EXHAUSTED.
  absl::StatusOr<v1::SceneInfo> UploadMesh(std::span<const float> positions_xyz, std::span<const uint32_t> indices,
                                           const std::string& name = "", v1::Precision default_precision = v1::PRECISION_DEFAULT);
  absl::StatusOr<std::vector<v1::SceneInfo>> ListScenes();
  absl::StatusOr<v1::SceneInfo> GetScene(const std::string& scene_id);
  absl::Status DeleteScene(const std::string& scene_id);

  /// One blocking batch. `rays` is packed 32-byte records.
  absl::StatusOr<v1::OccludedResponse> Occluded(const std::string& scene_id, const std::string& rays,
                                                v1::Tree tree = v1::TREE_AUTO, v1::Kernel kernel = v1::KERNEL_FRONT_TO_BACK,
                                                bool want_steps = false, v1::Layout layout = v1::LAYOUT_DEFAULT,
                                                v1::Precision precision = v1::PRECISION_DEFAULT, QueryModes modes = {});

  struct StreamResult {
    std::vector<uint8_t> occluded;  ///< one byte per ray
    uint64_t traversal_steps = 0;
    uint64_t version = 0;
    v1::Tree tree = v1::TREE_AUTO;
    v1::Layout layout = v1::LAYOUT_DEFAULT;  ///< of the last batch
    v1::Precision precision = v1::PRECISION_DEFAULT;  ///< that answered the last batch
    v1::Alpha alpha = v1::ALPHA_DEFAULT;              ///< that answered the last batch
    uint64_t wide_nodes = 0;                 ///< with STATS_EXACT on a wide layout
    std::vector<uint32_t> steps;             ///< per ray, with want_steps
  };
  /// Many batches on one stream with up to `in_flight` outstanding (pipelining), answers in
  /// order. The query's arguments come in Occluded's order.
  absl::StatusOr<StreamResult> OccludedStreamed(const std::string& scene_id, const std::string& rays, size_t batch_rays = 65536,
                                                int in_flight = 4, v1::Tree tree = v1::TREE_AUTO,
                                                v1::Kernel kernel = v1::KERNEL_FRONT_TO_BACK, bool want_steps = false,
                                                v1::Layout layout = v1::LAYOUT_DEFAULT,
                                                v1::Precision precision = v1::PRECISION_DEFAULT, QueryModes modes = {});

  /// A closest hit as the client keeps it.
  struct HitResult {
    float t;  ///< +inf for a miss
    uint32_t triangle;
    float u, v;
  };
  /// Closest hits for many batches on one IntersectStream, `in_flight` outstanding.
  absl::StatusOr<std::vector<HitResult>> IntersectStreamed(const std::string& scene_id, const std::string& rays,
                                                           size_t batch_rays = 65536, int in_flight = 4);

  absl::StatusOr<v1::IntersectResponse> Intersect(const std::string& scene_id, const std::string& rays);
  absl::StatusOr<v1::SubmitRaysResponse> SubmitRays(const std::string& scene_id, const std::string& rays, size_t chunk_rays = 65536);
  absl::StatusOr<std::string> Rebuild(const std::string& scene_id);
  /// Calls `on_status` for every update until the job ends; returns its final status.
  absl::StatusOr<v1::RebuildStatus> WatchRebuild(const std::string& job_id, std::function<void(const v1::RebuildStatus&)> on_status);
  absl::StatusOr<v1::GetStatsResponse> Stats(const std::string& scene_id = "");

  v1::Srdh::Stub& stub() { return *stub_; }
  /// The deadline and metadata of the calls that follow.
  void SetCallOptions(CallOptions call) { call_ = std::move(call); }
  const CallOptions& call_options() const { return call_; }
  /// How the queries that follow carry their rays (ConnectOptions::transport).
  void SetTransport(Transport t);
  Transport transport() const { return transport_; }
  /// What the last Occluded or OccludedStreamed used: kShm or kBytes.
  Transport last_transport() const { return last_transport_; }

 private:
  Client() = default;
  /// The region for a query of `bytes` bytes (one per client, grown when a batch needs more;
  /// shm_mu_ held), or null for the bytes path; an error only when kShm cannot be used.
  absl::StatusOr<SharedRegion*> RegionFor(uint64_t bytes);
  /// After a query through the region failed with `s`: whether to send it again as bytes (kAuto, a region error).
  bool DropRegion(const absl::Status& s);
  std::unique_ptr<v1::Srdh::Stub> stub_;
  CallOptions call_;
  std::string target_;
  Transport transport_ = Transport::kAuto, last_transport_ = Transport::kBytes;
  bool shm_failed_ = false;  ///< kAuto: registering failed once; bytes from then on
  std::mutex shm_mu_;        ///< one query at a time uses the region
  std::unique_ptr<SharedRegion> region_;
};

/// The names the CLI, the renderer and the Python package give a srdh.v1 enum's values: the
/// proto name in lower case without its prefix (TREE_SRDH: srdh, LAYOUT_STREAM: stream), in
/// the proto's order, so that a value the proto adds is a name here without more code.
std::vector<std::string> EnumLabels(const google::protobuf::EnumDescriptor* e);
/// One value's name ("" for a number the proto does not name).
std::string EnumLabel(const google::protobuf::EnumDescriptor* e, int value);
/// The value a name names (-1 for none).
int ParseEnumLabel(const google::protobuf::EnumDescriptor* e, const std::string& label);
/// The names joined by ", " (for help texts).
std::string JoinLabels(const std::vector<std::string>& labels);

/// The trees by name: auto, srdh, sah, embree (from v1::Tree; anything else: auto).
std::vector<std::string> TreeLabels();
v1::Tree ParseTree(const std::string& name);
const char* TreeLabel(v1::Tree t);
/// The layouts by name: default, binary, wide, stream (from v1::Layout; anything else: default).
std::vector<std::string> LayoutLabels();
v1::Layout ParseLayout(const std::string& name);
const char* LayoutLabel(v1::Layout l);

/// The bit of ray i in a packed answer.
inline bool Bit(const std::string& bits, size_t i) { return (static_cast<uint8_t>(bits[i / 8]) >> (i % 8)) & 1; }

}  // namespace srdh::client

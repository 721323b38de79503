// What the server keeps about attached clients (WatchTree watchers and ReportTraffic
// reporters), per scene: their counters, and the tree bundle of the version they watch,
// encoded once and shared by every watcher.
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

#include "engine/snapshot.h"
#include "engine/stats_report.h"
#include "rpc/stream_table.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::service {

/// WatchTree's message size: a bundle goes out in chunks of this many bytes (far below gRPC's
/// 4 MiB message default).
inline constexpr size_t kTreeChunkBytes = size_t{1} << 20;

class AttachedClients {
 public:
  /// Runs `f` on the counters of scene `id`; when no watcher is left afterwards, the scene's
  /// cached bundle is dropped.
  void Count(const std::string& id, const std::function<void(AttachedReport&)>& f);
  /// The counters of scene `id` since start (zero when none attached).
  AttachedReport Of(const std::string& id) const;
  /// The tree bundle of `snap` (engine/tree_bundle.h), cached while the scene has watchers: a
  /// version is encoded once however many watch it.
  std::shared_ptr<const std::vector<uint8_t>> Bundle(const std::string& id, const SceneSnapshot& snap);

 private:
  mutable std::mutex mu_;
  std::map<std::string, AttachedReport> counts_;  ///< by scene id
  std::map<std::string, std::pair<uint64_t, std::shared_ptr<const std::vector<uint8_t>>>> bundles_;  ///< by scene id: version, bundle
};

/// Sends `bundle` (of `version`) as WatchTree's chunks of kTreeChunkBytes, each write bounded
/// by the stream's idle deadline; false when the client went.
bool SendTreeBundle(grpc::ServerWriter<v1::TreeUpdate>* writer, StreamTable::Handle& h, uint64_t version,
                    const std::vector<uint8_t>& bundle);

}  // namespace srdh::service

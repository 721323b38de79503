#include "rpc/attached_clients.h"

#include <algorithm>

#include "engine/tree_bundle.h"

namespace srdh::service {

void AttachedClients::Count(const std::string& id, const std::function<void(AttachedReport&)>& f) {
  std::lock_guard<std::mutex> lock(mu_);
  AttachedReport& a = counts_[id];
  f(a);
  if (a.watchers == 0) bundles_.erase(id);
}

AttachedReport AttachedClients::Of(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = counts_.find(id);
  return it == counts_.end() ? AttachedReport{} : it->second;
}

std::shared_ptr<const std::vector<uint8_t>> AttachedClients::Bundle(const std::string& id, const SceneSnapshot& snap) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = bundles_.find(id);
    if (it != bundles_.end() && it->second.first == snap.version) return it->second.second;
  }
  // Encoded outside the lock (SHA-256 over the trees); two watchers meeting a new version
  // at once may both encode it, and the bytes are the same.
  auto b = std::make_shared<const std::vector<uint8_t>>(EncodeTreeBundle(snap, id));
  std::lock_guard<std::mutex> lock(mu_);
  if (counts_[id].watchers > 0) bundles_[id] = {snap.version, b};
  return b;
}

bool SendTreeBundle(grpc::ServerWriter<v1::TreeUpdate>* writer, StreamTable::Handle& h, uint64_t version,
                    const std::vector<uint8_t>& bundle) {
  for (size_t at = 0; at < bundle.size(); at += kTreeChunkBytes) {
    v1::TreeUpdate m;
    m.set_version(version);
    m.set_bundle_bytes(bundle.size());
    m.set_offset(at);
    size_t n = std::min(kTreeChunkBytes, bundle.size() - at);
    m.set_data(reinterpret_cast<const char*>(bundle.data()) + at, n);
    m.set_last(at + n == bundle.size());
    if (!h.Wait(false, [&] { return writer->Write(m); })) return false;
  }
  return true;
}

}  // namespace srdh::service

// Uploads as a hostile client sends them (any header, any bytes), and a small quad, for the
// tests that talk to a real server.
#pragma once

#include <chrono>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "client/client.h"

namespace srdh {

/// One upload with arbitrary header and file bytes, as a hostile client would send it.
inline absl::Status RawUpload(client::Client& c, const std::string& main, const std::vector<std::pair<std::string, std::string>>& files,
                       std::vector<uint64_t> declared = {}, v1::SceneInfo* info_out = nullptr,
                       std::chrono::milliseconds deadline = std::chrono::seconds(30)) {
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + deadline);
  v1::SceneInfo info;
  auto writer = c.stub().UploadScene(&ctx, &info);
  v1::UploadSceneChunk head;
  head.mutable_header()->set_main_file(main);
  for (size_t i = 0; i < files.size(); ++i) {
    auto* f = head.mutable_header()->add_files();
    f->set_path(files[i].first);
    f->set_size(i < declared.size() ? declared[i] : files[i].second.size());
  }
  bool ok = writer->Write(head);
  for (const auto& [path, bytes] : files) {
    for (size_t off = 0; ok && off < bytes.size(); off += 1 << 20) {
      v1::UploadSceneChunk chunk;
      chunk.mutable_data()->set_path(path);
      chunk.mutable_data()->set_data(bytes.substr(off, 1 << 20));
      ok = writer->Write(chunk);
    }
  }
  writer->WritesDone();
  grpc::Status s = writer->Finish();
  if (info_out) *info_out = info;
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

/// A unit quad at z = 0 ([0,1]^2): 4 float positions, 4 float uvs, 6 uint16 indices.
inline std::string QuadBin() {
  float pos[12] = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0};
  float uv[8] = {0, 0, 1, 0, 1, 1, 0, 1};
  uint16_t idx[6] = {0, 1, 2, 0, 2, 3};
  std::string b(reinterpret_cast<const char*>(pos), 48);
  b.append(reinterpret_cast<const char*>(uv), 32);
  b.append(reinterpret_cast<const char*>(idx), 12);
  return b;
}

}  // namespace srdh

#include "client/client.h"
#include "client/shm.h"

#include "core/util/scene_id.h"
#include "core/util/sha256.h"

#include <algorithm>
#include <cstdlib>
#include <deque>
#include <filesystem>
#include <chrono>
#include <cstring>
#include <fstream>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <sstream>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "google/protobuf/descriptor.h"

namespace srdh::client {
namespace fs = std::filesystem;

namespace {

absl::Status FromGrpc(const grpc::Status& s) {
  if (s.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

/// One unary call on `stub`: the request in, the response or the call's status out.
void Apply(grpc::ClientContext& ctx, const CallOptions& call) {
  if (call.timeout_seconds > 0)
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::microseconds(static_cast<int64_t>(call.timeout_seconds * 1e6)));
  for (const auto& [k, v] : call.metadata) ctx.AddMetadata(k, v);
}

template <class Response, class Request, class Method>
absl::StatusOr<Response> Unary(v1::Srdh::Stub& stub, const CallOptions& call, Method method, const Request& req) {
  grpc::ClientContext ctx;
  Apply(ctx, call);
  Response r;
  if (absl::Status s = FromGrpc((stub.*method)(&ctx, req, &r)); !s.ok()) return s;
  return r;
}

template <class Request>
Request ForScene(const std::string& id) {
  Request req;
  req.set_scene_id(id);
  return req;
}

bool IsSceneFile(const fs::path& p) {
  std::string e = absl::AsciiStrToLower(p.extension().string());
  return e == ".gltf" || e == ".glb" || e == ".obj";
}

/// Adds a companion file when it is a regular file inside the scene folder, reached without
/// following a symlink: a link out of the folder is never read and sent (the server then
/// refuses the reference, naming it).
void AddIfExists(const fs::path& root, const std::string& rel, std::vector<std::string>* out) {
  if (rel.empty() || rel.rfind("data:", 0) == 0) return;
  std::string clean = fs::path(rel).lexically_normal().generic_string();
  if (clean.empty() || clean.rfind("..", 0) == 0 || fs::path(clean).is_absolute()) return;
  std::error_code ec;
  fs::path at = root;
  for (const auto& part : fs::path(clean)) {
    at /= part;
    if (fs::is_symlink(fs::symlink_status(at, ec))) return;
  }
  if (!fs::is_regular_file(fs::symlink_status(at, ec))) return;
  if (std::find(out->begin(), out->end(), clean) == out->end()) out->push_back(clean);
}

int HexDigit(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

/// .bin buffers and images a .gltf names by URI (percent-encoded spaces decoded).
void GltfCompanions(const fs::path& root, const std::string& main, std::vector<std::string>* out) {
  std::ifstream in(root / main);
  nlohmann::json doc = nlohmann::json::parse(in, nullptr, false);
  if (doc.is_discarded()) return;  // the server names the fault
  for (const char* key : {"buffers", "images"}) {
    if (!doc.contains(key) || !doc[key].is_array()) continue;
    for (const auto& item : doc[key]) {
      if (!item.is_object() || !item.contains("uri") || !item["uri"].is_string()) continue;
      std::string uri = item["uri"].get<std::string>();
      std::string decoded;
      for (size_t i = 0; i < uri.size(); ++i) {
        int hi = uri[i] == '%' && i + 2 < uri.size() ? HexDigit(uri[i + 1]) : -1, lo = hi >= 0 ? HexDigit(uri[i + 2]) : -1;
        if (lo >= 0) decoded.push_back(static_cast<char>(hi * 16 + lo)), i += 2;
        else decoded.push_back(uri[i]);  // "%zz" stays as written; the server names it if it matters
      }
      AddIfExists(root, decoded, out);
    }
  }
}

/// .mtl libraries an OBJ names, and the texture maps those name.
void ObjCompanions(const fs::path& root, const std::string& main, std::vector<std::string>* out) {
  std::ifstream in(root / main);
  std::string line;
  std::vector<std::string> mtls;
  while (std::getline(in, line)) {
    if (line.rfind("mtllib", 0) != 0) continue;
    std::istringstream ss(line.substr(6));
    std::string name;
    while (ss >> name) mtls.push_back(name);
  }
  for (const std::string& m : mtls) {
    AddIfExists(root, m, out);
    std::ifstream mtl(root / m);
    while (std::getline(mtl, line)) {
      std::istringstream ss(line);
      std::string key, last, tok;
      ss >> key;
      if (key.rfind("map_", 0) != 0 && key != "bump" && key != "disp" && key != "decal" && key != "norm") continue;
      while (ss >> tok) last = tok;  // options come first, the file name last
      AddIfExists(root, last, out);
    }
  }
}

}  // namespace

std::vector<std::string> EnumLabels(const google::protobuf::EnumDescriptor* e) {
  std::vector<std::string> out;
  for (int i = 0; i < e->value_count(); ++i) out.push_back(EnumLabel(e, e->value(i)->number()));
  return out;
}

std::string EnumLabel(const google::protobuf::EnumDescriptor* e, int value) {
  const google::protobuf::EnumValueDescriptor* v = e->FindValueByNumber(value);
  if (!v) return "";
  const std::string& name = v->name();
  size_t prefix = name.find('_');
  return absl::AsciiStrToLower(prefix == std::string::npos ? name : name.substr(prefix + 1));
}

int ParseEnumLabel(const google::protobuf::EnumDescriptor* e, const std::string& label) {
  for (int i = 0; i < e->value_count(); ++i)
    if (EnumLabel(e, e->value(i)->number()) == label) return e->value(i)->number();
  return -1;
}

std::string JoinLabels(const std::vector<std::string>& labels) { return absl::StrJoin(labels, ", "); }

namespace {

/// `value`'s name in `e`, kept for the life of the process (for printf's %s); null for a number
/// the proto does not name.
const char* KeptLabel(const google::protobuf::EnumDescriptor* e, int value) {
  static std::mutex mu;
  static auto* kept = new std::map<std::pair<const google::protobuf::EnumDescriptor*, int>, std::string>;
  std::lock_guard<std::mutex> lock(mu);
  auto it = kept->find({e, value});
  if (it == kept->end()) {
    std::string label = EnumLabel(e, value);
    if (label.empty()) return nullptr;
    it = kept->emplace(std::make_pair(e, value), std::move(label)).first;
  }
  return it->second.c_str();
}

}  // namespace

std::vector<std::string> TreeLabels() { return EnumLabels(v1::Tree_descriptor()); }

v1::Tree ParseTree(const std::string& name) {
  int v = ParseEnumLabel(v1::Tree_descriptor(), name);
  return v < 0 ? v1::TREE_AUTO : static_cast<v1::Tree>(v);
}

const char* TreeLabel(v1::Tree t) {
  const char* label = KeptLabel(v1::Tree_descriptor(), t);
  return label ? label : KeptLabel(v1::Tree_descriptor(), v1::TREE_AUTO);
}

std::vector<std::string> LayoutLabels() { return EnumLabels(v1::Layout_descriptor()); }

v1::Layout ParseLayout(const std::string& name) {
  int v = ParseEnumLabel(v1::Layout_descriptor(), name);
  return v < 0 ? v1::LAYOUT_DEFAULT : static_cast<v1::Layout>(v);
}

const char* LayoutLabel(v1::Layout l) {
  const char* label = KeptLabel(v1::Layout_descriptor(), l);
  return label ? label : KeptLabel(v1::Layout_descriptor(), v1::LAYOUT_DEFAULT);
}

std::string ServerAddress(const std::string& flag) {
  if (!flag.empty()) return flag;
  const char* env = std::getenv("SRDH_SERVER");
  return env && *env ? env : "127.0.0.1:50051";
}

absl::StatusOr<std::string> ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat(path, ": cannot open"));
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

absl::StatusOr<UploadPlan> PlanUpload(const std::string& path) {
  fs::path p(path);
  std::error_code ec;
  if (fs::is_directory(p, ec)) {
    std::vector<fs::path> found;
    for (const auto& e : fs::directory_iterator(p, ec))
      if (e.is_regular_file() && IsSceneFile(e.path())) found.push_back(e.path());
    if (found.empty()) return absl::NotFoundError(absl::StrCat(path, ": no .gltf, .glb or .obj file in it"));
    if (found.size() > 1) return absl::InvalidArgumentError(absl::StrCat(path, ": several scene files; name one"));
    p = found[0];
  } else if (!fs::is_regular_file(p, ec)) {
    return absl::NotFoundError(absl::StrCat(path, ": no such file or directory"));
  }
  UploadPlan plan;
  plan.root = p.parent_path().empty() ? "." : p.parent_path().string();
  plan.main_file = p.filename().string();
  plan.files = {plan.main_file};
  std::string ext = absl::AsciiStrToLower(p.extension().string());
  if (ext == ".gltf") GltfCompanions(plan.root, plan.main_file, &plan.files);
  if (ext == ".obj") ObjCompanions(plan.root, plan.main_file, &plan.files);
  return plan;
}

namespace {

/// Adds the bearer token to every call's initial metadata. An interceptor rather than call
/// credentials, because gRPC sends call credentials only over TLS, and a token over a
/// loopback plaintext channel is a valid set-up.
class TokenInterceptor final : public grpc::experimental::Interceptor {
 public:
  explicit TokenInterceptor(std::string header) : header_(std::move(header)) {}
  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    if (methods->QueryInterceptionHookPoint(grpc::experimental::InterceptionHookPoints::PRE_SEND_INITIAL_METADATA))
      methods->GetSendInitialMetadata()->insert({"authorization", header_});
    methods->Proceed();
  }

 private:
  std::string header_;
};

class TokenInterceptorFactory final : public grpc::experimental::ClientInterceptorFactoryInterface {
 public:
  explicit TokenInterceptorFactory(std::string token) : header_("Bearer " + std::move(token)) {}
  grpc::experimental::Interceptor* CreateClientInterceptor(grpc::experimental::ClientRpcInfo*) override {
    return new TokenInterceptor(header_);
  }

 private:
  std::string header_;
};

}  // namespace

std::string ChannelTarget(const std::string& target) {
  if (target.find(',') == std::string::npos || target.find("://") != std::string::npos || absl::StartsWith(target, "ipv4:") ||
      absl::StartsWith(target, "ipv6:"))
    return target;
  return (target.front() == '[' ? "ipv6:" : "ipv4:") + target;
}

const std::string& ServiceConfigJson() {
  static const std::string kConfig = R"json({
  "loadBalancingConfig": [{"round_robin": {}}],
  "methodConfig": [{
    "name": [{"service": "srdh.v1.Srdh", "method": "Occluded"}, {"service": "srdh.v1.Srdh", "method": "Intersect"},
             {"service": "srdh.v1.Srdh", "method": "GetScene"}, {"service": "srdh.v1.Srdh", "method": "ListScenes"},
             {"service": "srdh.v1.Srdh", "method": "GetStats"}, {"service": "srdh.v1.Srdh", "method": "WatchRebuild"},
             {"service": "srdh.v1.Srdh", "method": "UploadScene"}],
    "retryPolicy": {"maxAttempts": 5, "initialBackoff": "0.05s", "maxBackoff": "1s", "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"]}
  }]
})json";
  return kConfig;
}

namespace {

void SetChannelArgs(grpc::ChannelArguments& args, int max_message_bytes) {
  args.SetMaxReceiveMessageSize(max_message_bytes);
  args.SetMaxSendMessageSize(max_message_bytes);
  args.SetServiceConfigJSON(ServiceConfigJson());
  args.SetInt(GRPC_ARG_ENABLE_RETRIES, 1);
}

}  // namespace

std::string TokenFrom(const std::string& flag) {
  if (!flag.empty()) return flag;
  const char* env = std::getenv("SRDH_TOKEN");
  return env ? env : "";
}

absl::StatusOr<std::unique_ptr<Client>> Client::Connect(const std::string& target, const ConnectOptions& options) {
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (!options.tls_cert_file.empty() != !options.tls_key_file.empty())
    return absl::InvalidArgumentError("--tls-cert and --tls-key go together");
  if (!options.tls_ca_file.empty() || !options.tls_cert_file.empty()) {
    grpc::SslCredentialsOptions ssl;
    for (auto [path, field] : {std::pair{&options.tls_ca_file, &ssl.pem_root_certs}, std::pair{&options.tls_cert_file, &ssl.pem_cert_chain},
                               std::pair{&options.tls_key_file, &ssl.pem_private_key}}) {
      if (path->empty()) continue;
      absl::StatusOr<std::string> pem = ReadFile(*path);
      if (!pem.ok()) return pem.status();
      *field = *pem;
    }
    creds = grpc::SslCredentials(ssl);
  }
  grpc::ChannelArguments args;
  SetChannelArgs(args, options.max_message_bytes);
  std::vector<std::unique_ptr<grpc::experimental::ClientInterceptorFactoryInterface>> interceptors;
  if (!options.token.empty()) interceptors.push_back(std::make_unique<TokenInterceptorFactory>(options.token));
  std::unique_ptr<Client> c(new Client());
  c->stub_ = v1::Srdh::NewStub(grpc::experimental::CreateCustomChannelWithInterceptors(ChannelTarget(target), creds, args, std::move(interceptors)));
  c->call_ = options.call;
  c->target_ = target;
  c->transport_ = options.transport;
  return c;
}

Client::~Client() = default;

Client::Client(const std::string& target, int max_message_bytes) : target_(target) {
  grpc::ChannelArguments args;
  SetChannelArgs(args, max_message_bytes);
  stub_ = v1::Srdh::NewStub(grpc::CreateCustomChannel(ChannelTarget(target), grpc::InsecureChannelCredentials(), args));
}

absl::StatusOr<std::string> Client::SceneIdOf(const std::string& path) {
  absl::StatusOr<UploadPlan> plan = PlanUpload(path);
  if (!plan.ok()) return plan.status();
  std::vector<FileDigest> digests;
  std::vector<char> buf(1 << 20);
  for (const std::string& f : plan->files) {
    std::ifstream in(fs::path(plan->root) / f, std::ios::binary);
    if (!in) return absl::NotFoundError(absl::StrCat(f, ": cannot read"));
    Sha256 h;
    uint64_t size = 0;
    while (in) {
      in.read(buf.data(), buf.size());
      std::streamsize n = in.gcount();
      if (n <= 0) break;
      h.Update(buf.data(), static_cast<size_t>(n));
      size += static_cast<uint64_t>(n);
    }
    digests.push_back({f, h.HexDigest(), size});
  }
  return srdh::SceneIdOf(plan->main_file, digests);
}

absl::StatusOr<v1::SceneInfo> Client::Upload(const std::string& path, const std::string& name,
                                             std::function<void(uint64_t, uint64_t)> progress,
                                             v1::Precision default_precision) {
  absl::StatusOr<UploadPlan> plan = PlanUpload(path);
  if (!plan.ok()) return plan.status();
  grpc::ClientContext ctx;
  Apply(ctx, call_);
  v1::SceneInfo info;
  auto writer = stub_->UploadScene(&ctx, &info);
  v1::UploadSceneChunk head;
  head.mutable_header()->set_main_file(plan->main_file);
  head.mutable_header()->set_name(name.empty() ? fs::path(plan->main_file).stem().string() : name);
  head.mutable_header()->set_default_precision(default_precision);
  uint64_t total = 0;
  for (const std::string& f : plan->files) {
    auto* e = head.mutable_header()->add_files();
    e->set_path(f);
    std::error_code ec;
    uint64_t size = fs::file_size(fs::path(plan->root) / f, ec);
    if (ec) return absl::NotFoundError(absl::StrCat(f, ": ", ec.message()));
    e->set_size(size);
    total += e->size();
  }
  bool ok = writer->Write(head);
  uint64_t sent = 0;
  std::vector<char> buf(1 << 20);
  for (size_t i = 0; ok && i < plan->files.size(); ++i) {
    std::ifstream in(fs::path(plan->root) / plan->files[i], std::ios::binary);
    while (ok && in) {
      in.read(buf.data(), buf.size());
      std::streamsize n = in.gcount();
      if (n <= 0) break;
      v1::UploadSceneChunk c;
      c.mutable_data()->set_path(plan->files[i]);
      c.mutable_data()->set_data(buf.data(), static_cast<size_t>(n));
      ok = writer->Write(c);
      sent += static_cast<uint64_t>(n);
      if (progress) progress(sent, total);
    }
  }
  writer->WritesDone();
  absl::Status s = FromGrpc(writer->Finish());
  if (!s.ok()) return s;
  return info;
}

absl::StatusOr<v1::SceneInfo> Client::UploadRaw(const std::string& positions, const std::string& indices, const std::string& name) {
  grpc::ClientContext ctx;
  Apply(ctx, call_);
  v1::SceneInfo info;
  auto writer = stub_->UploadScene(&ctx, &info);
  v1::UploadSceneChunk head;
  head.mutable_header()->set_positions(positions);
  head.mutable_header()->set_indices(indices);
  head.mutable_header()->set_name(name);
  writer->Write(head);
  writer->WritesDone();
  absl::Status s = FromGrpc(writer->Finish());
  if (!s.ok()) return s;
  return info;
}

absl::StatusOr<std::vector<v1::SceneInfo>> Client::ListScenes() {
  auto r = Unary<v1::ListScenesResponse>(*stub_, call_, &v1::Srdh::Stub::ListScenes, v1::ListScenesRequest());
  if (!r.ok()) return r.status();
  return std::vector<v1::SceneInfo>(r->scenes().begin(), r->scenes().end());
}

absl::StatusOr<v1::SceneInfo> Client::GetScene(const std::string& id) {
  return Unary<v1::SceneInfo>(*stub_, call_, &v1::Srdh::Stub::GetScene, ForScene<v1::GetSceneRequest>(id));
}

absl::Status Client::DeleteScene(const std::string& id) {
  return Unary<v1::DeleteSceneResponse>(*stub_, call_, &v1::Srdh::Stub::DeleteScene, ForScene<v1::DeleteSceneRequest>(id)).status();
}

absl::StatusOr<v1::OccludedResponse> Client::Occluded(const std::string& id, const std::string& rays, v1::Tree tree,
                                                      v1::Kernel kernel, bool want_steps, v1::Layout layout, v1::Precision precision,
                                                      QueryModes modes) {
  v1::OccludedRequest req = ForScene<v1::OccludedRequest>(id);
  req.set_tree(tree);
  req.set_kernel(kernel);
  req.set_want_steps(want_steps);
  req.set_layout(layout);
  req.set_precision(precision);
  req.set_alpha(modes.alpha);
  req.set_stats(modes.stats);
  if (transport_ != Transport::kBytes && rays.size() % 32 == 0) {
    std::lock_guard<std::mutex> lock(shm_mu_);
    size_t n = rays.size() / 32;
    const uint64_t at = SharedRegion::kBatchOffset;  // after the doorbell's control block
    absl::StatusOr<SharedRegion*> region = RegionFor(at + SharedRegion::BatchBytes(n));
    if (!region.ok()) return region.status();
    if (*region) {
      v1::OccludedRequest shm = req;
      (*region)->Fill(at, rays.data(), n, &shm);
      absl::StatusOr<v1::OccludedResponse> r;
      if (!want_steps) {
        // The doorbell: no call per batch (steps do not fit its control block: those go by call).
        absl::Status bound = (*region)->Bind(req);
        r = bound.ok() ? (*region)->Ring(at, n, 0, call_.timeout_seconds) : absl::StatusOr<v1::OccludedResponse>(bound);
      } else {
        r = Unary<v1::OccludedResponse>(*stub_, call_, &v1::Srdh::Stub::Occluded, shm);
      }
      if (r.ok()) {
        last_transport_ = Transport::kShm;
        r->set_occluded((*region)->Answers(at, n), (n + 7) / 8);  // the same response the bytes path gives
        return r;
      }
      if (!DropRegion(r.status())) return r;
    }
  }
  req.set_rays(rays);
  last_transport_ = Transport::kBytes;
  return Unary<v1::OccludedResponse>(*stub_, call_, &v1::Srdh::Stub::Occluded, req);
}


namespace {

/// The pipelined loop both streamed queries share: up to `in_flight` batches of `batch_rays`
/// rays written ahead of their answers, which must come back in batch order. `make(batch,
/// begin, count)` builds a request; `take(response, begin, count)` checks one and stores it.
template <typename Req, typename Resp, typename Make, typename Take>
absl::Status Pipelined(grpc::ClientReaderWriter<Req, Resp>& stream, size_t n, size_t batch_rays, int in_flight, Make make,
                       Take take) {
  size_t batches = (n + batch_rays - 1) / batch_rays, sent = 0, received = 0;
  bool ok = true, writes_done = false;
  auto finish_writes = [&] {
    if (!writes_done) stream.WritesDone();
    writes_done = true;
  };
  while (received < batches && ok) {
    while (ok && sent < batches && sent - received < static_cast<size_t>(std::max(1, in_flight))) {
      size_t begin = sent * batch_rays;
      ok = stream.Write(make(sent, begin, std::min(batch_rays, n - begin)));
      ++sent;
    }
    if (sent == batches) finish_writes();
    Resp r;
    if (!stream.Read(&r)) break;
    if (r.batch() != received)
      return absl::InternalError(absl::StrCat("answer for batch ", r.batch(), " arrived when ", received, " was due"));
    size_t begin = received * batch_rays;
    if (absl::Status s = take(r, begin, std::min(batch_rays, n - begin)); !s.ok()) return s;
    ++received;
  }
  finish_writes();
  if (absl::Status s = FromGrpc(stream.Finish()); !s.ok()) return s;
  if (received < batches) return absl::InternalError("stream ended early");
  return absl::OkStatus();
}

absl::Status CheckWholeRays(const std::string& rays) {
  if (rays.size() % 32 != 0) return absl::InvalidArgumentError(absl::StrCat("rays: ", rays.size(), " bytes is not a whole number of 32-byte rays"));
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<Client::StreamResult> Client::OccludedStreamed(const std::string& id, const std::string& rays, size_t batch_rays,
                                                              int in_flight, v1::Tree tree, v1::Kernel kernel,
                                                              bool want_steps, v1::Layout layout, v1::Precision precision,
                                                              QueryModes modes) {
  if (absl::Status s = CheckWholeRays(rays); !s.ok()) return s;
  size_t n = rays.size() / 32;
  // Through the region: one slot per batch in flight, batch b in slot b % slots (a slot is
  // written again only after its answer was read).
  std::unique_lock<std::mutex> shm_lock(shm_mu_, std::defer_lock);
  SharedRegion* region = nullptr;
  size_t slots = std::max<size_t>(1, std::min<size_t>(std::max(1, in_flight), (n + batch_rays - 1) / std::max<size_t>(1, batch_rays)));
  uint64_t slot_bytes = SharedRegion::BatchBytes(std::min(batch_rays, n));
  if (transport_ != Transport::kBytes && n > 0) {
    shm_lock.lock();
    absl::StatusOr<SharedRegion*> r = RegionFor(SharedRegion::kBatchOffset + slots * slot_bytes);
    if (!r.ok()) return r.status();
    region = *r;
  }
  last_transport_ = region ? Transport::kShm : Transport::kBytes;
  grpc::ClientContext ctx;
  Apply(ctx, call_);
  auto stream = stub_->OccludedStream(&ctx);
  StreamResult out;
  out.occluded.resize(n);
  if (want_steps) out.steps.resize(n);
  auto make = [&](size_t batch, size_t begin, size_t count) {
    v1::OccludedRequest req;
    if (batch == 0) req.set_scene_id(id);
    if (region) region->Fill(SharedRegion::kBatchOffset + (batch % slots) * slot_bytes, rays.data() + begin * 32, count, &req);
    else req.set_rays(rays.substr(begin * 32, count * 32));
    req.set_tree(tree);
    req.set_kernel(kernel);
    req.set_layout(layout);
    req.set_want_steps(want_steps);
    req.set_precision(precision);
    req.set_alpha(modes.alpha);
    req.set_stats(modes.stats);
    req.set_batch(batch);
    return req;
  };
  auto take = [&](const v1::OccludedResponse& r, size_t begin, size_t expect) {
    size_t bytes = region ? (expect + 7) / 8 : r.occluded().size();
    if (r.ray_count() != expect || bytes < (expect + 7) / 8 || (want_steps && static_cast<size_t>(r.steps_size()) != expect))
      return absl::InternalError(absl::StrCat("batch ", r.batch(), ": a reply of ", r.ray_count(), " rays (", r.occluded().size(),
                                              " bytes, ", r.steps_size(), " steps) for ", expect, " rays sent"));
    const char* bits = region ? region->Answers(SharedRegion::kBatchOffset + (r.batch() % slots) * slot_bytes, expect) : r.occluded().data();
    for (size_t i = 0; i < expect; ++i) out.occluded[begin + i] = (static_cast<uint8_t>(bits[i / 8]) >> (i % 8)) & 1;
    if (want_steps)
      for (size_t i = 0; i < expect; ++i) out.steps[begin + i] = r.steps(static_cast<int>(i));
    out.traversal_steps += r.traversal_steps();
    out.version = r.version();
    out.tree = r.tree();
    out.layout = r.layout();
    out.precision = r.precision();
    out.alpha = r.alpha();
    out.wide_nodes += r.wide_nodes();
    return absl::OkStatus();
  };
  if (absl::Status s = Pipelined(*stream, n, batch_rays, in_flight, make, take); !s.ok()) return s;
  return out;
}

absl::StatusOr<std::vector<Client::HitResult>> Client::IntersectStreamed(const std::string& id, const std::string& rays,
                                                                        size_t batch_rays, int in_flight) {
  if (absl::Status s = CheckWholeRays(rays); !s.ok()) return s;
  size_t n = rays.size() / 32;
  grpc::ClientContext ctx;
  Apply(ctx, call_);
  auto stream = stub_->IntersectStream(&ctx);
  std::vector<HitResult> out(n);
  auto make = [&](size_t batch, size_t begin, size_t count) {
    v1::IntersectRequest req;
    if (batch == 0) req.set_scene_id(id);
    req.set_rays(rays.substr(begin * 32, count * 32));
    req.set_batch(batch);
    req.set_packed_only(true);
    return req;
  };
  auto take = [&](const v1::IntersectResponse& r, size_t begin, size_t expect) {
    size_t count = r.t().size() / 4;
    if (count != expect || r.t().size() != count * 4 || r.triangle().size() != count * 4 || r.uv().size() != count * 8)
      return absl::InternalError(absl::StrCat("batch ", r.batch(), ": packed hit arrays of ", r.t().size(), ", ", r.triangle().size(),
                                              " and ", r.uv().size(), " bytes for ", expect, " rays sent"));
    for (size_t i = 0; i < count; ++i) {
      HitResult& h = out[begin + i];
      std::memcpy(&h.t, r.t().data() + 4 * i, 4);
      std::memcpy(&h.triangle, r.triangle().data() + 4 * i, 4);
      std::memcpy(&h.u, r.uv().data() + 8 * i, 4);
      std::memcpy(&h.v, r.uv().data() + 8 * i + 4, 4);
    }
    return absl::OkStatus();
  };
  if (absl::Status s = Pipelined(*stream, n, batch_rays, in_flight, make, take); !s.ok()) return s;
  return out;
}

absl::StatusOr<v1::IntersectResponse> Client::Intersect(const std::string& id, const std::string& rays) {
  v1::IntersectRequest req = ForScene<v1::IntersectRequest>(id);
  req.set_rays(rays);
  return Unary<v1::IntersectResponse>(*stub_, call_, &v1::Srdh::Stub::Intersect, req);
}

absl::StatusOr<v1::SubmitRaysResponse> Client::SubmitRays(const std::string& id, const std::string& rays, size_t chunk_rays) {
  grpc::ClientContext ctx;
  Apply(ctx, call_);
  v1::SubmitRaysResponse r;
  auto writer = stub_->SubmitRays(&ctx, &r);
  for (size_t off = 0; off < rays.size() || off == 0; off += chunk_rays * 32) {
    v1::SubmitRaysRequest req;
    if (off == 0) req.set_scene_id(id);
    req.set_rays(rays.substr(off, chunk_rays * 32));
    if (!writer->Write(req)) break;
    if (rays.empty()) break;
  }
  writer->WritesDone();
  if (absl::Status s = FromGrpc(writer->Finish()); !s.ok()) return s;
  return r;
}

absl::StatusOr<std::string> Client::Rebuild(const std::string& id) {
  auto r = Unary<v1::RebuildResponse>(*stub_, call_, &v1::Srdh::Stub::Rebuild, ForScene<v1::RebuildRequest>(id));
  if (!r.ok()) return r.status();
  return r->job_id();
}

absl::StatusOr<v1::RebuildStatus> Client::WatchRebuild(const std::string& job, std::function<void(const v1::RebuildStatus&)> on_status) {
  grpc::ClientContext ctx;
  Apply(ctx, call_);
  v1::WatchRebuildRequest req;
  req.set_job_id(job);
  auto reader = stub_->WatchRebuild(&ctx, req);
  v1::RebuildStatus st, last;
  bool any = false;
  while (reader->Read(&st)) {
    if (on_status) on_status(st);
    last = st;
    any = true;
  }
  if (absl::Status s = FromGrpc(reader->Finish()); !s.ok()) return s;
  if (!any) return absl::InternalError("no status received");
  return last;
}

absl::StatusOr<v1::GetStatsResponse> Client::Stats(const std::string& id) {
  return Unary<v1::GetStatsResponse>(*stub_, call_, &v1::Srdh::Stub::GetStats, ForScene<v1::GetStatsRequest>(id));
}

}  // namespace srdh::client

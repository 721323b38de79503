#include "client/shm.h"

#include <fcntl.h>
#include <linux/futex.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/syscall.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cstddef>
#include <chrono>
#include <cstring>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "srdh/v1/doorbell.h"

namespace srdh::client {

static_assert(SharedRegion::kBatchOffset == v1::doorbell::kDoorbellBytes, "batches start after the control block");

bool IsLocalTarget(const std::string& target) {
  if (absl::StartsWith(target, "unix:") || absl::StartsWith(target, "unix-abstract:")) return true;
  std::string t = target;
  for (const char* scheme : {"dns:///", "ipv4:", "ipv6:"})
    if (absl::StartsWith(t, scheme)) t = t.substr(std::strlen(scheme));
  if (t.find(',') != std::string::npos) return false;  // several replicas
  return absl::StartsWith(t, "127.") || absl::StartsWith(t, "localhost:") || t == "localhost" || absl::StartsWith(t, "[::1]:");
}

absl::StatusOr<std::unique_ptr<SharedRegion>> SharedRegion::Create(v1::Srdh::Stub& stub, const CallOptions& call, uint64_t size) {
  static std::atomic<uint64_t> serial{0};
  std::unique_ptr<SharedRegion> r(new SharedRegion());
  r->name_ = absl::StrCat("srdh-shm-", ::getpid(), "-", serial.fetch_add(1));
  r->fd_ = ::memfd_create(r->name_.c_str(), MFD_CLOEXEC | MFD_ALLOW_SEALING);
  if (r->fd_ < 0) return absl::UnavailableError(absl::StrCat("shm: memfd_create: ", std::strerror(errno)));
  // Sealed before the server sees it: it cannot shrink under the server's mapping.
  if (::ftruncate(r->fd_, static_cast<off_t>(size)) != 0 || ::fcntl(r->fd_, F_ADD_SEALS, F_SEAL_SHRINK | F_SEAL_GROW | F_SEAL_SEAL) != 0)
    return absl::UnavailableError(absl::StrCat("shm: sizing and sealing the memfd: ", std::strerror(errno)));
  void* base = ::mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_SHARED, r->fd_, 0);
  if (base == MAP_FAILED) return absl::UnavailableError(absl::StrCat("shm: mmap: ", std::strerror(errno)));
  r->base_ = static_cast<uint8_t*>(base);
  r->size_ = size;
  r->ctx_ = std::make_unique<grpc::ClientContext>();
  for (const auto& [k, v] : call.metadata) r->ctx_->AddMetadata(k, v);
  r->stream_ = stub.RegisterRegion(r->ctx_.get());
  v1::RegisterRegionRequest req;
  req.set_size(size);
  v1::RegisterRegionResponse offer, resp;
  absl::Status handed = absl::OkStatus();
  // The server names a socket and a nonce; the memfd itself goes there, then the region's id
  // comes back on the stream.
  const bool offered = r->stream_->Write(req) && r->stream_->Read(&offer);
  if (offered) {
    handed = HandOverMemfd(offer.handoff_socket(), offer.handoff_nonce(), r->fd_);
    if (handed.ok() && r->stream_->Read(&resp) && !resp.region_id().empty()) {
      r->id_ = resp.region_id();
      r->server_pid_ = resp.server_pid();
      return r;
    }
  }
  if (!handed.ok()) r->ctx_->TryCancel();  // the server still waits for the memfd
  else r->stream_->WritesDone();
  grpc::Status s = r->stream_->Finish();
  r->stream_.reset();
  if (!handed.ok()) return handed;
  if (!s.ok()) return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
  return absl::UnavailableError("shm: the server ended RegisterRegion without an answer");
}

absl::Status HandOverMemfd(const std::string& socket_name, const std::string& nonce, int fd) {
  if (socket_name.size() < 2 || socket_name[0] != '@' || nonce.empty())
    return absl::UnavailableError("shm: the server named no descriptor handoff socket (a server older than this client?)");
  sockaddr_un addr{};
  const std::string name = socket_name.substr(1);
  if (name.size() + 1 > sizeof addr.sun_path) return absl::InvalidArgumentError("shm: the handoff socket's name is too long");
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path + 1, name.data(), name.size());
  int s = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (s < 0) return absl::UnavailableError(absl::StrCat("shm: socket: ", std::strerror(errno)));
  struct Closer {
    int fd;
    ~Closer() { ::close(fd); }
  } closer{s};
  timeval tv{5, 0};
  ::setsockopt(s, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
  if (::connect(s, reinterpret_cast<sockaddr*>(&addr), static_cast<socklen_t>(offsetof(sockaddr_un, sun_path) + 1 + name.size())) != 0)
    return absl::UnavailableError(absl::StrCat("shm: cannot reach the server's handoff socket ", socket_name, ": ", std::strerror(errno),
                                               " (shared memory needs the server's host and network namespace)"));
  alignas(cmsghdr) char control[CMSG_SPACE(sizeof(int))] = {};
  iovec iov{const_cast<char*>(nonce.data()), nonce.size()};
  msghdr msg{};
  msg.msg_iov = &iov;
  msg.msg_iovlen = 1;
  msg.msg_control = control;
  msg.msg_controllen = sizeof control;
  cmsghdr* c = CMSG_FIRSTHDR(&msg);
  c->cmsg_level = SOL_SOCKET;
  c->cmsg_type = SCM_RIGHTS;
  c->cmsg_len = CMSG_LEN(sizeof(int));
  std::memcpy(CMSG_DATA(c), &fd, sizeof fd);
  const bool sent = ::sendmsg(s, &msg, MSG_NOSIGNAL) == static_cast<ssize_t>(nonce.size());
  const int send_errno = errno;
  // A server that refuses the peer (another uid) answers and closes before reading, so the
  // send may fail with EPIPE: its answer is still there to read, and says why.
  char line[512];
  ssize_t n = ::recv(s, line, sizeof line - 1, sent ? 0 : MSG_DONTWAIT);
  std::string answer(line, n > 0 ? static_cast<size_t>(n) : 0);
  while (!answer.empty() && answer.back() == '\n') answer.pop_back();
  if (!sent && (answer.empty() || answer == "ok"))
    return absl::UnavailableError(absl::StrCat("shm: handing the memfd over: ", std::strerror(send_errno)));
  if (answer == "ok") return absl::OkStatus();
  if (answer.empty()) return absl::UnavailableError("shm: the handoff socket closed without an answer");
  return absl::FailedPreconditionError(absl::StrCat("shm: the server refused the memfd: ", answer));
}

absl::Status SharedRegion::Bind(const v1::OccludedRequest& request) {
  std::string wanted = request.SerializeAsString();
  if (!bound_.empty() && wanted == bound_) return absl::OkStatus();
  if (size_ < v1::doorbell::kDoorbellBytes) return absl::FailedPreconditionError("shm: the region is smaller than a doorbell's control block");
  v1::RegisterRegionRequest req;
  req.mutable_doorbell()->set_control_offset(0);
  *req.mutable_doorbell()->mutable_request() = request;
  v1::RegisterRegionResponse resp;
  bound_.clear();
  if (!stream_->Write(req) || !stream_->Read(&resp)) return absl::UnavailableError("shm: the server ended the region's stream");
  if (!resp.doorbell_bound()) return absl::Status(static_cast<absl::StatusCode>(resp.error_code()), resp.error_message());
  // The server set done to the ring it found; batches count on from there.
  ring_ = std::atomic_ref<uint32_t>(reinterpret_cast<v1::doorbell::Block*>(base_)->done).load(std::memory_order_acquire);
  bound_ = std::move(wanted);
  return absl::OkStatus();
}

absl::StatusOr<v1::OccludedResponse> SharedRegion::Ring(uint64_t offset, size_t count, uint64_t batch, double timeout_seconds) {
  using Clock = std::chrono::steady_clock;
  auto* b = reinterpret_cast<v1::doorbell::Block*>(base_);
  std::atomic_ref<uint64_t>(b->rays_offset).store(offset, std::memory_order_relaxed);
  std::atomic_ref<uint64_t>(b->ray_count).store(count, std::memory_order_relaxed);
  std::atomic_ref<uint64_t>(b->answers_offset).store(offset + 32 * uint64_t{count}, std::memory_order_relaxed);
  std::atomic_ref<uint64_t>(b->batch).store(batch, std::memory_order_relaxed);
  const uint32_t ring = ++ring_;
  std::atomic_ref<uint32_t>(b->ring).store(ring, std::memory_order_release);
  ::syscall(SYS_futex, &b->ring, FUTEX_WAKE, 1, nullptr, nullptr, 0);
  std::atomic_ref<uint32_t> done(b->done), closed(b->closed);
  const auto start = Clock::now();
  // Spin while a short batch is answered (a wake-up costs tens of microseconds), then sleep.
  while (done.load(std::memory_order_acquire) != ring && Clock::now() - start < std::chrono::microseconds(50)) __builtin_ia32_pause();
  for (;;) {
    uint32_t seen = done.load(std::memory_order_acquire);
    if (seen == ring) break;
    if (closed.load(std::memory_order_acquire)) {
      bound_.clear();
      return absl::UnavailableError("shm: the server closed the doorbell (its region was unregistered)");
    }
    if (server_pid_ && ::kill(static_cast<pid_t>(server_pid_), 0) != 0 && errno == ESRCH) {
      bound_.clear();
      return absl::UnavailableError(absl::StrCat("shm: the server (pid ", server_pid_, ") is gone"));
    }
    if (timeout_seconds > 0 && Clock::now() - start > std::chrono::duration<double>(timeout_seconds)) {
      bound_.clear();  // the batch may still be answered later: bind afresh before the next
      return absl::DeadlineExceededError(absl::StrCat("shm: no answer to the doorbell within ", timeout_seconds, " s"));
    }
    timespec ts{0, 50'000'000};
    ::syscall(SYS_futex, &b->done, FUTEX_WAIT, seen, &ts, nullptr, 0);
  }
  int32_t code = std::atomic_ref<int32_t>(b->code).load(std::memory_order_relaxed);
  uint32_t size = std::min<uint32_t>(std::atomic_ref<uint32_t>(b->payload_size).load(std::memory_order_relaxed), sizeof(b->payload));
  if (code != 0) return absl::Status(static_cast<absl::StatusCode>(code), std::string(reinterpret_cast<const char*>(b->payload), size));
  v1::OccludedResponse out;
  if (!out.ParseFromArray(b->payload, static_cast<int>(size))) return absl::InternalError("shm: the doorbell's answer does not parse");
  return out;
}

SharedRegion::~SharedRegion() {
  if (stream_) {
    stream_->WritesDone();  // the unregister: the server unmaps and ends the call
    v1::RegisterRegionResponse ignored;
    while (stream_->Read(&ignored)) {
    }
    (void)stream_->Finish();
  }
  if (base_) ::munmap(base_, size_);
  if (fd_ >= 0) ::close(fd_);
}

void SharedRegion::Fill(uint64_t offset, const char* rays, size_t count, v1::OccludedRequest* req) const {
  std::memcpy(base_ + offset, rays, 32 * count);
  v1::SharedBatch* b = req->mutable_shm();
  b->set_region_id(id_);
  b->set_rays_offset(offset);
  b->set_ray_count(count);
  b->set_answers_offset(offset + 32 * count);
}

absl::StatusOr<Transport> ParseTransport(const std::string& name) {
  if (name == "auto") return Transport::kAuto;
  if (name == "shm") return Transport::kShm;
  if (name == "bytes") return Transport::kBytes;
  return absl::InvalidArgumentError(absl::StrCat("transport '", name, "': auto, shm or bytes"));
}

const char* TransportName(Transport t) { return t == Transport::kShm ? "shm" : t == Transport::kBytes ? "bytes" : "auto"; }

void Client::SetTransport(Transport t) {
  std::lock_guard<std::mutex> lock(shm_mu_);
  transport_ = t;
  shm_failed_ = false;
  if (t == Transport::kBytes) region_.reset();
}

absl::StatusOr<SharedRegion*> Client::RegionFor(uint64_t bytes) {
  if (transport_ == Transport::kBytes) return nullptr;
  if (transport_ == Transport::kAuto && (shm_failed_ || !IsLocalTarget(target_))) return nullptr;
  if (region_ && region_->size() >= bytes) return region_.get();
  // Grown to at least twice the old size, so that a growing batch re-registers rarely.
  uint64_t size = std::max<uint64_t>({bytes, region_ ? 2 * region_->size() : 0, uint64_t{1} << 20});
  region_.reset();
  absl::StatusOr<std::unique_ptr<SharedRegion>> r = SharedRegion::Create(*stub_, call_, size);
  if (!r.ok()) {
    if (transport_ == Transport::kShm)
      return absl::Status(r.status().code(), absl::StrCat("transport shm: cannot use shared memory: ", r.status().message()));
    shm_failed_ = true;  // auto: the messages from now on
    return nullptr;
  }
  region_ = std::move(*r);
  return region_.get();
}

bool Client::DropRegion(const absl::Status& s) {
  // A region the server no longer holds (it restarted, or the stream broke): auto sends the
  // batch as bytes and registers afresh next time; shm reports it.
  if (transport_ != Transport::kAuto || !absl::StartsWith(s.message(), "shm:")) return false;
  region_.reset();
  return true;
}

}  // namespace srdh::client

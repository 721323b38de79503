#include "rpc/fd_handoff.h"

#include <poll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <random>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"

namespace srdh::service {
namespace {

constexpr int kMessageMillis = 2000;  ///< how long a connection may take to send its one message
constexpr size_t kNonceChars = 32;

std::string RandomHex(int words) {
  static std::mutex mu;
  static std::random_device rd;
  std::lock_guard<std::mutex> lock(mu);
  std::string s;
  for (int i = 0; i < words; ++i) absl::StrAppend(&s, absl::Hex(rd(), absl::kZeroPad8));
  return s;
}

void SendLine(int fd, const std::string& line) {
  std::string text = line + "\n";
  (void)::send(fd, text.data(), text.size(), MSG_NOSIGNAL | MSG_DONTWAIT);
}

}  // namespace

void OwnedFd::Reset() {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

absl::StatusOr<std::unique_ptr<FdHandoff>> FdHandoff::Start() {
  OwnedFd s(::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0));
  if (s.get() < 0) return absl::InternalError(absl::StrCat("shared memory: socket: ", std::strerror(errno)));
  const std::string name = absl::StrCat("srdh-handoff-", ::getpid(), "-", RandomHex(4));
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path + 1, name.data(), name.size());  // sun_path[0] = 0: the abstract namespace
  socklen_t len = static_cast<socklen_t>(offsetof(sockaddr_un, sun_path) + 1 + name.size());
  if (::bind(s.get(), reinterpret_cast<sockaddr*>(&addr), len) != 0 || ::listen(s.get(), 64) != 0)
    return absl::InternalError(absl::StrCat("shared memory: the descriptor handoff socket: ", std::strerror(errno)));
  OwnedFd wake(::eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK));
  if (wake.get() < 0) return absl::InternalError(absl::StrCat("shared memory: eventfd: ", std::strerror(errno)));
  std::unique_ptr<FdHandoff> h(new FdHandoff(s.Release(), "@" + name));
  h->wake_ = std::move(wake);
  h->thread_ = std::thread([p = h.get()] { p->Serve(); });
  return h;
}

FdHandoff::FdHandoff(int listener, std::string address) : listener_(listener), address_(std::move(address)) {}

FdHandoff::~FdHandoff() {
  uint64_t one = 1;
  if (wake_.get() >= 0) (void)!::write(wake_.get(), &one, sizeof one);
  if (thread_.joinable()) thread_.join();
}

std::string FdHandoff::Expect() {
  std::string nonce = RandomHex(kNonceChars / 8);
  std::lock_guard<std::mutex> lock(mu_);
  pending_[nonce];
  return nonce;
}

absl::StatusOr<HandedFd> FdHandoff::Await(const std::string& nonce, std::chrono::steady_clock::time_point deadline,
                                          const std::function<bool()>& cancelled) {
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    auto it = pending_.find(nonce);
    if (it == pending_.end()) return absl::InternalError("RegisterRegion: the handoff nonce is unknown");
    if (it->second.arrived) {
      HandedFd got = std::move(it->second.handed);
      pending_.erase(it);
      return got;
    }
    auto now = std::chrono::steady_clock::now();
    if (now >= deadline || cancelled()) {
      pending_.erase(it);
      if (now >= deadline)
        return absl::DeadlineExceededError(
            absl::StrCat("RegisterRegion: no descriptor arrived on the handoff socket ", address_, " in time"));
      return absl::CancelledError("RegisterRegion: cancelled while waiting for the descriptor");
    }
    cv_.wait_until(lock, std::min(deadline, now + std::chrono::milliseconds(50)));
  }
}

void FdHandoff::Serve() {
  for (;;) {
    pollfd fds[2] = {{listener_.get(), POLLIN, 0}, {wake_.get(), POLLIN, 0}};
    if (::poll(fds, 2, -1) < 0) {
      if (errno == EINTR) continue;
      return;
    }
    if (fds[1].revents) return;
    if (!(fds[0].revents & POLLIN)) continue;
    OwnedFd conn(::accept4(listener_.get(), nullptr, nullptr, SOCK_CLOEXEC | SOCK_NONBLOCK));
    if (conn.get() >= 0) Take(std::move(conn));
  }
}

void FdHandoff::Take(OwnedFd conn) {
  ucred peer{};
  socklen_t plen = sizeof peer;
  if (::getsockopt(conn.get(), SOL_SOCKET, SO_PEERCRED, &peer, &plen) != 0 || plen != sizeof peer) {
    SendLine(conn.get(), "error: the peer's credentials cannot be read");
    return;
  }
  if (peer.uid != ::geteuid()) {
    SendLine(conn.get(), absl::StrCat("error: shared memory is only for processes of the server's user (uid ", ::geteuid(), ")"));
    return;
  }
  pollfd p{conn.get(), POLLIN, 0};
  if (::poll(&p, 1, kMessageMillis) <= 0) {
    SendLine(conn.get(), "error: no message within 2 s");
    return;
  }
  char data[kNonceChars + 8];
  alignas(cmsghdr) char control[CMSG_SPACE(sizeof(int) * 4)];
  iovec iov{data, sizeof data};
  msghdr msg{};
  msg.msg_iov = &iov;
  msg.msg_iovlen = 1;
  msg.msg_control = control;
  msg.msg_controllen = sizeof control;
  ssize_t n = ::recvmsg(conn.get(), &msg, MSG_CMSG_CLOEXEC | MSG_DONTWAIT);
  std::vector<OwnedFd> received;  // every descriptor that came, closed unless kept
  for (cmsghdr* c = n >= 0 ? CMSG_FIRSTHDR(&msg) : nullptr; c; c = CMSG_NXTHDR(&msg, c)) {
    if (c->cmsg_level != SOL_SOCKET || c->cmsg_type != SCM_RIGHTS) continue;
    size_t count = (c->cmsg_len - CMSG_LEN(0)) / sizeof(int);
    for (size_t i = 0; i < count; ++i) {
      int fd;
      std::memcpy(&fd, CMSG_DATA(c) + i * sizeof(int), sizeof fd);
      received.emplace_back(fd);
    }
  }
  if (n <= 0) {
    SendLine(conn.get(), "error: no message");
    return;
  }
  if (msg.msg_flags & MSG_CTRUNC) {
    SendLine(conn.get(), "error: more descriptors than one were sent");
    return;
  }
  if (received.size() != 1) {
    SendLine(conn.get(), absl::StrCat("error: the message carries ", received.size(), " descriptors; send exactly one (SCM_RIGHTS)"));
    return;
  }
  absl::string_view nonce_view(data, static_cast<size_t>(n));
  absl::ConsumeSuffix(&nonce_view, "\n");
  const std::string nonce(nonce_view);
  std::lock_guard<std::mutex> lock(mu_);
  auto it = pending_.find(nonce);
  if (nonce.size() != kNonceChars || it == pending_.end() || it->second.arrived) {
    SendLine(conn.get(), "error: unknown or spent nonce (RegisterRegionResponse.handoff_nonce is good once, while its call waits)");
    return;
  }
  it->second.arrived = true;
  it->second.handed = HandedFd{std::move(received[0]), peer.pid, peer.uid};
  cv_.notify_all();
  SendLine(conn.get(), "ok");
}

}  // namespace srdh::service

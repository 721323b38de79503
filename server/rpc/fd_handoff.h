// The descriptor handoff for RegisterRegion: a client passes its memfd itself (SCM_RIGHTS)
// over a unix socket of the server's, so that only a process that holds a memory object can
// register it, and the server never opens another process's files with its own rights.
//
// The socket is in the abstract namespace (no file: nothing outside the data directory is
// written), under a random name. Every connection's peer is checked by SO_PEERCRED before a
// byte is read: a process of another user is refused. A connection sends one message: a nonce
// that a RegisterRegion stream was given, with exactly one descriptor attached; it is answered
// with one line, "ok" or "error: <why>". A nonce is good once, for the call that holds it.
#pragma once

#include <sys/types.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <functional>
#include <map>
#include <mutex>
#include <string>
#include <thread>

#include "absl/status/statusor.h"

namespace srdh::service {

/// A descriptor closed when this lets go of it.
class OwnedFd {
 public:
  OwnedFd() = default;
  explicit OwnedFd(int fd) : fd_(fd) {}
  ~OwnedFd() { Reset(); }
  OwnedFd(OwnedFd&& o) noexcept : fd_(o.Release()) {}
  OwnedFd& operator=(OwnedFd&& o) noexcept {
    if (this != &o) {
      Reset();
      fd_ = o.Release();
    }
    return *this;
  }
  int get() const { return fd_; }
  int Release() {
    int f = fd_;
    fd_ = -1;
    return f;
  }
  void Reset();

 private:
  int fd_ = -1;
};

/// A descriptor as it arrived, with the credentials of the process that sent it.
struct HandedFd {
  OwnedFd fd;
  pid_t pid = 0;  ///< the sender (SO_PEERCRED): the region lives as long as this process
  uid_t uid = 0;
};

class FdHandoff {
 public:
  /// Listens on a fresh abstract socket; the error says why it could not.
  static absl::StatusOr<std::unique_ptr<FdHandoff>> Start();
  ~FdHandoff();
  FdHandoff(const FdHandoff&) = delete;
  FdHandoff& operator=(const FdHandoff&) = delete;

  /// The socket's name as clients connect to it: "@" then the abstract name (the "@" stands
  /// for the leading NUL byte, as `ss -x` shows it).
  const std::string& address() const { return address_; }

  /// A fresh nonce (128 random bits, hex) that a descriptor may be handed with, once.
  std::string Expect();
  /// Waits until a descriptor arrives with `nonce`, `deadline` passes (DEADLINE_EXCEEDED), or
  /// `cancelled` returns true (CANCELLED; polled every 50 ms). The nonce is spent either way.
  absl::StatusOr<HandedFd> Await(const std::string& nonce, std::chrono::steady_clock::time_point deadline,
                                 const std::function<bool()>& cancelled);

 private:
  FdHandoff(int listener, std::string address);
  void Serve();
  /// One connection: its peer checked, its one message read (with a deadline), its line sent.
  void Take(OwnedFd conn);

  struct Pending {
    bool arrived = false;
    HandedFd handed;
  };

  OwnedFd listener_;
  OwnedFd wake_;  ///< an eventfd that ends Serve()
  const std::string address_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::map<std::string, Pending> pending_;  ///< by nonce; at most one entry per RegisterRegion call waiting
  std::thread thread_;
};

}  // namespace srdh::service

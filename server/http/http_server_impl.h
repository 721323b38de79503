// The HTTP side's server inside (http/http_server.h): its connections and the loop that
// holds them. http_server.cc has the loop, accepting and the deadlines; http_connection.cc
// what one connection does (TLS, reading its head, writing its answer, lingering). Internal
// to http/.
#pragma once

#include <openssl/ssl.h>
#include <sys/types.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include "http/http_server.h"

namespace srdh::service {
namespace http_loop {

using Clock = std::chrono::steady_clock;

inline Clock::duration Seconds(double s) { return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s)); }

enum class State { kHandshake, kHead, kWorker, kWrite, kLinger };

struct Conn {
  uint64_t id = 0;
  int fd = -1;
  SSL* ssl = nullptr;
  State state = State::kHead;
  std::string in;    ///< the request head being read (and any bytes after it)
  size_t scan = 0;   ///< where the search for the head's end goes on
  std::string out;   ///< the response being written
  size_t out_off = 0;
  Clock::time_point since, deadline;
  uint64_t requests = 0;
  size_t lingered = 0;
  uint32_t events = 0;      ///< the epoll interest now registered
  uint32_t tls_want = 0;    ///< EPOLLIN/EPOLLOUT that the last TLS call waits for; 0: none
  bool close_after = false;  ///< close (after lingering) once the response is written
  bool dead = false;         ///< gone from epoll while a worker has its request
};

inline constexpr uint64_t kListenId = 0, kWakeId = 1, kFirstConnId = 16;

}  // namespace http_loop

class HttpServer::Impl {
  using Clock = http_loop::Clock;
  using Conn = http_loop::Conn;

 public:
  Impl(Options options, Handler handler) : opt_(std::move(options)), handler_(std::move(handler)) {}
  ~Impl() { Stop(); }

  absl::Status Init(const std::string& host, int port);
  void Run();
  void Stop();
  int port() const { return port_; }
  Counters counters() const {
    return {accepted_.load(), requests_.load(), head_timeouts_.load(), evicted_.load(), refused_.load(), bad_heads_.load(),
            bodies_refused_.load()};
  }

 private:
  struct Job {
    uint64_t id;
    HttpRequest req;
    bool close;
  };
  struct Done {
    uint64_t id;
    std::string bytes;
  };

  void Work();
  void Accept();
  bool EvictOne();
  void Handle(Conn* c, uint32_t events);
  void Handshake(Conn* c);
  void Read(Conn* c);
  bool TryHead(Conn* c);
  void Answer(Conn* c, int status, std::string text);
  void StartWrite(Conn* c, std::string bytes);
  void Write(Conn* c);
  void StartLinger(Conn* c);
  void Linger(Conn* c);
  void Close(Conn* c);
  void Sweep(Clock::time_point now);
  void SetInterest(Conn* c, uint32_t events);
  void SetDeadline(Conn* c, Clock::time_point t) {
    c->deadline = t;
    next_deadline_ = std::min(next_deadline_, t);
  }
  /// >0: bytes; 0: the peer closed; -1: would block (c->tls_want says on what); -2: error.
  ssize_t ReadSome(Conn* c, char* buf, size_t n);
  ssize_t WriteSome(Conn* c, const char* buf, size_t n);
  ssize_t TlsResult(Conn* c, int r);

  Options opt_;
  Handler handler_;
  SSL_CTX* ctx_ = nullptr;
  int listen_fd_ = -1, epfd_ = -1, wake_fd_ = -1, port_ = 0;
  std::thread loop_;
  std::vector<std::thread> workers_;
  std::atomic<bool> stop_{false};
  bool stopped_ = false;

  // The loop thread's own.
  std::unordered_map<uint64_t, std::unique_ptr<Conn>> conns_;
  uint64_t next_id_ = http_loop::kFirstConnId;
  Clock::time_point next_deadline_ = Clock::time_point::max();
  Clock::time_point accept_paused_until_ = Clock::time_point::min();
  bool accept_paused_ = false;

  // Between the loop and the workers.
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<Job> jobs_;
  std::deque<Done> done_;
  bool workers_stop_ = false;

  std::atomic<uint64_t> accepted_{0}, requests_{0}, head_timeouts_{0}, evicted_{0}, refused_{0}, bad_heads_{0}, bodies_refused_{0};
};

}  // namespace srdh::service

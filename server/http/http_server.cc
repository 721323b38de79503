#include "http/http_server.h"

#include <fcntl.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <openssl/err.h>
#include <openssl/ssl.h>
#include <signal.h>
#include <sys/epoll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>

#include "absl/strings/str_cat.h"
#include "http/http_server_impl.h"
#include "http/http_wire.h"

namespace srdh::service {

using namespace http_loop;
using namespace http_wire;

absl::Status HttpServer::Impl::Init(const std::string& host, int port) {
  // SSL_write writes with write(2), which raises SIGPIPE on a connection the peer has reset;
  // the process ignores SIGPIPE (as cpp-httplib's server, which this replaces, made it do).
  signal(SIGPIPE, SIG_IGN);
  if (!opt_.cert_file.empty() || !opt_.key_file.empty()) {
    ctx_ = SSL_CTX_new(TLS_server_method());
    if (!ctx_) return absl::InternalError("cannot make a TLS context");
    SSL_CTX_set_min_proto_version(ctx_, TLS1_2_VERSION);
    SSL_CTX_set_options(ctx_, SSL_OP_NO_COMPRESSION | SSL_OP_NO_RENEGOTIATION);
    SSL_CTX_set_mode(ctx_, SSL_MODE_ENABLE_PARTIAL_WRITE | SSL_MODE_ACCEPT_MOVING_WRITE_BUFFER | SSL_MODE_RELEASE_BUFFERS);
    if (SSL_CTX_use_certificate_chain_file(ctx_, opt_.cert_file.c_str()) != 1 ||
        SSL_CTX_use_PrivateKey_file(ctx_, opt_.key_file.c_str(), SSL_FILETYPE_PEM) != 1 || SSL_CTX_check_private_key(ctx_) != 1) {
      ERR_clear_error();
      return absl::InvalidArgumentError("not a certificate and key the HTTPS side can use");
    }
  }
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  hints.ai_flags = AI_PASSIVE;
  addrinfo* res = nullptr;
  std::string service = std::to_string(port);
  if (getaddrinfo(host.empty() ? nullptr : host.c_str(), service.c_str(), &hints, &res) != 0 || !res)
    return absl::UnavailableError("cannot resolve the address");
  for (addrinfo* a = res; a && listen_fd_ < 0; a = a->ai_next) {
    int fd = socket(a->ai_family, a->ai_socktype | SOCK_NONBLOCK | SOCK_CLOEXEC, a->ai_protocol);
    if (fd < 0) continue;
    int one = 1, zero = 0;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
    if (a->ai_family == AF_INET6) setsockopt(fd, IPPROTO_IPV6, IPV6_V6ONLY, &zero, sizeof(zero));
    if (bind(fd, a->ai_addr, a->ai_addrlen) == 0 && listen(fd, opt_.listen_backlog) == 0) {
      listen_fd_ = fd;
    } else {
      close(fd);
    }
  }
  freeaddrinfo(res);
  if (listen_fd_ < 0) return absl::UnavailableError("cannot listen");
  sockaddr_storage ss{};
  socklen_t len = sizeof(ss);
  getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&ss), &len);
  port_ = ntohs(ss.ss_family == AF_INET6 ? reinterpret_cast<sockaddr_in6*>(&ss)->sin6_port : reinterpret_cast<sockaddr_in*>(&ss)->sin_port);
  epfd_ = epoll_create1(EPOLL_CLOEXEC);
  wake_fd_ = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
  if (epfd_ < 0 || wake_fd_ < 0) return absl::InternalError("cannot make an epoll set");
  epoll_event ev{};
  ev.events = EPOLLIN;
  ev.data.u64 = kListenId;
  epoll_ctl(epfd_, EPOLL_CTL_ADD, listen_fd_, &ev);
  ev.data.u64 = kWakeId;
  epoll_ctl(epfd_, EPOLL_CTL_ADD, wake_fd_, &ev);
  for (int i = 0; i < std::max(1, opt_.workers); ++i) workers_.emplace_back([this] { Work(); });
  loop_ = std::thread([this] { Run(); });
  return absl::OkStatus();
}

void HttpServer::Impl::Stop() {
  if (stopped_) return;
  stopped_ = true;
  stop_ = true;
  if (wake_fd_ >= 0) {
    uint64_t one = 1;
    ssize_t w = write(wake_fd_, &one, sizeof(one));
    (void)w;
  }
  if (loop_.joinable()) loop_.join();
  {
    std::lock_guard<std::mutex> lock(mu_);
    workers_stop_ = true;
  }
  cv_.notify_all();
  for (std::thread& t : workers_) t.join();
  for (auto& [id, c] : conns_) {
    if (c->ssl) SSL_free(c->ssl);
    close(c->fd);
  }
  conns_.clear();
  if (listen_fd_ >= 0) close(listen_fd_);
  if (epfd_ >= 0) close(epfd_);
  if (wake_fd_ >= 0) close(wake_fd_);
  if (ctx_) SSL_CTX_free(ctx_);
}

void HttpServer::Impl::Work() {
  for (;;) {
    Job job;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [this] { return workers_stop_ || !jobs_.empty(); });
      if (workers_stop_) return;
      job = std::move(jobs_.front());
      jobs_.pop_front();
    }
    HttpResponse res;
    try {
      handler_(job.req, res);
    } catch (const std::exception& e) {
      res = HttpResponse{.status = 500, .body = absl::StrCat("internal error: ", e.what(), "\n")};
    } catch (...) {
      res = HttpResponse{.status = 500, .body = "internal error\n"};
    }
    std::string bytes = Serialize(&job.req, res, job.close, opt_.keep_alive_s);
    {
      std::lock_guard<std::mutex> lock(mu_);
      done_.push_back({job.id, std::move(bytes)});
    }
    uint64_t one = 1;
    ssize_t w = write(wake_fd_, &one, sizeof(one));
    (void)w;
  }
}

void HttpServer::Impl::Run() {
  std::vector<epoll_event> events(128);
  while (!stop_) {
    Clock::time_point now = Clock::now();
    int timeout_ms = 1000;
    if (next_deadline_ != Clock::time_point::max())
      timeout_ms = static_cast<int>(std::clamp<int64_t>(
          std::chrono::duration_cast<std::chrono::milliseconds>(next_deadline_ - now).count() + 1, 0, 1000));
    int n = epoll_wait(epfd_, events.data(), static_cast<int>(events.size()), timeout_ms);
    if (n < 0 && errno != EINTR) break;
    for (int i = 0; i < n && !stop_; ++i) {
      uint64_t id = events[i].data.u64;
      if (id == kListenId) {
        Accept();
      } else if (id == kWakeId) {
        uint64_t v;
        ssize_t r = read(wake_fd_, &v, sizeof(v));
        (void)r;
        std::deque<Done> done;
        {
          std::lock_guard<std::mutex> lock(mu_);
          done.swap(done_);
        }
        for (Done& d : done) {
          auto it = conns_.find(d.id);
          if (it == conns_.end()) continue;
          Conn* c = it->second.get();
          if (c->dead) {
            Close(c);
          } else {
            StartWrite(c, std::move(d.bytes));
          }
        }
      } else {
        auto it = conns_.find(id);
        if (it != conns_.end()) Handle(it->second.get(), events[i].events);
      }
    }
    now = Clock::now();
    if (now >= next_deadline_) Sweep(now);
  }
}

void HttpServer::Impl::Accept() {
  for (int i = 0; i < 64; ++i) {
    int fd = accept4(listen_fd_, nullptr, nullptr, SOCK_NONBLOCK | SOCK_CLOEXEC);
    if (fd < 0) {
      if (errno == EAGAIN || errno == EWOULDBLOCK) return;
      if (errno == EMFILE || errno == ENFILE || errno == ENOBUFS || errno == ENOMEM) {
        // Out of descriptors: free one held by a waiting connection, or stop accepting for a
        // moment (the listen socket would report ready again at once).
        if (EvictOne()) continue;
        epoll_event ev{};
        ev.data.u64 = kListenId;
        epoll_ctl(epfd_, EPOLL_CTL_MOD, listen_fd_, &ev);
        accept_paused_ = true;
        accept_paused_until_ = Clock::now() + std::chrono::milliseconds(100);
        next_deadline_ = std::min(next_deadline_, accept_paused_until_);
        return;
      }
      continue;  // ECONNABORTED, EINTR, EPROTO: the next one
    }
    ++accepted_;
    if (static_cast<int>(conns_.size()) >= opt_.max_connections && !EvictOne()) {
      ++refused_;
      close(fd);
      continue;
    }
    int one = 1;
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
    auto c = std::make_unique<Conn>();
    c->id = next_id_++;
    c->fd = fd;
    Clock::time_point now = Clock::now();
    c->since = now;
    if (ctx_) {
      c->ssl = SSL_new(ctx_);
      if (!c->ssl) {
        ERR_clear_error();
        close(fd);
        continue;
      }
      SSL_set_fd(c->ssl, fd);
      SSL_set_accept_state(c->ssl);
      c->state = State::kHandshake;
    }
    SetDeadline(c.get(), now + Seconds(opt_.head_timeout_s));
    epoll_event ev{};
    ev.events = EPOLLIN;
    ev.data.u64 = c->id;
    if (epoll_ctl(epfd_, EPOLL_CTL_ADD, fd, &ev) != 0) {
      if (c->ssl) SSL_free(c->ssl);
      close(fd);
      continue;
    }
    c->events = EPOLLIN;
    uint64_t id = c->id;
    conns_.emplace(id, std::move(c));
  }
}

bool HttpServer::Impl::EvictOne() {
  Conn* pick = nullptr;
  for (auto& [id, c] : conns_) {
    Conn* x = c.get();
    if (x->dead || x->state == State::kWorker || x->state == State::kWrite) continue;
    auto rank = [](const Conn* k) { return k->state == State::kLinger ? 0 : 1; };
    if (!pick || rank(x) < rank(pick) || (rank(x) == rank(pick) && x->since < pick->since)) pick = x;
  }
  if (!pick) return false;
  ++evicted_;
  Close(pick);
  return true;
}


void HttpServer::Impl::Sweep(Clock::time_point now) {
  next_deadline_ = Clock::time_point::max();
  if (accept_paused_) {
    if (now >= accept_paused_until_) {
      epoll_event ev{};
      ev.events = EPOLLIN;
      ev.data.u64 = kListenId;
      epoll_ctl(epfd_, EPOLL_CTL_MOD, listen_fd_, &ev);
      accept_paused_ = false;
    } else {
      next_deadline_ = accept_paused_until_;
    }
  }
  std::vector<Conn*> expired;
  for (auto& [id, c] : conns_) {
    if (c->dead || c->state == State::kWorker) continue;
    if (c->deadline <= now) {
      expired.push_back(c.get());
    } else {
      next_deadline_ = std::min(next_deadline_, c->deadline);
    }
  }
  for (Conn* c : expired) {
    if (c->state == State::kHandshake || (c->state == State::kHead && (c->requests == 0 || !c->in.empty()))) ++head_timeouts_;
    Close(c);
  }
}

HttpServer::HttpServer(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
HttpServer::~HttpServer() = default;
int HttpServer::port() const { return impl_->port(); }
HttpServer::Counters HttpServer::counters() const { return impl_->counters(); }

absl::StatusOr<std::unique_ptr<HttpServer>> HttpServer::Start(const std::string& host, int port, const Options& options,
                                                              Handler handler) {
  auto impl = std::make_unique<Impl>(options, std::move(handler));
  absl::Status s = impl->Init(host, port);
  if (!s.ok()) return s;
  return std::unique_ptr<HttpServer>(new HttpServer(std::move(impl)));
}

}  // namespace srdh::service

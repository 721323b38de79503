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
#include <zlib.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <limits>
#include <mutex>
#include <thread>
#include <unordered_map>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

using Clock = std::chrono::steady_clock;

Clock::duration Seconds(double s) { return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s)); }

char LowerChar(char c) { return c >= 'A' && c <= 'Z' ? static_cast<char>(c - 'A' + 'a') : c; }

std::string Lower(std::string_view s) {
  std::string out(s);
  for (char& c : out) c = LowerChar(c);
  return out;
}

std::string_view Trim(std::string_view s) {
  while (!s.empty() && (s.front() == ' ' || s.front() == '\t')) s.remove_prefix(1);
  while (!s.empty() && (s.back() == ' ' || s.back() == '\t')) s.remove_suffix(1);
  return s;
}

/// A character of an RFC 9110 token (method and header names).
bool IsTokenChar(char c) {
  if ((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9')) return true;
  return std::strchr("!#$%&'*+-.^_`|~", c) != nullptr && c != '\0';
}

bool IsToken(std::string_view s) { return !s.empty() && std::all_of(s.begin(), s.end(), IsTokenChar); }

int HexValue(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  c = LowerChar(c);
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  return -1;
}

std::string PercentDecode(std::string_view s) {
  std::string out;
  out.reserve(s.size());
  for (size_t i = 0; i < s.size(); ++i) {
    if (s[i] == '+') {
      out += ' ';
    } else if (s[i] == '%' && i + 2 < s.size() && HexValue(s[i + 1]) >= 0 && HexValue(s[i + 2]) >= 0) {
      out += static_cast<char>(HexValue(s[i + 1]) * 16 + HexValue(s[i + 2]));
      i += 2;
    } else {
      out += s[i];
    }
  }
  return out;
}

/// Whether a comma-separated header value (Connection) holds `token`, case-insensitively.
bool HasToken(std::string_view list, std::string_view token) {
  while (!list.empty()) {
    size_t comma = list.find(',');
    std::string_view item = Trim(list.substr(0, comma));
    if (Lower(item) == token) return true;
    if (comma == std::string_view::npos) break;
    list.remove_prefix(comma + 1);
  }
  return false;
}

/// Whether an Accept-Encoding value accepts gzip (with a q-value above 0, when it has one).
bool AcceptsGzip(std::string_view list) {
  while (!list.empty()) {
    size_t comma = list.find(',');
    std::string_view item = list.substr(0, comma);
    size_t semi = item.find(';');
    std::string name = Lower(Trim(item.substr(0, semi)));
    if (name == "gzip" || name == "x-gzip") {
      if (semi == std::string_view::npos) return true;
      std::string params = Lower(item.substr(semi + 1));
      size_t q = params.find("q=");
      return q == std::string::npos || std::strtod(params.c_str() + q + 2, nullptr) > 0;
    }
    if (comma == std::string_view::npos) break;
    list.remove_prefix(comma + 1);
  }
  return false;
}

std::optional<std::string> Gzip(const std::string& in) {
  z_stream z{};
  if (deflateInit2(&z, Z_DEFAULT_COMPRESSION, Z_DEFLATED, 15 + 16, 8, Z_DEFAULT_STRATEGY) != Z_OK) return std::nullopt;
  std::string out(deflateBound(&z, in.size()), '\0');
  z.next_in = reinterpret_cast<Bytef*>(const_cast<char*>(in.data()));
  z.avail_in = static_cast<uInt>(in.size());
  z.next_out = reinterpret_cast<Bytef*>(out.data());
  z.avail_out = static_cast<uInt>(out.size());
  int rc = deflate(&z, Z_FINISH);
  out.resize(z.total_out);
  deflateEnd(&z);
  if (rc != Z_STREAM_END) return std::nullopt;
  return out;
}

const char* Reason(int status) {
  switch (status) {
    case 200: return "OK";
    case 400: return "Bad Request";
    case 401: return "Unauthorized";
    case 403: return "Forbidden";
    case 404: return "Not Found";
    case 405: return "Method Not Allowed";
    case 411: return "Length Required";
    case 413: return "Content Too Large";
    case 414: return "URI Too Long";
    case 431: return "Request Header Fields Too Large";
    case 500: return "Internal Server Error";
    case 501: return "Not Implemented";
    case 503: return "Service Unavailable";
    case 505: return "HTTP Version Not Supported";
    default: return status < 400 ? "OK" : status < 500 ? "Client Error" : "Server Error";
  }
}

/// The bytes of a response (without the body when `req` is a HEAD). `req` is null for the
/// answers the loop gives itself to heads that do not parse.
std::string Serialize(const HttpRequest* req, HttpResponse& res, bool close, double keep_alive_s) {
  std::string body = std::move(res.body);
  bool gzipped = false, vary = false;
  if (req && body.size() >= 1024 && res.status == 200) {
    vary = true;
    if (AcceptsGzip(req->Header("accept-encoding"))) {
      std::optional<std::string> z = Gzip(body);
      if (z && z->size() < body.size()) {
        body = std::move(*z);
        gzipped = true;
      }
    }
  }
  std::string out = absl::StrCat("HTTP/1.1 ", res.status, " ", Reason(res.status), "\r\n");
  if (!res.content_type.empty()) absl::StrAppend(&out, "Content-Type: ", res.content_type, "\r\n");
  absl::StrAppend(&out, "Content-Length: ", body.size(), "\r\n");
  if (gzipped) out += "Content-Encoding: gzip\r\n";
  if (vary) out += "Vary: Accept-Encoding\r\n";
  for (const auto& [name, value] : res.headers) absl::StrAppend(&out, name, ": ", value, "\r\n");
  if (close) {
    out += "Connection: close\r\n";
  } else {
    if (req && req->minor_version == 0) out += "Connection: keep-alive\r\n";
    absl::StrAppend(&out, "Keep-Alive: timeout=", static_cast<int>(keep_alive_s), "\r\n");
  }
  out += "\r\n";
  if (!(req && req->method == "HEAD")) out += body;
  return out;
}

/// Where a request head ends in `buf` (the index after its empty line), searching from
/// `*scan`; npos when it has not ended yet, with `*scan` moved to where the next search starts.
size_t FindHeadEnd(const std::string& buf, size_t* scan) {
  for (size_t i = *scan; i < buf.size(); ++i) {
    if (buf[i] != '\n') continue;
    if (i + 1 < buf.size() && buf[i + 1] == '\n') return i + 2;
    if (i + 2 < buf.size() && buf[i + 1] == '\r' && buf[i + 2] == '\n') return i + 3;
  }
  *scan = buf.size() >= 2 ? buf.size() - 2 : 0;
  return std::string::npos;
}

/// Parses a complete head (ending in its empty line); 0 when it parsed, else the status to
/// answer.
int ParseHead(std::string_view head, HttpRequest* req) {
  std::vector<std::string_view> lines;
  while (!head.empty()) {
    size_t nl = head.find('\n');
    std::string_view line = head.substr(0, nl);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    if (line.empty()) break;
    lines.push_back(line);
    if (nl == std::string_view::npos) break;
    head.remove_prefix(nl + 1);
  }
  if (lines.empty()) return 400;
  constexpr size_t kMaxHeaders = 100;
  if (lines.size() > kMaxHeaders + 1) return 431;
  std::string_view rl = lines[0];
  size_t sp1 = rl.find(' '), sp2 = rl.rfind(' ');
  if (sp1 == std::string_view::npos || sp1 == sp2) return 400;
  std::string_view method = rl.substr(0, sp1), target = rl.substr(sp1 + 1, sp2 - sp1 - 1), version = rl.substr(sp2 + 1);
  if (!IsToken(method) || target.empty()) return 400;
  for (char c : target)
    if (static_cast<unsigned char>(c) <= ' ' || c == 0x7f) return 400;
  if (version.size() != 8 || version.substr(0, 5) != "HTTP/" || version[6] != '.') return 400;
  if (version[5] != '1' || (version[7] != '0' && version[7] != '1')) return 505;
  req->method = std::string(method);
  req->minor_version = version[7] - '0';
  // The absolute form (a proxy's): the path is what follows the authority.
  for (std::string_view scheme : {"http://", "https://"}) {
    if (target.size() > scheme.size() && Lower(target.substr(0, scheme.size())) == scheme) {
      size_t slash = target.find('/', scheme.size());
      target = slash == std::string_view::npos ? std::string_view("/") : target.substr(slash);
      break;
    }
  }
  size_t q = target.find('?');
  req->path = std::string(target.substr(0, q));
  req->query = q == std::string_view::npos ? "" : std::string(target.substr(q + 1));
  bool have_length = false, chunked = false;
  for (size_t i = 1; i < lines.size(); ++i) {
    std::string_view line = lines[i];
    if (line.front() == ' ' || line.front() == '\t') return 400;  // obsolete line folding
    size_t colon = line.find(':');
    if (colon == std::string_view::npos || !IsToken(line.substr(0, colon))) return 400;
    std::string_view value = Trim(line.substr(colon + 1));
    for (char c : value)
      if ((static_cast<unsigned char>(c) < ' ' && c != '\t') || c == 0x7f) return 400;
    std::string name = Lower(line.substr(0, colon));
    if (name == "content-length") {
      if (value.empty() || value.size() > 19 || !std::all_of(value.begin(), value.end(), [](char c) { return c >= '0' && c <= '9'; }))
        return 400;
      uint64_t n = std::strtoull(std::string(value).c_str(), nullptr, 10);
      if (have_length && n != req->content_length) return 400;
      have_length = true;
      req->content_length = n;
    } else if (name == "transfer-encoding") {
      chunked = true;
    }
    req->headers.emplace_back(std::move(name), std::string(value));
  }
  req->has_body = chunked || req->content_length > 0;
  return 0;
}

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

constexpr uint64_t kListenId = 0, kWakeId = 1, kFirstConnId = 16;

}  // namespace

std::string HttpRequest::Header(std::string_view lower_name) const {
  for (const auto& [name, value] : headers)
    if (name == lower_name) return value;
  return "";
}

std::optional<std::string> HttpRequest::Param(std::string_view name) const {
  std::string_view q = query;
  while (!q.empty()) {
    size_t amp = q.find('&');
    std::string_view item = q.substr(0, amp);
    size_t eq = item.find('=');
    if (PercentDecode(item.substr(0, eq)) == name) return eq == std::string_view::npos ? "" : PercentDecode(item.substr(eq + 1));
    if (amp == std::string_view::npos) break;
    q.remove_prefix(amp + 1);
  }
  return std::nullopt;
}

class HttpServer::Impl {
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
  uint64_t next_id_ = kFirstConnId;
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

void HttpServer::Impl::Handle(Conn* c, uint32_t events) {
  if (events & (EPOLLERR | EPOLLHUP)) {
    if (c->state == State::kWorker) {
      // The worker's answer has nowhere to go; the connection is closed when it comes.
      epoll_ctl(epfd_, EPOLL_CTL_DEL, c->fd, nullptr);
      c->dead = true;
      return;
    }
    Close(c);
    return;
  }
  switch (c->state) {
    case State::kHandshake: Handshake(c); break;
    case State::kHead: Read(c); break;
    case State::kWrite: Write(c); break;
    case State::kLinger: Linger(c); break;
    case State::kWorker: SetInterest(c, 0); break;
  }
}

void HttpServer::Impl::SetInterest(Conn* c, uint32_t events) {
  if (c->events == events) return;
  epoll_event ev{};
  ev.events = events;
  ev.data.u64 = c->id;
  epoll_ctl(epfd_, EPOLL_CTL_MOD, c->fd, &ev);
  c->events = events;
}

ssize_t HttpServer::Impl::TlsResult(Conn* c, int r) {
  if (r > 0) return r;
  int err = SSL_get_error(c->ssl, r);
  ERR_clear_error();
  if (err == SSL_ERROR_WANT_READ) {
    c->tls_want = EPOLLIN;
    return -1;
  }
  if (err == SSL_ERROR_WANT_WRITE) {
    c->tls_want = EPOLLOUT;
    return -1;
  }
  if (err == SSL_ERROR_ZERO_RETURN) return 0;
  return -2;
}

ssize_t HttpServer::Impl::ReadSome(Conn* c, char* buf, size_t n) {
  if (c->ssl) {
    ERR_clear_error();
    c->tls_want = 0;
    return TlsResult(c, SSL_read(c->ssl, buf, static_cast<int>(n)));
  }
  for (;;) {
    ssize_t r = recv(c->fd, buf, n, 0);
    if (r >= 0) return r;
    if (errno == EINTR) continue;
    return errno == EAGAIN || errno == EWOULDBLOCK ? -1 : -2;
  }
}

ssize_t HttpServer::Impl::WriteSome(Conn* c, const char* buf, size_t n) {
  if (c->ssl) {
    ERR_clear_error();
    c->tls_want = 0;
    ssize_t r = TlsResult(c, SSL_write(c->ssl, buf, static_cast<int>(std::min<size_t>(n, 1 << 20))));
    return r == 0 ? -2 : r;
  }
  for (;;) {
    ssize_t r = send(c->fd, buf, n, MSG_NOSIGNAL);
    if (r >= 0) return r;
    if (errno == EINTR) continue;
    if (errno == EAGAIN || errno == EWOULDBLOCK) return -1;
    return -2;
  }
}

void HttpServer::Impl::Handshake(Conn* c) {
  ERR_clear_error();
  c->tls_want = 0;
  ssize_t r = TlsResult(c, SSL_accept(c->ssl));
  if (r > 0) {
    c->state = State::kHead;
    SetInterest(c, EPOLLIN);
    Read(c);
  } else if (r == -1) {
    SetInterest(c, c->tls_want);
  } else {
    Close(c);
  }
}

void HttpServer::Impl::Read(Conn* c) {
  char buf[8192];
  for (;;) {
    if (TryHead(c)) return;
    if (c->in.size() > opt_.max_head_bytes) {
      ++bad_heads_;
      Answer(c, 431, "the request head is longer than " + std::to_string(opt_.max_head_bytes) + " bytes\n");
      return;
    }
    size_t room = std::min(sizeof(buf), opt_.max_head_bytes + 1 - c->in.size());
    ssize_t n = ReadSome(c, buf, room);
    if (n > 0) {
      // On a kept-alive connection the next head's deadline starts with its first byte.
      if (c->in.empty() && c->requests > 0) SetDeadline(c, std::min(c->deadline, Clock::now() + Seconds(opt_.head_timeout_s)));
      c->in.append(buf, static_cast<size_t>(n));
      continue;
    }
    if (n == -1) {
      SetInterest(c, c->ssl && c->tls_want ? c->tls_want : EPOLLIN);
      return;
    }
    Close(c);  // the peer closed, or an error
    return;
  }
}

bool HttpServer::Impl::TryHead(Conn* c) {
  // Empty lines before a request line are ignored (RFC 9112, 2.2).
  size_t lead = c->in.find_first_not_of("\r\n");
  if (lead == std::string::npos) lead = c->in.size();
  if (lead > 0) {
    c->in.erase(0, lead);
    c->scan = 0;
  }
  if (c->in.empty()) return false;
  size_t end = FindHeadEnd(c->in, &c->scan);
  if (end == std::string::npos) return false;
  if (end > opt_.max_head_bytes) {
    ++bad_heads_;
    Answer(c, 431, "the request head is longer than " + std::to_string(opt_.max_head_bytes) + " bytes\n");
    return true;
  }
  HttpRequest req;
  int status = ParseHead(std::string_view(c->in).substr(0, end), &req);
  if (status != 0) {
    ++bad_heads_;
    Answer(c, status, status == 505 ? "only HTTP/1.0 and HTTP/1.1 are served\n" : "the request head does not parse\n");
    return true;
  }
  c->in.erase(0, end);  // what follows: a pipelined request, or a body that is not read
  c->scan = 0;
  ++requests_;
  ++c->requests;
  if (req.has_body) ++bodies_refused_;
  std::string connection = req.Header("connection");
  bool keep = req.minor_version >= 1 ? !HasToken(connection, "close") : HasToken(connection, "keep-alive");
  c->close_after = !keep || req.has_body;
  c->state = State::kWorker;
  SetInterest(c, 0);
  {
    std::lock_guard<std::mutex> lock(mu_);
    jobs_.push_back({c->id, std::move(req), c->close_after});
  }
  cv_.notify_one();
  return true;
}

void HttpServer::Impl::Answer(Conn* c, int status, std::string text) {
  HttpResponse res{.status = status, .body = std::move(text)};
  c->close_after = true;
  StartWrite(c, Serialize(nullptr, res, true, opt_.keep_alive_s));
}

void HttpServer::Impl::StartWrite(Conn* c, std::string bytes) {
  c->out = std::move(bytes);
  c->out_off = 0;
  c->state = State::kWrite;
  SetDeadline(c, Clock::now() + Seconds(opt_.write_timeout_s));
  Write(c);
}

void HttpServer::Impl::Write(Conn* c) {
  while (c->out_off < c->out.size()) {
    ssize_t n = WriteSome(c, c->out.data() + c->out_off, c->out.size() - c->out_off);
    if (n > 0) {
      c->out_off += static_cast<size_t>(n);
    } else if (n == -1) {
      SetInterest(c, c->ssl && c->tls_want ? c->tls_want : EPOLLOUT);
      return;
    } else {
      Close(c);
      return;
    }
  }
  std::string().swap(c->out);
  c->out_off = 0;
  if (c->close_after) {
    StartLinger(c);
    return;
  }
  Clock::time_point now = Clock::now();
  c->state = State::kHead;
  c->since = now;
  SetDeadline(c, now + Seconds(c->in.empty() ? opt_.keep_alive_s : opt_.head_timeout_s));
  SetInterest(c, EPOLLIN);
  Read(c);  // a pipelined request, or bytes TLS has already taken in
}

void HttpServer::Impl::StartLinger(Conn* c) {
  if (c->ssl) {
    ERR_clear_error();
    SSL_shutdown(c->ssl);  // close_notify, when the socket takes it now
    ERR_clear_error();
  }
  shutdown(c->fd, SHUT_WR);
  std::string().swap(c->in);
  c->state = State::kLinger;
  c->lingered = 0;
  c->since = Clock::now();
  SetDeadline(c, c->since + Seconds(opt_.linger_s));
  SetInterest(c, EPOLLIN);
  Linger(c);
}

void HttpServer::Impl::Linger(Conn* c) {
  char buf[16384];
  for (;;) {
    ssize_t n = recv(c->fd, buf, sizeof(buf), 0);
    if (n > 0) {
      c->lingered += static_cast<size_t>(n);
      if (c->lingered >= opt_.linger_bytes) break;
      continue;
    }
    if (n < 0 && errno == EINTR) continue;
    if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) return;
    break;
  }
  Close(c);
}

void HttpServer::Impl::Close(Conn* c) {
  if (!c->dead) epoll_ctl(epfd_, EPOLL_CTL_DEL, c->fd, nullptr);
  if (c->ssl) SSL_free(c->ssl);
  close(c->fd);
  conns_.erase(c->id);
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

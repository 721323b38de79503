// The HTTP side (--metrics-listen) against hostile clients, on a real srdh-server on
// loopback: request bodies are never read (a huge Content-Length or an endless chunked body
// leaves the server's memory as it was), the token is checked before anything else, and
// silent, idle and trickling clients do not keep a token-bearing GET /metrics waiting, over
// HTTP and HTTPS. Also the plain behaviour: keep-alive, pipelining, HEAD, gzip, the answers
// to heads that do not parse.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <openssl/err.h>
#include <openssl/ssl.h>
#include <poll.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <unistd.h>
#include <zlib.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstring>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::Sh;
using srdh::testing::TempDir;
using Clock = std::chrono::steady_clock;

constexpr const char* kToken = "query-token-0123456789";

double Since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

/// The resident set of a process, in KiB.
long RssKiB(pid_t pid) {
  std::string status = srdh::testing::ReadText("/proc/" + std::to_string(pid) + "/status");
  size_t at = status.find("VmRSS:");
  return at == std::string::npos ? -1 : std::atol(status.c_str() + at + 6);
}

SSL_CTX* ClientTls() {
  static SSL_CTX* ctx = [] {
    // SSL_write writes with write(2): a server that closed the connection would raise SIGPIPE.
    signal(SIGPIPE, SIG_IGN);
    SSL_CTX* c = SSL_CTX_new(TLS_client_method());
    SSL_CTX_set_verify(c, SSL_VERIFY_NONE, nullptr);  // the test's own self-signed certificate
    return c;
  }();
  return ctx;
}

/// One client connection, non-blocking, plain or TLS.
class Conn {
 public:
  ~Conn() {
    if (ssl_) SSL_free(ssl_);
    if (fd_ >= 0) close(fd_);
  }
  /// Connects to 127.0.0.1:port; with `tls`, also does the handshake unless `handshake` is false.
  static std::unique_ptr<Conn> Dial(int port, bool tls, bool handshake = true, double timeout_s = 5) {
    auto c = std::make_unique<Conn>();
    c->fd_ = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_in addr{};
    addr.sin_family = AF_INET;
    addr.sin_port = htons(port);
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (c->fd_ < 0 || connect(c->fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) return nullptr;
    int one = 1;
    setsockopt(c->fd_, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
    fcntl(c->fd_, F_SETFL, fcntl(c->fd_, F_GETFL) | O_NONBLOCK);
    if (tls) {
      c->ssl_ = SSL_new(ClientTls());
      SSL_set_fd(c->ssl_, c->fd_);
      SSL_set_connect_state(c->ssl_);
      if (handshake) {
        auto deadline = Clock::now() + std::chrono::duration<double>(timeout_s);
        for (;;) {
          ERR_clear_error();
          int r = SSL_do_handshake(c->ssl_);
          if (r == 1) break;
          int e = SSL_get_error(c->ssl_, r);
          if ((e != SSL_ERROR_WANT_READ && e != SSL_ERROR_WANT_WRITE) || Clock::now() > deadline) return nullptr;
          c->Wait(e == SSL_ERROR_WANT_READ ? POLLIN : POLLOUT, 50);
        }
      }
    }
    return c;
  }
  int fd() const { return fd_; }
  /// Bytes read past the last reply (the start of the next one, when requests are pipelined).
  std::string pending;
  /// >0 bytes, 0 closed, -1 would block, -2 error.
  ssize_t Read(char* buf, size_t n) {
    if (ssl_) {
      ERR_clear_error();
      int r = SSL_read(ssl_, buf, static_cast<int>(n));
      if (r > 0) return r;
      int e = SSL_get_error(ssl_, r);
      if (e == SSL_ERROR_WANT_READ || e == SSL_ERROR_WANT_WRITE) return -1;
      return e == SSL_ERROR_ZERO_RETURN ? 0 : -2;
    }
    ssize_t r = recv(fd_, buf, n, 0);
    if (r >= 0) return r;
    return errno == EAGAIN ? -1 : -2;
  }
  ssize_t Write(const char* buf, size_t n) {
    if (ssl_) {
      ERR_clear_error();
      int r = SSL_write(ssl_, buf, static_cast<int>(n));
      if (r > 0) return r;
      int e = SSL_get_error(ssl_, r);
      return e == SSL_ERROR_WANT_READ || e == SSL_ERROR_WANT_WRITE ? -1 : -2;
    }
    ssize_t r = send(fd_, buf, n, MSG_NOSIGNAL);
    if (r >= 0) return r;
    return errno == EAGAIN ? -1 : -2;
  }
  void Wait(short events, int ms) {
    pollfd p{fd_, events, 0};
    poll(&p, 1, ms);
  }
  bool SendAll(std::string_view s, double timeout_s = 5) {
    auto deadline = Clock::now() + std::chrono::duration<double>(timeout_s);
    while (!s.empty()) {
      ssize_t n = Write(s.data(), s.size());
      if (n > 0) {
        s.remove_prefix(static_cast<size_t>(n));
      } else if (n == -1 && Clock::now() < deadline) {
        Wait(POLLOUT | POLLIN, 50);
      } else {
        return false;
      }
    }
    return true;
  }
  /// Whether the server has closed the connection, waiting up to `timeout_s`.
  bool ClosedWithin(double timeout_s) {
    auto deadline = Clock::now() + std::chrono::duration<double>(timeout_s);
    char buf[4096];
    for (;;) {
      ssize_t n = Read(buf, sizeof(buf));
      if (n == 0 || n == -2) return true;
      if (n == -1) {
        if (Clock::now() >= deadline) return false;
        Wait(POLLIN, 20);
      }
    }
  }

 private:
  int fd_ = -1;
  SSL* ssl_ = nullptr;
};

struct Reply {
  int status = -1;
  std::string head, body;
  bool closed = false;  ///< the server closed the connection (after or instead of a reply)
  double seconds = 0;
};

std::string HeaderOf(const Reply& r, const std::string& name) {
  std::string lower_head = r.head;
  std::transform(lower_head.begin(), lower_head.end(), lower_head.begin(), ::tolower);
  size_t at = lower_head.find("\r\n" + name + ":");
  if (at == std::string::npos) return "";
  size_t start = at + 3 + name.size(), end = r.head.find("\r\n", start);
  std::string v = r.head.substr(start, end - start);
  return v.substr(v.find_first_not_of(' '));
}

/// Reads one response (its head, then Content-Length bytes of body).
Reply ReadReply(Conn& c, double timeout_s = 10, bool head_request = false) {
  Reply r;
  auto start = Clock::now();
  auto deadline = start + std::chrono::duration<double>(timeout_s);
  std::string buf = std::move(c.pending);
  c.pending.clear();
  size_t need = std::string::npos;
  char chunk[16384];
  for (;;) {
    if (need == std::string::npos) {
      size_t end = buf.find("\r\n\r\n");
      if (end != std::string::npos) {
        r.head = buf.substr(0, end + 2);
        buf.erase(0, end + 4);
        if (r.head.size() > 12) r.status = std::atoi(r.head.c_str() + 9);
        std::string cl = HeaderOf(r, "content-length");
        need = head_request ? 0 : cl.empty() ? std::string::npos - 1 : std::stoul(cl);
      }
    }
    if (need != std::string::npos && buf.size() >= need) {
      r.body = buf.substr(0, need);
      c.pending = buf.substr(need);
      break;
    }
    ssize_t n = c.Read(chunk, sizeof(chunk));
    if (n > 0) {
      buf.append(chunk, static_cast<size_t>(n));
    } else if (n == -1 && Clock::now() < deadline) {
      c.Wait(POLLIN, 20);
    } else {
      r.closed = n != -1;
      if (need != std::string::npos) r.body = buf;
      break;
    }
  }
  r.seconds = Since(start);
  return r;
}

/// A GET on a fresh connection; `seconds` counts from before the connect.
Reply Get(int port, const std::string& path, const std::string& token = kToken, bool tls = false, double timeout_s = 90) {
  auto start = Clock::now();
  std::unique_ptr<Conn> c = Conn::Dial(port, tls, true, timeout_s);
  if (!c) return {};
  std::string req = "GET " + path + " HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n";
  if (!token.empty()) req += "Authorization: Bearer " + token + "\r\n";
  req += "\r\n";
  if (!c->SendAll(req)) return {};
  Reply r = ReadReply(*c, timeout_s);
  r.seconds = Since(start);
  return r;
}

/// A self-signed certificate for 127.0.0.1 and localhost.
void MakeCertificate(const TempDir& dir) {
  auto r = Sh("cd " + dir.path().string() +
               " && openssl req -x509 -newkey rsa:2048 -nodes -keyout key.pem -out cert.pem -days 2 -subj /CN=localhost "
               "-addext subjectAltName=IP:127.0.0.1,DNS:localhost");
  ASSERT_EQ(r.code, 0) << r.all();
}

/// A server with the HTTP side on an ephemeral port: with tokens, and with TLS when asked.
struct HttpSide {
  HttpSide(const TempDir& dir, bool tokens, bool tls) {
    std::vector<std::string> flags = {"--metrics-listen", "127.0.0.1:0", "--http-port-file", dir / "http-port"};
    if (tokens) {
      srdh::testing::WriteText(dir / "tokens", std::string(kToken) + " query\n");
      flags.insert(flags.end(), {"--auth-tokens", dir / "tokens"});
    }
    if (tls) {
      MakeCertificate(dir);
      flags.insert(flags.end(), {"--tls-cert", dir / "cert.pem", "--tls-key", dir / "key.pem"});
    }
    server = std::make_unique<ServerProcess>(dir / "data", flags);
    port = std::stoi(srdh::testing::ReadText(dir / "http-port"));
  }
  std::unique_ptr<ServerProcess> server;
  int port = 0;
};

/// What a client that sends a head announcing a body, then body bytes as fast as the server
/// takes them (up to `max_bytes`), sees.
struct Flood {
  int status = -1;
  bool closed = false;
  size_t sent = 0;
  double seconds = 0;
};

Flood SendBody(int port, bool tls, const std::string& head, size_t max_bytes, double timeout_s = 10) {
  Flood f;
  auto start = Clock::now();
  std::unique_ptr<Conn> c = Conn::Dial(port, tls);
  if (!c || !c->SendAll(head)) return f;
  std::string chunk(64 << 10, 'x');
  std::string got;
  auto deadline = start + std::chrono::duration<double>(timeout_s);
  char buf[16384];
  bool can_send = true;
  while (Clock::now() < deadline) {
    for (;;) {
      ssize_t n = c->Read(buf, sizeof(buf));
      if (n > 0) {
        got.append(buf, static_cast<size_t>(n));
        continue;
      }
      if (n != -1) f.closed = true;
      break;
    }
    if (f.closed) break;
    if (can_send && f.sent < max_bytes) {
      ssize_t n = c->Write(chunk.data(), std::min(chunk.size(), max_bytes - f.sent));
      if (n > 0) {
        f.sent += static_cast<size_t>(n);
        continue;
      }
      if (n == -2) can_send = false;  // reset: what was sent before it is still read below
    }
    c->Wait(POLLIN | (can_send && f.sent < max_bytes ? POLLOUT : 0), 20);
  }
  if (got.size() > 12 && got.compare(0, 5, "HTTP/") == 0) f.status = std::atoi(got.c_str() + 9);
  f.seconds = Since(start);
  return f;
}

struct BodyCase {
  std::string method, path;
  bool chunked;
  bool token;
};

std::string BodyHead(const BodyCase& b) {
  std::string h = b.method + " " + b.path + " HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n";
  h += b.chunked ? "Transfer-Encoding: chunked\r\n" : "Content-Length: 8589934592\r\n";
  if (b.token) h += std::string("Authorization: Bearer ") + kToken + "\r\n";
  return h + "\r\n";
}

/// The status each body case is answered: the token first, then the path, then the method,
/// then the body.
int Expected(const BodyCase& b, bool tokens) {
  if (tokens && !b.token) return 401;
  bool known = b.path == "/metrics" || b.path == "/" || b.path == "/api/stats";
  if (!known) return 404;
  if (b.method != "GET") return 405;
  return 413;
}

void CheckBodiesAreNotRead(bool tokens, bool tls) {
  TempDir dir;
  HttpSide s(dir, tokens, tls);
  ASSERT_EQ(Get(s.port, "/metrics", kToken, tls).status, 200) << s.server->Log();
  long rss0 = RssKiB(s.server->pid());
  std::vector<BodyCase> cases = {
      {"POST", "/metrics", false, false}, {"POST", "/metrics", false, true},  {"POST", "/", true, false},
      {"POST", "/", true, true},          {"POST", "/api/stats", true, false}, {"POST", "/api/stats", true, true},
      {"POST", "/nowhere", true, false},  {"POST", "/nowhere", true, true},   {"PUT", "/metrics", false, true},
      {"GET", "/metrics", false, true},   {"GET", "/metrics", true, true},    {"GET", "/api/stats", false, false},
  };
  for (const BodyCase& b : cases) {
    SCOPED_TRACE(BodyHead(b));
    Flood f = SendBody(s.port, tls, BodyHead(b), size_t(256) << 20);
    EXPECT_EQ(f.status, Expected(b, tokens));
    EXPECT_TRUE(f.closed) << "the server should close a connection whose body it did not read";
    EXPECT_LT(f.seconds, 5);
    // Kernel buffers take some megabytes; a server that read the body would have taken all.
    EXPECT_LT(f.sent, size_t(64) << 20);
    std::printf("%s %s %s%s: %d, closed after %.3f s and %.1f MiB sent\n", b.method.c_str(), b.path.c_str(),
                b.chunked ? "chunked" : "Content-Length 8 GiB", b.token ? " with a token" : "", f.status, f.seconds,
                f.sent / 1048576.0);
  }
  long rss1 = RssKiB(s.server->pid());
  std::printf("server RSS %ld -> %ld KiB\n", rss0, rss1);
  EXPECT_LT(rss1 - rss0, 32 * 1024) << "the server's memory grew by " << (rss1 - rss0) << " KiB";
  EXPECT_EQ(Get(s.port, "/metrics", kToken, tls).status, 200) << "still serving";
}

TEST(HttpTest, RequestBodiesAreNeverRead) { CheckBodiesAreNotRead(false, false); }
TEST(HttpTest, RequestBodiesAreNeverReadWithTokens) { CheckBodiesAreNotRead(true, false); }
TEST(HttpTest, RequestBodiesAreNeverReadOverHttps) { CheckBodiesAreNotRead(true, true); }

TEST(HttpTest, ABodyWithoutATokenIsAnswered401BeforeItIsSent) {
  TempDir dir;
  HttpSide s(dir, true, false);
  // A body of 64 MiB that the client would send whole: the answer comes before it is done, and
  // the connection is closed, so it cannot be finished.
  size_t size = 64 << 20;
  Flood f = SendBody(s.port, false,
                     "POST /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: " + std::to_string(size) + "\r\n\r\n", size);
  EXPECT_EQ(f.status, 401);
  EXPECT_TRUE(f.closed);
  EXPECT_LT(f.sent, size);
  std::printf("POST /metrics with 64 MiB and no token: %d after %.3f s, %.1f MiB sent\n", f.status, f.seconds, f.sent / 1048576.0);
  // Expect: 100-continue gets the final answer, not a 100.
  std::unique_ptr<Conn> c = Conn::Dial(s.port, false);
  ASSERT_TRUE(c->SendAll("POST /api/stats HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\nExpect: 100-continue\r\n\r\n"));
  Reply r = ReadReply(*c, 5);
  EXPECT_EQ(r.status, 401);
  EXPECT_THAT(r.body, HasSubstr("query role"));
  EXPECT_TRUE(c->ClosedWithin(3));
}

/// `n` connections that say nothing.
std::vector<std::unique_ptr<Conn>> Silent(int port, int n, bool tls_handshake = false) {
  std::vector<std::unique_ptr<Conn>> v;
  for (int i = 0; i < n; ++i) {
    std::unique_ptr<Conn> c = Conn::Dial(port, tls_handshake, tls_handshake);
    EXPECT_TRUE(c) << "connection " << i;
    if (c) v.push_back(std::move(c));
  }
  return v;
}

TEST(HttpTest, IdleConnectionsDoNotDelayAScrape) {
  TempDir dir;
  HttpSide s(dir, true, false);
  std::vector<std::unique_ptr<Conn>> idle = Silent(s.port, 200);
  // And 20 kept alive after a request, silent since.
  std::vector<std::unique_ptr<Conn>> kept = Silent(s.port, 20);
  for (auto& c : kept) {
    ASSERT_TRUE(c->SendAll(std::string("GET /api/stats HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer ") + kToken + "\r\n\r\n"));
    EXPECT_EQ(ReadReply(*c, 5).status, 200);
  }
  double worst = 0;
  for (int i = 0; i < 5; ++i) {
    Reply r = Get(s.port, "/metrics");
    EXPECT_EQ(r.status, 200);
    EXPECT_THAT(r.body, HasSubstr("srdh_"));
    worst = std::max(worst, r.seconds);
  }
  std::printf("GET /metrics under 200 idle connections and 20 idle kept-alive ones: %.4f s at worst of 5\n", worst);
  EXPECT_LT(worst, 5);
  // They are closed at the head deadline (3 s after their accept).
  auto t = Clock::now();
  int closed = 0;
  for (auto& c : idle) closed += c->ClosedWithin(8 - Since(t));
  EXPECT_EQ(closed, 200);
  for (auto& c : kept) EXPECT_TRUE(c->ClosedWithin(8 - Since(t))) << "kept alive past the keep-alive time";
  std::printf("all 200 closed by the server %.2f s after the scrapes\n", Since(t));
}

TEST(HttpTest, MoreConnectionsThanTheTableHoldsPushOutTheOldestWaiting) {
  TempDir dir;
  HttpSide s(dir, true, false);
  rlimit rl{};
  getrlimit(RLIMIT_NOFILE, &rl);
  if (rl.rlim_cur < 1000) {
    rl.rlim_cur = std::min<rlim_t>(rl.rlim_max, 1000);
    setrlimit(RLIMIT_NOFILE, &rl);
  }
  if (rl.rlim_cur < 1000) GTEST_SKIP() << "needs 1000 descriptors";
  std::vector<std::unique_ptr<Conn>> idle = Silent(s.port, 700);  // the table holds 512
  Reply r = Get(s.port, "/metrics");
  EXPECT_EQ(r.status, 200);
  EXPECT_LT(r.seconds, 5);
  int closed = 0;
  for (size_t i = 0; i < 100; ++i) closed += idle[i]->ClosedWithin(0.05);
  EXPECT_EQ(closed, 100) << "the first ones opened are the first pushed out";
}

TEST(HttpTest, TricklersAreCutOffAtTheHeadDeadline) {
  TempDir dir;
  HttpSide s(dir, true, false);
  // 4 send one header line a second, 4 one byte every half second; each would take minutes
  // to finish its head.
  std::atomic<int> cut{0};
  std::vector<double> lasted(8, -1);
  std::vector<std::thread> tricklers;
  for (int i = 0; i < 8; ++i) {
    tricklers.emplace_back([&, i] {
      std::unique_ptr<Conn> c = Conn::Dial(s.port, false);
      if (!c) return;
      auto start = Clock::now();
      std::string line = "GET /metrics HTTP/1.1\r\n";
      bool by_line = i < 4;
      for (int k = 0; Since(start) < 20; ++k) {
        std::string piece = by_line ? (k == 0 ? line : "X-Slow-" + std::to_string(k) + ": 1\r\n") : std::string(1, line[k % line.size()]);
        if (!c->SendAll(piece, 1) || c->ClosedWithin(by_line ? 1.0 : 0.5)) {
          lasted[i] = Since(start);
          ++cut;
          return;
        }
      }
    });
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  double worst = 0;
  for (int i = 0; i < 5; ++i) {
    Reply r = Get(s.port, "/metrics");
    EXPECT_EQ(r.status, 200);
    worst = std::max(worst, r.seconds);
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
  }
  std::printf("GET /metrics under 8 tricklers: %.4f s at worst of 5\n", worst);
  EXPECT_LT(worst, 5);
  for (auto& t : tricklers) t.join();
  EXPECT_EQ(cut.load(), 8);
  for (int i = 0; i < 8; ++i) {
    EXPECT_GT(lasted[i], 2.5) << "trickler " << i;
    EXPECT_LT(lasted[i], 5.5) << "trickler " << i;
  }
}

TEST(HttpTest, IdleConnectionsOverHttpsDoNotDelayAScrape) {
  TempDir dir;
  HttpSide s(dir, true, true);
  // Some that never start the handshake, some that finish it and say nothing.
  std::vector<std::unique_ptr<Conn>> raw = Silent(s.port, 16, false);
  std::vector<std::unique_ptr<Conn>> shaken = Silent(s.port, 8, true);
  double worst = 0;
  for (int i = 0; i < 5; ++i) {
    Reply r = Get(s.port, "/metrics", kToken, true);
    EXPECT_EQ(r.status, 200);
    EXPECT_THAT(r.body, HasSubstr("srdh_"));
    worst = std::max(worst, r.seconds);
  }
  std::printf("GET /metrics over HTTPS under 24 idle connections: %.4f s at worst of 5\n", worst);
  EXPECT_LT(worst, 5);
  auto t = Clock::now();
  for (auto& c : raw) EXPECT_TRUE(c->ClosedWithin(8 - Since(t)));
  for (auto& c : shaken) EXPECT_TRUE(c->ClosedWithin(8 - Since(t)));
  // Plain HTTP to the HTTPS port gets no HTTP answer.
  Reply plain = Get(s.port, "/metrics", kToken, false, 5);
  EXPECT_EQ(plain.status, -1);
}

std::string Gunzip(const std::string& in) {
  z_stream z{};
  inflateInit2(&z, 15 + 16);
  std::string out;
  char buf[65536];
  z.next_in = reinterpret_cast<Bytef*>(const_cast<char*>(in.data()));
  z.avail_in = static_cast<uInt>(in.size());
  int rc;
  do {
    z.next_out = reinterpret_cast<Bytef*>(buf);
    z.avail_out = sizeof(buf);
    rc = inflate(&z, Z_NO_FLUSH);
    out.append(buf, sizeof(buf) - z.avail_out);
  } while (rc == Z_OK);
  inflateEnd(&z);
  return rc == Z_STREAM_END ? out : "";
}

TEST(HttpTest, KeepAlivePipeliningHeadGzipAndBadHeads) {
  TempDir dir;
  HttpSide s(dir, true, false);
  std::string auth = std::string("Authorization: Bearer ") + kToken + "\r\n";
  {
    // Two requests on one connection, the second pipelined behind the first.
    std::unique_ptr<Conn> c = Conn::Dial(s.port, false);
    ASSERT_TRUE(c->SendAll("GET /api/stats HTTP/1.1\r\nHost: x\r\n" + auth + "\r\nHEAD /metrics HTTP/1.1\r\nHost: x\r\n" + auth +
                           "\r\nGET /?token=" + kToken + " HTTP/1.1\r\nHost: x\r\n\r\n"));
    Reply a = ReadReply(*c, 5);
    EXPECT_EQ(a.status, 200);
    EXPECT_THAT(a.body, HasSubstr("\"scenes\""));
    EXPECT_EQ(HeaderOf(a, "content-type"), "application/json");
    Reply b = ReadReply(*c, 5, true);
    EXPECT_EQ(b.status, 200);
    EXPECT_NE(HeaderOf(b, "content-length"), "0");
    Reply d = ReadReply(*c, 5);
    EXPECT_EQ(d.status, 200);
    EXPECT_THAT(d.body, HasSubstr("srdh dashboard"));
    EXPECT_EQ(HeaderOf(d, "cache-control"), "no-store");
    // Then silence: the connection is closed after the keep-alive time (5 s).
    EXPECT_FALSE(c->ClosedWithin(3.5));
    EXPECT_TRUE(c->ClosedWithin(3));
  }
  {
    std::unique_ptr<Conn> c = Conn::Dial(s.port, false);
    ASSERT_TRUE(c->SendAll("GET /metrics HTTP/1.1\r\nHost: x\r\nAccept-Encoding: gzip\r\n" + auth + "\r\n"));
    Reply r = ReadReply(*c, 5);
    EXPECT_EQ(r.status, 200);
    EXPECT_EQ(HeaderOf(r, "content-encoding"), "gzip");
    EXPECT_THAT(Gunzip(r.body), HasSubstr("srdh_"));
    // POST without a body: 405, and the connection stays.
    ASSERT_TRUE(c->SendAll("POST /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n" + auth + "\r\n"));
    r = ReadReply(*c, 5);
    EXPECT_EQ(r.status, 405);
    EXPECT_EQ(HeaderOf(r, "allow"), "GET, HEAD");
    ASSERT_TRUE(c->SendAll("GET /nowhere HTTP/1.1\r\nHost: x\r\n" + auth + "\r\n"));
    EXPECT_EQ(ReadReply(*c, 5).status, 404);
    ASSERT_TRUE(c->SendAll("GET /metrics HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer wrong-token-0000000000\r\n\r\n"));
    r = ReadReply(*c, 5);
    EXPECT_EQ(r.status, 401);
    EXPECT_FALSE(r.closed);
  }
  struct Bad {
    std::string head;
    int status;
  };
  for (const Bad& b : std::vector<Bad>{
           {"BLAH\r\n\r\n", 400},
           {"GET /metrics HTTP/2.0\r\n\r\n", 505},
           {"GET /metrics HTTP/1.1\r\n folded: header\r\n\r\n", 400},
           {"GET /metrics HTTP/1.1\r\nContent-Length: 5\r\nContent-Length: 6\r\n\r\n", 400},
           {"GET /metrics HTTP/1.1\r\nContent-Length: -1\r\n\r\n", 400},
           {"GET /metrics HTTP/1.1\r\nX-Big: " + std::string(20000, 'a') + "\r\n\r\n", 431},
           {"GET /" + std::string(20000, 'a') + " HTTP/1.1\r\n\r\n", 431},
       }) {
    SCOPED_TRACE(b.head.substr(0, 60));
    std::unique_ptr<Conn> c = Conn::Dial(s.port, false);
    c->SendAll(b.head);
    Reply r = ReadReply(*c, 5);
    EXPECT_EQ(r.status, b.status);
    EXPECT_TRUE(c->ClosedWithin(3));
  }
  // HTTP/1.0 without keep-alive: answered, then closed.
  std::unique_ptr<Conn> c = Conn::Dial(s.port, false);
  ASSERT_TRUE(c->SendAll("GET /metrics HTTP/1.0\r\n" + auth + "\r\n"));
  Reply r = ReadReply(*c, 5);
  EXPECT_EQ(r.status, 200);
  EXPECT_TRUE(c->ClosedWithin(3));
}

}  // namespace
}  // namespace srdh

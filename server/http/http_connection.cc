// One connection of the HTTP side's loop: the TLS handshake, reading its request head up to
// its deadline, handing the request to a worker, writing the answer, and lingering before a
// close (http/http_server.h says what a client sees).
#include <openssl/err.h>
#include <openssl/ssl.h>
#include <sys/epoll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>

#include "http/http_server_impl.h"
#include "http/http_wire.h"

namespace srdh::service {

using namespace http_loop;
using namespace http_wire;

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


}  // namespace srdh::service

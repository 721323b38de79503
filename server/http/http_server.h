// A small HTTP/1.1 server for the HTTP side (--metrics-listen), made for clients that may be
// hostile. One thread runs an epoll loop that accepts connections, does the TLS handshake,
// reads request heads and writes responses, all without blocking; a few worker threads run
// the handler on complete request heads only. So a slow or silent client costs one entry in
// the connection table, never a worker.
//
// What a client sees:
// - The TLS handshake and the whole request head (request line and headers) must arrive
//   within `head_timeout_s` of the connection's accept; a kept-alive connection may then sit
//   silent for `keep_alive_s`, and once the first byte of its next request arrives, that
//   request's head must be complete within `head_timeout_s`. A connection past its deadline
//   is closed without an answer. The deadline is for the whole head, not for each read, so a
//   client trickling a byte at a time is cut off just the same.
// - A head longer than `max_head_bytes` is answered 431 and the connection closed; a head
//   that does not parse is answered 400 (505 for an HTTP version other than 1.0 and 1.1).
// - Request bodies are never read: no endpoint takes one. A request that announces a body
//   (a Content-Length above 0, or any Transfer-Encoding) is passed to the handler with
//   `has_body` set, gets the handler's answer (an error, since no endpoint takes one), and
//   the connection is closed after it. Bytes that follow the head are dropped unread; after
//   the answer the server reads and discards at most `linger_bytes` for at most `linger_s`
//   (so that the client sees the answer rather than a reset), then closes.
// - At most `max_connections` connections are held. A new one beyond that pushes out one
//   that is being closed (lingering), else the one that has waited longest for its request
//   head (or for its next request); when every held connection has a request in progress or
//   a response being written, the new one is closed.
// - A response must be taken by the client within `write_timeout_s`, or the connection is
//   closed.
// - 200 responses of 1 KiB and more are gzip-compressed for clients that accept gzip.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"

namespace srdh::service {

struct HttpRequest {
  std::string method;   ///< as sent, e.g. "GET"
  std::string path;     ///< the target before '?', not decoded, e.g. "/metrics"
  std::string query;    ///< the target after '?', not decoded
  int minor_version = 1;  ///< HTTP/1.0 or HTTP/1.1
  std::vector<std::pair<std::string, std::string>> headers;  ///< names in lower case
  bool has_body = false;  ///< a body was announced; it is never read
  uint64_t content_length = 0;

  /// The first header of that (lower-case) name, or "".
  std::string Header(std::string_view lower_name) const;
  /// A query parameter, percent-decoded; nullopt when absent.
  std::optional<std::string> Param(std::string_view name) const;
};

struct HttpResponse {
  int status = 200;
  std::string content_type = "text/plain; charset=utf-8";
  std::vector<std::pair<std::string, std::string>> headers;  ///< besides Content-Type/Length
  std::string body;
};

class HttpServer {
 public:
  struct Options {
    double head_timeout_s = 3;   ///< TLS handshake and request head, from accept or first byte
    double keep_alive_s = 5;     ///< silence allowed between requests on one connection
    double write_timeout_s = 10; ///< for the whole response
    double linger_s = 1;         ///< reading and discarding after an answer that closes
    size_t linger_bytes = 1 << 20;
    size_t max_head_bytes = 16 << 10;
    int max_connections = 512;
    int workers = 4;        ///< threads that run the handler
    int listen_backlog = 128;
    std::string cert_file, key_file;  ///< PEM; both empty: plain HTTP
  };
  /// Runs on a worker thread for every request whose head parsed.
  using Handler = std::function<void(const HttpRequest&, HttpResponse&)>;

  /// Listens on host:port (port 0 picks a free one) until destroyed.
  static absl::StatusOr<std::unique_ptr<HttpServer>> Start(const std::string& host, int port, const Options& options,
                                                           Handler handler);
  ~HttpServer();
  int port() const;

  /// What the loop has done so far (for tests and logs).
  struct Counters {
    uint64_t accepted = 0, requests = 0, head_timeouts = 0, evicted = 0, refused = 0, bad_heads = 0, bodies_refused = 0;
  };
  Counters counters() const;

  class Impl;

 private:
  explicit HttpServer(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace srdh::service

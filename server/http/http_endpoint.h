// The HTTP side of the server (--metrics-listen), on HttpServer (http/http_server.h): the
// Prometheus text at /metrics, GetStats as JSON at /api/stats, and the built-in dashboard at /
// (one page whose HTML, script and styles are compiled into the binary; it loads nothing from
// elsewhere). With --auth-tokens, every path asks for a token of the query role (read-only is
// enough): an `Authorization: Bearer TOKEN` header, or `?token=TOKEN` on the page's address,
// which the page then sends as the header. With --tls-cert and --tls-key it speaks HTTPS only,
// with the gRPC side's certificate and key.
//
// Every path takes GET and HEAD, without a request body. A request is answered, in this order:
// 401/403 without a good token (when tokens are on), 404 on an unknown path, 405 on another
// method, 413 when it announces a body; none of these reads the body, and a request that
// announced one has its connection closed after the answer. The limits on slow and silent
// clients are HttpEndpoint::Limits below (HttpServer::Options says what each one does).
#pragma once

#include <functional>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "engine/stats_report.h"
#include "engine/tokens.h"
#include "http/http_server.h"

namespace srdh::service {

/// The limits on the HTTP side's clients (HttpServer::Options without the certificate). The
/// defaults: the TLS handshake and the whole request head within 3 s of the accept (or of the
/// first byte of the next request on a kept-alive connection), 5 s of silence between
/// requests, 10 s to take a response, 16 KiB of head, 512 connections, 4 worker threads.
struct HttpLimits {
  double head_timeout_s = 3;
  double keep_alive_s = 5;
  double write_timeout_s = 10;
  size_t max_head_bytes = 16 << 10;
  int max_connections = 512;
  int workers = 4;
};

class HttpEndpoint {
 public:
  struct Tls {
    std::string cert_file, key_file;  ///< PEM; both empty: plain HTTP
  };
  using Limits = HttpLimits;
  /// Listens on `listen` (HOST:PORT; port 0 picks a free one) until destroyed. /metrics and
  /// /api/stats format `stats`' report, read at each request on a worker thread; `stats` and
  /// `auth` outlive the endpoint.
  static absl::StatusOr<std::unique_ptr<HttpEndpoint>> Start(const std::string& listen, const StatsReporter& stats, const Authorizer& auth,
                                                             const Tls& tls = {}, const Limits& limits = {});
  ~HttpEndpoint();
  int port() const { return server_->port(); }
  const HttpServer& server() const { return *server_; }

 private:
  HttpEndpoint(const StatsReporter& stats, const Authorizer& auth);
  void Serve(const HttpRequest& req, HttpResponse& res) const;
  const StatsReporter& stats_;
  const Authorizer& auth_;
  std::unique_ptr<HttpServer> server_;
};

/// The dashboard page (server/http/dashboard_page.cc).
const std::string& DashboardPage();

}  // namespace srdh::service

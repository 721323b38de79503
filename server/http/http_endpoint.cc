#include "http/http_endpoint.h"

#include <prometheus/text_serializer.h>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "http/metrics.h"
#include "http/stats_json.h"

namespace srdh::service {
namespace {

void Headers(HttpResponse& res) {
  res.headers.push_back({"Cache-Control", "no-store"});
  res.headers.push_back({"X-Content-Type-Options", "nosniff"});
  res.headers.push_back({"Content-Security-Policy",
                         "default-src 'self'; style-src 'self' 'unsafe-inline'; script-src 'self' 'unsafe-inline'; img-src 'self' data:"});
}

/// Whether the request carries a token of the query role: an Authorization header, or a
/// `token` query parameter. Answers 401/403 itself otherwise.
bool Authorized(const HttpRequest& req, HttpResponse& res, const Authorizer& auth, const char* what) {
  if (!auth.enabled()) return true;
  std::string value = req.Header("authorization");
  if (value.empty()) {
    if (std::optional<std::string> token = req.Param("token")) value = "Bearer " + *token;
  }
  absl::Status s = auth.CheckAuthorization(value.empty() ? "(none)" : value, Role::kQuery, what);
  if (s.ok()) return true;
  res.status = s.code() == absl::StatusCode::kPermissionDenied ? 403 : 401;
  res.body = std::string(s.message()) + "\n(give a token of the query role: an 'Authorization: Bearer TOKEN' header, or ?token=TOKEN)\n";
  return false;
}

enum class Page { kNone, kMetrics, kStats, kDashboard };

Page PageOf(const std::string& path) {
  if (path == "/metrics") return Page::kMetrics;
  if (path == "/api/stats") return Page::kStats;
  if (path == "/" || path == "/index.html") return Page::kDashboard;
  return Page::kNone;
}

}  // namespace

HttpEndpoint::HttpEndpoint(const StatsReporter& stats, const Authorizer& auth) : stats_(stats), auth_(auth) {}

void HttpEndpoint::Serve(const HttpRequest& req, HttpResponse& res) const {
  Headers(res);
  Page page = PageOf(req.path);
  const char* what = page == Page::kMetrics ? "/metrics" : page == Page::kStats ? "/api/stats" : page == Page::kDashboard ? "the dashboard" : "the HTTP side";
  // The token first: a client without one learns nothing, and its body (if any) is never read.
  if (!Authorized(req, res, auth_, what)) return;
  if (page == Page::kNone) {
    res.status = 404;
    res.body = "not found: the dashboard is at /, statistics at /api/stats, Prometheus at /metrics\n";
    return;
  }
  if (req.method != "GET" && req.method != "HEAD") {
    res.status = 405;
    res.headers.push_back({"Allow", "GET, HEAD"});
    res.body = absl::StrCat(req.method, " is not served: every path takes GET (or HEAD) only\n");
    return;
  }
  if (req.has_body) {
    res.status = 413;
    res.body = "a GET here takes no request body; it was not read\n";
    return;
  }
  switch (page) {
    case Page::kMetrics:
      res.content_type = "text/plain; version=0.0.4; charset=utf-8";
      res.body = prometheus::TextSerializer().Serialize(MetricFamilies(stats_.Report()));
      return;
    case Page::kStats:
      res.content_type = "application/json";
      res.body = StatsJson(stats_.Report());
      return;
    case Page::kDashboard:
      res.content_type = "text/html; charset=utf-8";
      res.body = DashboardPage();
      return;
    case Page::kNone:
      return;
  }
}

absl::StatusOr<std::unique_ptr<HttpEndpoint>> HttpEndpoint::Start(const std::string& listen, const StatsReporter& stats, const Authorizer& auth,
                                                                  const Tls& tls, const Limits& limits) {
  size_t colon = listen.rfind(':');
  int port = 0;
  if (colon == std::string::npos || !absl::SimpleAtoi(listen.substr(colon + 1), &port) || port < 0 || port > 65535)
    return absl::InvalidArgumentError(absl::StrCat("--metrics-listen '", listen, "': not HOST:PORT"));
  std::string host = listen.substr(0, colon);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  std::unique_ptr<HttpEndpoint> ep(new HttpEndpoint(stats, auth));
  HttpServer::Options o;
  o.head_timeout_s = limits.head_timeout_s;
  o.keep_alive_s = limits.keep_alive_s;
  o.write_timeout_s = limits.write_timeout_s;
  o.max_head_bytes = limits.max_head_bytes;
  o.max_connections = limits.max_connections;
  o.workers = limits.workers;
  o.cert_file = tls.cert_file;
  o.key_file = tls.key_file;
  HttpEndpoint* self = ep.get();
  absl::StatusOr<std::unique_ptr<HttpServer>> server =
      HttpServer::Start(host, port, o, [self](const HttpRequest& req, HttpResponse& res) { self->Serve(req, res); });
  if (!server.ok()) {
    if (server.status().code() == absl::StatusCode::kInvalidArgument)
      return absl::InvalidArgumentError(absl::StrCat("--tls-cert ", tls.cert_file, " / --tls-key ", tls.key_file,
                                                     ": not a certificate and key the HTTPS side can use"));
    return absl::UnavailableError(absl::StrCat("cannot serve HTTP on ", listen, " (in use, or not a local address)"));
  }
  ep->server_ = std::move(*server);
  return ep;
}

// The server goes first: its workers call Serve, which reads the members.
HttpEndpoint::~HttpEndpoint() { server_.reset(); }

}  // namespace srdh::service

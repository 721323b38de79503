#include "service/http_endpoint.h"

#include <google/protobuf/util/json_util.h>
#include <httplib.h>
#include <prometheus/text_serializer.h>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

void Headers(httplib::Response& res) {
  res.set_header("Cache-Control", "no-store");
  res.set_header("X-Content-Type-Options", "nosniff");
  res.set_header("Content-Security-Policy",
                 "default-src 'self'; style-src 'self' 'unsafe-inline'; script-src 'self' 'unsafe-inline'; img-src 'self' data:");
}

/// Whether the request carries a token of the query role: an Authorization header, or a
/// `token` query parameter. Answers 401/403 itself otherwise.
bool Authorized(const httplib::Request& req, httplib::Response& res, const Authorizer& auth, const char* what) {
  if (!auth.enabled()) return true;
  std::string value = req.get_header_value("Authorization");
  if (value.empty() && req.has_param("token")) value = "Bearer " + req.get_param_value("token");
  absl::Status s = auth.CheckAuthorization(value.empty() ? "(none)" : value, Role::kQuery, what);
  if (s.ok()) return true;
  res.status = s.code() == absl::StatusCode::kPermissionDenied ? 403 : 401;
  res.set_content(std::string(s.message()) + "\n(give a token of the query role: an 'Authorization: Bearer TOKEN' header, or ?token=TOKEN)\n",
                  "text/plain; charset=utf-8");
  return false;
}

}  // namespace

HttpEndpoint::HttpEndpoint(const SrdhService& service, std::shared_ptr<StatsCollectable> metrics, const Authorizer& auth)
    : service_(service), metrics_(std::move(metrics)), auth_(auth) {}

absl::StatusOr<std::unique_ptr<HttpEndpoint>> HttpEndpoint::Start(const std::string& listen, const SrdhService& service,
                                                                  std::shared_ptr<StatsCollectable> metrics, const Authorizer& auth,
                                                                  const Tls& tls) {
  size_t colon = listen.rfind(':');
  int port = 0;
  if (colon == std::string::npos || !absl::SimpleAtoi(listen.substr(colon + 1), &port) || port < 0 || port > 65535)
    return absl::InvalidArgumentError(absl::StrCat("--metrics-listen '", listen, "': not HOST:PORT"));
  std::string host = listen.substr(0, colon);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  std::unique_ptr<HttpEndpoint> ep(new HttpEndpoint(service, std::move(metrics), auth));
  if (!tls.cert_file.empty()) {
    ep->server_ = std::make_unique<httplib::SSLServer>(tls.cert_file.c_str(), tls.key_file.c_str());
    if (!ep->server_->is_valid())
      return absl::InvalidArgumentError(absl::StrCat("--tls-cert ", tls.cert_file, " / --tls-key ", tls.key_file,
                                                     ": not a certificate and key the HTTPS side can use"));
  } else {
    ep->server_ = std::make_unique<httplib::Server>();
  }
  httplib::Server& svr = *ep->server_;
  svr.new_task_queue = [] { return new httplib::ThreadPool(4); };
  svr.set_read_timeout(10, 0);
  svr.set_write_timeout(10, 0);
  HttpEndpoint* self = ep.get();
  svr.Get("/metrics", [self](const httplib::Request& req, httplib::Response& res) {
    Headers(res);
    if (!Authorized(req, res, self->auth(), "/metrics")) return;
    res.set_content(prometheus::TextSerializer().Serialize(self->metrics().Collect()), "text/plain; version=0.0.4; charset=utf-8");
  });
  svr.Get("/api/stats", [self](const httplib::Request& req, httplib::Response& res) {
    Headers(res);
    if (!Authorized(req, res, self->auth(), "/api/stats")) return;
    v1::GetStatsResponse r;
    self->service().CollectStats("", &r);
    std::string json;
    google::protobuf::util::JsonPrintOptions o;
    o.always_print_primitive_fields = true;
    o.preserve_proto_field_names = true;
    if (!google::protobuf::util::MessageToJsonString(r, &json, o).ok()) {
      res.status = 500;
      res.set_content("could not encode the statistics\n", "text/plain; charset=utf-8");
      return;
    }
    res.set_content(json, "application/json");
  });
  auto page = [self](const httplib::Request& req, httplib::Response& res) {
    Headers(res);
    if (!Authorized(req, res, self->auth(), "the dashboard")) return;
    res.set_content(DashboardPage(), "text/html; charset=utf-8");
  };
  svr.Get("/", page);
  svr.Get("/index.html", page);
  svr.set_error_handler([](const httplib::Request&, httplib::Response& res) {
    if (res.status == 404)
      res.set_content("not found: the dashboard is at /, statistics at /api/stats, Prometheus at /metrics\n", "text/plain; charset=utf-8");
  });
  ep->port_ = port == 0 ? svr.bind_to_any_port(host) : (svr.bind_to_port(host, port) ? port : -1);
  if (ep->port_ <= 0) return absl::UnavailableError(absl::StrCat("cannot serve HTTP on ", listen, " (in use, or not a local address)"));
  ep->thread_ = std::thread([self] { self->server_->listen_after_bind(); });
  return ep;
}

HttpEndpoint::~HttpEndpoint() {
  if (server_) server_->stop();
  if (thread_.joinable()) thread_.join();
}

}  // namespace srdh::service

#include "service/http_endpoint.h"

#include <civetweb.h>
#include <google/protobuf/util/json_util.h>
#include <prometheus/text_serializer.h>

#include <cstring>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

void Send(mg_connection* c, int code, const char* type, const std::string& body) {
  mg_printf(c,
            "HTTP/1.1 %d %s\r\nContent-Type: %s\r\nContent-Length: %zu\r\nCache-Control: no-store\r\n"
            "X-Content-Type-Options: nosniff\r\nContent-Security-Policy: default-src 'self'; style-src 'self' 'unsafe-inline'; "
            "script-src 'self' 'unsafe-inline'; img-src 'self' data:\r\nConnection: close\r\n\r\n",
            code, mg_get_response_code_text(c, code), type, body.size());
  mg_write(c, body.data(), body.size());
}

/// The request's token, from its Authorization header or its `token` query parameter.
bool Authorized(mg_connection* c, const HttpEndpoint& ep, const char* what) {
  if (!ep.auth().enabled()) return true;
  std::string value;
  if (const char* h = mg_get_header(c, "Authorization")) {
    value = h;
  } else if (const mg_request_info* ri = mg_get_request_info(c); ri->query_string) {
    char token[512];
    int n = mg_get_var(ri->query_string, std::strlen(ri->query_string), "token", token, sizeof token);
    if (n > 0) value = absl::StrCat("Bearer ", std::string(token, n));
  }
  absl::Status s = ep.auth().CheckAuthorization(value.empty() ? "(none)" : value, Role::kQuery, what);
  if (s.ok()) return true;
  Send(c, s.code() == absl::StatusCode::kPermissionDenied ? 403 : 401, "text/plain; charset=utf-8",
       std::string(s.message()) + "\n(give a token of the query role: an 'Authorization: Bearer TOKEN' header, or ?token=TOKEN)\n");
  return false;
}

int Metrics(mg_connection* c, void* data) {
  auto* ep = static_cast<HttpEndpoint*>(data);
  if (!Authorized(c, *ep, "/metrics")) return 1;
  std::string text = prometheus::TextSerializer().Serialize(ep->metrics().Collect());
  Send(c, 200, "text/plain; version=0.0.4; charset=utf-8", text);
  return 1;
}

int Stats(mg_connection* c, void* data) {
  auto* ep = static_cast<HttpEndpoint*>(data);
  if (!Authorized(c, *ep, "/api/stats")) return 1;
  v1::GetStatsResponse r;
  ep->service().CollectStats("", &r);
  std::string json;
  google::protobuf::util::JsonPrintOptions o;
  o.always_print_primitive_fields = true;
  o.preserve_proto_field_names = true;
  if (!google::protobuf::util::MessageToJsonString(r, &json, o).ok()) {
    Send(c, 500, "text/plain; charset=utf-8", "could not encode the statistics\n");
    return 1;
  }
  Send(c, 200, "application/json", json);
  return 1;
}

int Page(mg_connection* c, void* data) {
  auto* ep = static_cast<HttpEndpoint*>(data);
  const mg_request_info* ri = mg_get_request_info(c);
  if (std::strcmp(ri->local_uri, "/") != 0 && std::strcmp(ri->local_uri, "/index.html") != 0) {
    Send(c, 404, "text/plain; charset=utf-8", "not found: the dashboard is at /, statistics at /api/stats, Prometheus at /metrics\n");
    return 1;
  }
  if (!Authorized(c, *ep, "the dashboard")) return 1;
  Send(c, 200, "text/html; charset=utf-8", DashboardPage());
  return 1;
}

}  // namespace

absl::StatusOr<std::unique_ptr<HttpEndpoint>> HttpEndpoint::Start(const std::string& listen, const SrdhService& service,
                                                                  std::shared_ptr<StatsCollectable> metrics, const Authorizer& auth) {
  std::unique_ptr<HttpEndpoint> ep(new HttpEndpoint(service, std::move(metrics), auth));
  mg_init_library(0);
  const char* options[] = {"listening_ports", listen.c_str(), "num_threads", "4", "request_timeout_ms", "10000", nullptr};
  mg_callbacks callbacks{};
  ep->ctx_ = mg_start(&callbacks, nullptr, options);
  if (!ep->ctx_) return absl::UnavailableError(absl::StrCat("cannot serve HTTP on ", listen, " (in use, or not HOST:PORT)"));
  mg_set_request_handler(ep->ctx_, "/metrics", Metrics, ep.get());
  mg_set_request_handler(ep->ctx_, "/api/stats", Stats, ep.get());
  mg_set_request_handler(ep->ctx_, "/", Page, ep.get());
  mg_server_port ports[4];
  int n = mg_get_server_ports(ep->ctx_, 4, ports);
  if (n > 0) ep->port_ = ports[0].port;
  return ep;
}

HttpEndpoint::~HttpEndpoint() {
  if (ctx_) mg_stop(ctx_);
}

}  // namespace srdh::service

// The HTTP side of the server (--metrics-listen), on cpp-httplib: the Prometheus text at
// /metrics, GetStats as JSON at /api/stats, and the built-in dashboard at / (one page whose
// HTML, script and styles are compiled into the binary; it loads nothing from elsewhere).
// With --auth-tokens, every path asks for a token of the query role (read-only is enough):
// an `Authorization: Bearer TOKEN` header, or `?token=TOKEN` on the page's address, which the
// page then sends as the header. With --tls-cert and --tls-key it speaks HTTPS only, with the
// gRPC side's certificate and key.
#pragma once

#include <memory>
#include <string>
#include <thread>

#include "absl/status/statusor.h"
#include "service/auth.h"
#include "service/metrics.h"
#include "service/srdh_service.h"

namespace httplib {
class Server;
}

namespace srdh::service {

class HttpEndpoint {
 public:
  struct Tls {
    std::string cert_file, key_file;  ///< PEM; both empty: plain HTTP
  };
  /// Listens on `listen` (HOST:PORT; port 0 picks a free one) until destroyed.
  static absl::StatusOr<std::unique_ptr<HttpEndpoint>> Start(const std::string& listen, const SrdhService& service,
                                                             std::shared_ptr<StatsCollectable> metrics, const Authorizer& auth,
                                                             const Tls& tls = {});
  ~HttpEndpoint();
  int port() const { return port_; }

  // What the request handlers (on cpp-httplib's thread pool) read.
  const SrdhService& service() const { return service_; }
  const StatsCollectable& metrics() const { return *metrics_; }
  const Authorizer& auth() const { return auth_; }

 private:
  HttpEndpoint(const SrdhService& service, std::shared_ptr<StatsCollectable> metrics, const Authorizer& auth);
  const SrdhService& service_;
  std::shared_ptr<StatsCollectable> metrics_;
  const Authorizer& auth_;
  std::unique_ptr<httplib::Server> server_;
  std::thread thread_;
  int port_ = 0;
};

/// The dashboard page (server/service/dashboard_page.cc).
const std::string& DashboardPage();

}  // namespace srdh::service

// TLS, mutual TLS and bearer tokens against a real srdh-server on loopback, with
// certificates made in the test by openssl; the stock CLI and grpcurl as outside clients.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>

#include "client/client.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::Sh;
using srdh::testing::TempDir;

constexpr const char* kQueryToken = "query-token-0123456789";
constexpr const char* kWriteToken = "write-token-0123456789";
constexpr const char* kAdminToken = "admin-token-0123456789";

/// A CA, a server certificate for 127.0.0.1 and localhost, and a client certificate.
class Certificates {
 public:
  explicit Certificates(const TempDir& dir) : d_(dir.path().string()) {
    std::string ext = d_ + "/san.ext";
    srdh::testing::WriteText(ext, "subjectAltName=IP:127.0.0.1,DNS:localhost\n");
    std::string cmds =
        "cd " + d_ + " && set -e && "
        "openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days 2 -subj /CN=srdh-test-ca && "
        "openssl req -newkey rsa:2048 -nodes -keyout server.key -out server.csr -subj /CN=localhost && "
        "openssl x509 -req -in server.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out server.pem -days 2 -extfile san.ext && "
        "openssl req -newkey rsa:2048 -nodes -keyout client.key -out client.csr -subj /CN=srdh-test-client && "
        "openssl x509 -req -in client.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out client.pem -days 2";
    auto r = Sh(cmds);
    ok_ = r.code == 0;
    EXPECT_TRUE(ok_) << r.all();
  }
  std::string operator()(const std::string& name) const { return d_ + "/" + name; }

 private:
  std::string d_;
  bool ok_ = false;
};

std::string WriteTokens(const TempDir& dir) {
  std::string path = dir / "tokens";
  srdh::testing::WriteText(path, std::string("# token role\n") + kQueryToken + " query\n" + kWriteToken + " write\n" +
                                     kAdminToken + " admin  # may delete\n");
  return path;
}

std::unique_ptr<client::Client> Connect(const std::string& address, client::ConnectOptions o) {
  auto c = client::Client::Connect(address, o);
  EXPECT_TRUE(c.ok()) << c.status();
  return std::move(*c);
}

TEST(AuthTest, TokensAndRoles) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auth-tokens", WriteTokens(dir)});
  std::string room = srdh::testing::BundledScenes() + "/room";
  auto none = Connect(server.Address(), {});
  auto wrong = Connect(server.Address(), {.token = "not-a-token-at-all-xx"});
  auto query = Connect(server.Address(), {.token = kQueryToken});
  auto write = Connect(server.Address(), {.token = kWriteToken});
  auto admin = Connect(server.Address(), {.token = kAdminToken});

  auto s = none->ListScenes();
  EXPECT_EQ(s.status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_THAT(std::string(s.status().message()), HasSubstr("Bearer"));
  EXPECT_EQ(wrong->ListScenes().status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_TRUE(query->ListScenes().ok());

  auto up = query->Upload(room);
  EXPECT_EQ(up.status().code(), absl::StatusCode::kPermissionDenied);
  EXPECT_THAT(std::string(up.status().message()), HasSubstr("needs the write role"));
  up = write->Upload(room);
  ASSERT_TRUE(up.ok()) << up.status();
  std::string id = up->scene_id();
  float ray[8] = {0, 1, 0, 0, 0, 1, 0, INFINITY};
  EXPECT_TRUE(query->Occluded(id, std::string(reinterpret_cast<char*>(ray), 32)).ok());
  EXPECT_EQ(query->DeleteScene(id).code(), absl::StatusCode::kPermissionDenied);
  EXPECT_EQ(write->DeleteScene(id).code(), absl::StatusCode::kPermissionDenied);
  EXPECT_EQ(none->DeleteScene(id).code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(query->ListScenes()->size(), 1u);  // nothing was deleted
  EXPECT_TRUE(admin->DeleteScene(id).ok());

  // Health stays open.
  auto channel = grpc::CreateChannel(server.Address(), grpc::InsecureChannelCredentials());
  auto health = grpc::health::v1::Health::NewStub(channel);
  grpc::ClientContext ctx;
  grpc::health::v1::HealthCheckRequest hreq;
  grpc::health::v1::HealthCheckResponse hresp;
  EXPECT_TRUE(health->Check(&ctx, hreq, &hresp).ok());
  EXPECT_EQ(hresp.status(), grpc::health::v1::HealthCheckResponse::SERVING);
}

TEST(AuthTest, TlsAndMutualTls) {
  TempDir dir;
  Certificates certs(dir);
  ServerProcess tls(dir / "data", {"--tls-cert", certs("server.pem"), "--tls-key", certs("server.key"), "--auth-tokens", WriteTokens(dir)});
  // Plaintext to a TLS port fails; TLS with the CA and a token works.
  EXPECT_EQ(Connect(tls.Address(), {.token = kQueryToken})->ListScenes().status().code(), absl::StatusCode::kUnavailable);
  EXPECT_TRUE(Connect(tls.Address(), {.tls_ca_file = certs("ca.pem"), .token = kQueryToken})->ListScenes().ok());
  // A CA that did not sign the server's certificate is refused.
  EXPECT_EQ(Connect(tls.Address(), {.tls_ca_file = certs("client.pem"), .token = kQueryToken})->ListScenes().status().code(),
            absl::StatusCode::kUnavailable);

  // The stock CLI: --tls-ca and $SRDH_TOKEN.
  std::string cli = std::getenv("SRDH_CLI");
  srdh::testing::CommandResult r;
  std::string base = cli + " --server " + tls.Address() + " --tls-ca " + certs("ca.pem");
  r = Sh("SRDH_TOKEN=" + std::string(kWriteToken) + " " + base + " upload " + srdh::testing::BundledScenes() + "/room");
  EXPECT_EQ(r.code, 0) << r.all();
  r = Sh(base + " scenes");
  EXPECT_NE(r.code, 0);
  EXPECT_THAT(r.all(), HasSubstr("UNAUTHENTICATED"));
  r = Sh(base + " --token " + kQueryToken + " scenes");
  EXPECT_EQ(r.code, 0) << r.all();
  EXPECT_EQ(r.all().size(), 65u) << r.all();  // one scene id and a newline

  // grpcurl with TLS and a token, when the outside tools are installed.
  std::string grpcurl = std::string(std::getenv("SRDH_TOOLS_DIR")) + "/grpcurl";
  if (fs::exists(grpcurl)) {
    std::string g = grpcurl + " -cacert " + certs("ca.pem") + " ";
    r = Sh(g + "-H 'authorization: Bearer " + kQueryToken + "' " + tls.Address() + " srdh.v1.Srdh/ListScenes");
    EXPECT_EQ(r.code, 0) << r.all();
    EXPECT_THAT(r.all(), HasSubstr("scene_id"));
    r = Sh(g + tls.Address() + " srdh.v1.Srdh/ListScenes");
    EXPECT_NE(r.code, 0);
    EXPECT_THAT(r.all(), HasSubstr("Unauthenticated"));
  } else {
    ADD_FAILURE() << grpcurl << " missing (deploy/install-go-tools.sh installs it)";
  }

  // Mutual TLS: a client without a certificate is turned away at the handshake.
  TempDir dir2;
  ServerProcess mtls(dir2 / "data", {"--tls-cert", certs("server.pem"), "--tls-key", certs("server.key"), "--tls-client-ca", certs("ca.pem")});
  EXPECT_EQ(Connect(mtls.Address(), {.tls_ca_file = certs("ca.pem")})->ListScenes().status().code(), absl::StatusCode::kUnavailable);
  EXPECT_TRUE(Connect(mtls.Address(), {.tls_ca_file = certs("ca.pem"), .tls_cert_file = certs("client.pem"), .tls_key_file = certs("client.key")})
                  ->ListScenes()
                  .ok());
}

TEST(AuthTest, NonLoopbackListenNeedsTlsAndTokensOrInsecureListen) {
  TempDir dir;
  std::string server = std::getenv("SRDH_SERVER_BIN");
  srdh::testing::CommandResult r;
  r = Sh(server + " --listen 0.0.0.0:0 --data-dir " + (dir / "data"));
  EXPECT_EQ(r.code, 2);
  EXPECT_THAT(r.all(), HasSubstr("refusing to listen on 0.0.0.0:0 without TLS and tokens"));
  EXPECT_THAT(r.all(), HasSubstr("--insecure-listen"));
  r = Sh(server + " --listen [::]:0 --data-dir " + (dir / "data"));
  EXPECT_EQ(r.code, 2);
  // Bad token files are named.
  srdh::testing::WriteText(dir / "tokens", "short admin\n");
  r = Sh(server + " --auth-tokens " + (dir / "tokens") + " --data-dir " + (dir / "data"));
  EXPECT_EQ(r.code, 2);
  EXPECT_THAT(r.all(), HasSubstr("line 1: token shorter than 16 characters"));
  srdh::testing::WriteText(dir / "tokens", "0123456789abcdef0123 root\n");
  r = Sh(server + " --auth-tokens " + (dir / "tokens") + " --data-dir " + (dir / "data"));
  EXPECT_EQ(r.code, 2);
  EXPECT_THAT(r.all(), HasSubstr("role 'root' is not query, write or admin"));
}

}  // namespace
}  // namespace srdh

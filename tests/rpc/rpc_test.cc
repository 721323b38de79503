// The gRPC side in process (no server): the token table and its check, the method-to-role
// table against the proto's own service, the conversion of a request's options, the
// /api/stats JSON against protobuf's printer of the same report as GetStats answers it, and
// what a doorbell's request origin lets a handler do.
#include <google/protobuf/descriptor.h>
#include <google/protobuf/util/json_util.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <set>
#include <string>

#include "engine/tokens.h"
#include "http/stats_json.h"
#include "rpc/auth.h"
#include "rpc/convert.h"
#include "rpc/request_origin.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::service {
namespace {

const std::string kQueryToken = "query-token-0123456789", kWriteToken = "write-token-0123456789", kAdminToken = "admin-token-0123456789";

TokenTable Table() {
  absl::StatusOr<TokenTable> t = TokenTable::Parse("# roles\n" + kQueryToken + " query\n" + kWriteToken + "\tWRITE  # a comment\n\n" +
                                                       kAdminToken + " admin\r\n",
                                                   "tokens");
  EXPECT_TRUE(t.ok()) << t.status();
  return t.ok() ? *t : TokenTable();
}

TEST(TokenTableTest, RolesCommentsAndCase) {
  TokenTable t = Table();
  EXPECT_EQ(t.size(), 3u);
  EXPECT_EQ(t.Lookup(kQueryToken), Role::kQuery);
  EXPECT_EQ(t.Lookup(kWriteToken), Role::kWrite);
  EXPECT_EQ(t.Lookup(kAdminToken), Role::kAdmin);
  EXPECT_EQ(t.Lookup("unknown-token-0123456789"), std::nullopt);
  EXPECT_EQ(t.Lookup(kQueryToken + " "), std::nullopt);
  // Kept as digests: the digest names the token, the token itself is not a key.
  EXPECT_EQ(t.LookupDigest(TokenTable::Digest(kWriteToken)), Role::kWrite);
  EXPECT_EQ(t.LookupDigest(kWriteToken), std::nullopt);
  EXPECT_EQ(TokenTable::Digest("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
}

TEST(TokenTableTest, BadFilesAreRefusedNamingTheLine) {
  auto err = [](const std::string& text) {
    absl::StatusOr<TokenTable> t = TokenTable::Parse(text, "f.txt");
    EXPECT_FALSE(t.ok()) << text;
    return t.ok() ? std::string() : std::string(t.status().message());
  };
  EXPECT_EQ(err(kQueryToken + " query\n" + kWriteToken + " root\n"), "f.txt: line 2: role 'root' is not query, write or admin");
  EXPECT_EQ(err("short query\n"), "f.txt: line 1: token shorter than 16 characters");
  EXPECT_EQ(err(kQueryToken + "\n"), "f.txt: line 1: expected 'TOKEN ROLE', got 1 words");
  EXPECT_EQ(err("\n\n" + kQueryToken + " query extra\n"), "f.txt: line 3: expected 'TOKEN ROLE', got 3 words");
  EXPECT_EQ(err(kQueryToken + " query\n" + kQueryToken + " admin\n"), "f.txt: line 2: token listed twice");
  EXPECT_EQ(err("# nothing\n\n"), "f.txt: no tokens");
}

TEST(TokenTableTest, LoadsAFileAndSaysWhenThereIsNone) {
  std::string path = (std::filesystem::temp_directory_path() / ("srdh_rpc_test_tokens_" + std::to_string(::getpid()))).string();
  std::ofstream(path) << kAdminToken << " admin\n";
  absl::StatusOr<TokenTable> t = TokenTable::Load(path);
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(t->Lookup(kAdminToken), Role::kAdmin);
  std::filesystem::remove(path);
  absl::StatusOr<TokenTable> gone = TokenTable::Load(path);
  EXPECT_EQ(gone.status().code(), absl::StatusCode::kNotFound);
}

TEST(AuthorizerTest, RolesUnknownTokensAndMalformedValues) {
  Authorizer open;
  EXPECT_FALSE(open.enabled());
  EXPECT_TRUE(open.CheckAuthorization("", Role::kAdmin, "x").ok());
  EXPECT_EQ(open.AuthenticateAuthorization("", Role::kAdmin, "x")->role, Role::kAdmin);

  Authorizer auth(Table());
  EXPECT_TRUE(auth.enabled());
  EXPECT_TRUE(auth.CheckAuthorization("Bearer " + kQueryToken, Role::kQuery, "GetStats").ok());
  EXPECT_TRUE(auth.CheckAuthorization("bearer " + kAdminToken, Role::kWrite, "Rebuild").ok());  // the scheme in any case
  absl::Status low = auth.CheckAuthorization("Bearer " + kQueryToken, Role::kWrite, "SubmitRays");
  EXPECT_EQ(low.code(), absl::StatusCode::kPermissionDenied);
  EXPECT_EQ(low.message(), "SubmitRays needs the write role; this token has query");
  absl::Status unknown = auth.CheckAuthorization("Bearer unknown-token-0123456789", Role::kQuery, "Occluded");
  EXPECT_EQ(unknown.code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(unknown.message(), "Occluded: unknown token");
  absl::Status basic = auth.CheckAuthorization("Basic " + kAdminToken, Role::kQuery, "GetScene");
  EXPECT_EQ(basic.code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(basic.message(), "GetScene: the authorization is not 'Bearer TOKEN'");
  absl::StatusOr<Caller> c = auth.AuthenticateAuthorization("Bearer " + kWriteToken, Role::kQuery, "x");
  ASSERT_TRUE(c.ok());
  EXPECT_EQ(c->role, Role::kWrite);
  EXPECT_EQ(c->identity, "token sha256:" + TokenTable::Digest(kWriteToken).substr(0, 12));
}

TEST(MethodRolesTest, EveryRpcOfTheServiceHasItsRole) {
  const google::protobuf::ServiceDescriptor* service =
      google::protobuf::DescriptorPool::generated_pool()->FindServiceByName(v1::Srdh::service_full_name());
  ASSERT_NE(service, nullptr);
  // What docs/security.md promises, method by method.
  const std::map<std::string, Role> expected = {
      {"UploadScene", Role::kWrite},  {"ListScenes", Role::kQuery}, {"GetScene", Role::kQuery},      {"DeleteScene", Role::kAdmin},
      {"Occluded", Role::kQuery},     {"OccludedStream", Role::kQuery}, {"Intersect", Role::kQuery}, {"IntersectStream", Role::kQuery},
      {"SubmitRays", Role::kWrite},   {"Rebuild", Role::kWrite},    {"WatchRebuild", Role::kQuery},  {"GetStats", Role::kQuery},
      {"RegisterRegion", Role::kWrite}, {"WatchTree", Role::kQuery},  {"ReportTraffic", Role::kQuery},
  };
  std::set<std::string> in_proto;
  for (int i = 0; i < service->method_count(); ++i) {
    const google::protobuf::MethodDescriptor* m = service->method(i);
    in_proto.insert(m->name());
    const MethodRole* r = FindMethodRole(m->name());
    ASSERT_NE(r, nullptr) << m->name() << " has no role in MethodRoles()";
    EXPECT_EQ(r->stream, m->client_streaming() || m->server_streaming()) << m->name();
    ASSERT_TRUE(expected.count(m->name())) << m->name() << ": a new rpc; say here which role it needs";
    EXPECT_EQ(r->role, expected.at(m->name())) << m->name();
  }
  EXPECT_EQ(MethodRoles().size(), in_proto.size()) << "the table names a method the service does not have";
  for (const MethodRole& r : MethodRoles()) EXPECT_TRUE(in_proto.count(r.method)) << r.method;
  EXPECT_EQ(FindMethodRole("Health"), nullptr);
}

TEST(AuthTest, PeerHostsAndLoopback) {
  EXPECT_EQ(PeerHost("ipv4:10.0.0.7:51234"), "10.0.0.7");
  EXPECT_EQ(PeerHost("ipv6:[::1]:51234"), "::1");
  EXPECT_EQ(PeerHost("unix:/run/s"), "unix:/run/s");
  EXPECT_EQ(PeerHost(""), "unknown");
  EXPECT_TRUE(IsLoopbackListen("127.0.0.1:50051"));
  EXPECT_TRUE(IsLoopbackListen("[::1]:1"));
  EXPECT_TRUE(IsLoopbackListen("localhost:0"));
  EXPECT_FALSE(IsLoopbackListen("0.0.0.0:50051"));
  EXPECT_FALSE(IsLoopbackListen("[::]:50051"));
}

TEST(ConvertTest, QueryOptionsAndTheFirstUnknownValue) {
  v1::OccludedRequest req;
  req.set_scene_id("s");
  req.set_batch(4);
  QueryOptions o;
  ASSERT_TRUE(ToQueryOptions(req, {Precision::kRobust, AlphaMode::kOpaque, StatsMode::kExact}, &o).ok());
  EXPECT_EQ(o.tree, TreeId::kAuto);
  EXPECT_FALSE(o.layout);
  EXPECT_EQ(o.precision, Precision::kRobust);  // the defaults stand for *_DEFAULT
  EXPECT_EQ(o.alpha, AlphaMode::kOpaque);
  EXPECT_EQ(o.stats, StatsMode::kExact);
  EXPECT_EQ(o.seed, 5u);
  req.set_tree(v1::TREE_SAH);
  req.set_kernel(v1::KERNEL_RIGHT_FIRST);
  req.set_layout(v1::LAYOUT_STREAM);
  req.set_precision(v1::PRECISION_FAST);
  req.set_alpha(v1::ALPHA_EXACT);
  req.set_stats(v1::STATS_OFF);
  o = {};
  ASSERT_TRUE(ToQueryOptions(req, {Precision::kRobust, AlphaMode::kOpaque, StatsMode::kExact}, &o).ok());
  EXPECT_EQ(o.kernel, Kernel::kRightFirst);
  EXPECT_EQ(o.layout, KindLayout::kStream);
  EXPECT_EQ(o.precision, Precision::kFast);
  EXPECT_EQ(o.alpha, AlphaMode::kExact);
  EXPECT_EQ(o.stats, StatsMode::kOff);
  auto message = [&](auto set) {
    v1::OccludedRequest r = req;
    set(r);
    QueryOptions q;
    absl::Status s = ToQueryOptions(r, {}, &q);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    return std::string(s.message());
  };
  EXPECT_EQ(message([](v1::OccludedRequest& r) { r.set_kernel(static_cast<v1::Kernel>(99)); r.set_layout(static_cast<v1::Layout>(98)); }),
            "kernel: unknown value 99");
  EXPECT_EQ(message([](v1::OccludedRequest& r) { r.set_layout(static_cast<v1::Layout>(98)); }), "layout: unknown value 98");
  EXPECT_EQ(message([](v1::OccludedRequest& r) { r.set_precision(static_cast<v1::Precision>(7)); }), "precision: unknown value 7");
  EXPECT_EQ(message([](v1::OccludedRequest& r) { r.set_alpha(static_cast<v1::Alpha>(7)); }), "alpha: unknown value 7");
  EXPECT_EQ(message([](v1::OccludedRequest& r) { r.set_stats(static_cast<v1::StatsMode>(7)); }), "stats: unknown value 7");
  // With TREE_AUTO the kernel is not looked at.
  v1::OccludedRequest a;
  a.set_kernel(static_cast<v1::Kernel>(99));
  QueryOptions q;
  EXPECT_TRUE(ToQueryOptions(a, {}, &q).ok());
}

TEST(ConvertTest, PackedBits) {
  EXPECT_EQ(PackBits({1, 0, 0, 0, 0, 0, 0, 1, 1}), std::string("\x81\x01", 2));
  EXPECT_EQ(PackBits({}), "");
  // Eight at a time and the rest one by one: every bit where its ray is, for any pattern.
  std::vector<uint8_t> answers(1003);
  for (size_t i = 0; i < answers.size(); ++i) answers[i] = (i * 2654435761u >> 7) % 3 == 0;
  const std::string bits = PackBits(answers);
  ASSERT_EQ(bits.size(), 126u);
  for (size_t i = 0; i < answers.size(); ++i) ASSERT_EQ((bits[i / 8] >> (i % 8)) & 1, answers[i]) << i;
  for (size_t i = answers.size(); i < 8 * bits.size(); ++i) ASSERT_EQ((bits[i / 8] >> (i % 8)) & 1, 0) << i;
}

StatsReport SampleReport() {
  StatsReport r;
  SceneReport s;
  s.scene_id = "0123abcd";
  s.name = "room \"quoted\" <b>&\\ \t\n\x01 caf\xc3\xa9";
  TreeReport t;
  t.version = 3, t.tree = "srdh", t.queries = 12, t.rays = 1ull << 40, t.occluded = 7, t.traversal_steps = 123456789012345ull;
  t.occluded_fraction = 0.1, t.steps_per_ray = 1.0 / 3, t.rays_per_second = 1e21, t.busy_seconds = 123.0;
  t.latency = {0.25, 1e-7, 12345.678};
  t.counted_rays = 5, t.wide_nodes = 0, t.wide_counted_rays = 9;
  t.by_batch = {{256, 3, {0.5, 0.75, 2}}, {0, 1, {4, 4, 4}}};
  s.trees = {t, TreeReport{.version = 3, .tree = "embree", .queries = 1}};
  s.rebuilds = {{.job_id = "rb-1", .version = 3, .phase = kPhaseDone, .ray_set_size = 99, .build_ms = 12.5, .predicted_step_reduction = 0.3,
                 .observed_step_reduction = -0.05, .observed_rays = 4096},
                {.job_id = "rb-2", .phase = kPhaseFailed, .error = "too few rays"}};
  s.auto_tree = "srdh", s.auto_reason = "fastest", s.auto_layout = "wide8-stream";
  s.timings = {{"srdh", "wide8", 2.5e7, 16384}, {"embree", "", 1e7, 16384}};
  s.simd = "avx2", s.ray_set_size = 65536, s.rays_since_rebuild = 0, s.version = 3;
  s.attached = {.watchers = 2, .rays_answered = 1ull << 41, .batches = 17, .rays_sampled = 300, .reports = 9, .bundles_sent = 3,
                .bundle_bytes_sent = 123456789};
  s.rebuild = RebuildReport{.job_id = "rb-1", .scene_id = "0123abcd", .phase = kPhaseBuilding, .progress = 0.5, .eta_seconds = -1,
                            .version = 4, .note = "waits for the lease", .replica = "r0"};
  SceneReport empty;  // no trees, no rebuilds, no timings, no job: every list printed empty
  empty.scene_id = "ffff";
  r.scenes = {s, empty};
  return r;
}

TEST(StatsJsonTest, TheDashboardReadsWhatProtobufWouldPrint) {
  StatsReport report = SampleReport();
  v1::GetStatsResponse proto;
  ToProto(report, &proto);
  std::string expected;
  google::protobuf::util::JsonPrintOptions o;
  o.always_print_primitive_fields = true;
  o.preserve_proto_field_names = true;
  ASSERT_TRUE(google::protobuf::util::MessageToJsonString(proto, &expected, o).ok());
  EXPECT_EQ(StatsJson(report), expected);
  EXPECT_EQ(StatsJson({}), "{\"scenes\":[]}");
}

TEST(ConvertTest, StatsReportAsGetStats) {
  v1::GetStatsResponse proto;
  ToProto(SampleReport(), &proto);
  ASSERT_EQ(proto.scenes_size(), 2);
  const v1::SceneStats& s = proto.scenes(0);
  EXPECT_EQ(s.trees_size(), 2);
  EXPECT_EQ(s.trees(0).rays(), 1ull << 40);
  EXPECT_EQ(s.trees(0).by_batch(1).max_rays(), 0u);
  EXPECT_EQ(s.rebuilds(0).phase(), v1::PHASE_DONE);
  EXPECT_EQ(s.rebuilds(1).phase(), v1::PHASE_FAILED);
  EXPECT_EQ(s.rebuild().phase(), v1::PHASE_BUILDING);
  EXPECT_EQ(s.rebuild().replica(), "r0");
  EXPECT_EQ(s.attached().watchers(), 2u);
  EXPECT_EQ(s.attached().rays_answered(), 1ull << 41);
  EXPECT_EQ(s.attached().bundle_bytes_sent(), 123456789u);
  EXPECT_EQ(proto.scenes(1).attached().rays_answered(), 0u);
  EXPECT_FALSE(proto.scenes(1).has_rebuild());
}

TEST(RequestOriginTest, ADoorbellHasNoCallOfItsOwn) {
  RequestOrigin bell = RequestOrigin::Doorbell("r-7");
  EXPECT_EQ(bell.kind(), RequestOrigin::Kind::kDoorbell);
  EXPECT_EQ(bell.region_id(), "r-7");
  EXPECT_FALSE(bell.Gone());
  EXPECT_FALSE(bell.DeadlinePassed());
  EXPECT_FALSE(bell.LoadCancelled());
  EXPECT_TRUE(bell.Cancelled().ok());
  EXPECT_TRUE(bell.Local());
  EXPECT_FALSE(bell.AddTrailingMetadata("k", "v"));
  EXPECT_EQ(bell.LoadStatus(absl::CancelledError("x")).code(), absl::StatusCode::kCancelled);
  EXPECT_EQ(bell.Peer(), "the doorbell of region r-7");

  grpc::ServerContext ctx;  // no deadline, not cancelled
  RequestOrigin call = RequestOrigin::Call(ctx);
  EXPECT_EQ(call.kind(), RequestOrigin::Kind::kCall);
  EXPECT_FALSE(call.Gone());
  EXPECT_FALSE(call.DeadlinePassed());
  ASSERT_TRUE(call.LoadCancelled());
  EXPECT_FALSE(call.LoadCancelled()());
  EXPECT_TRUE(call.AddTrailingMetadata("k", "v"));
}

}  // namespace
}  // namespace srdh::service

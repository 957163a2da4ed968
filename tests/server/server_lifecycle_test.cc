// blurr-server lifecycle and deployment: health transitions (warming, serving, draining), SIGTERM
// drain with requests in flight, bearer-token auth, TLS and mTLS with certificates made here by the
// openssl CLI, a full request queue, evictions (LRU and idle TTL), and flag errors. Each test runs
// its own server process.
#include <signal.h>
#include <unistd.h>

#include <atomic>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/notification.h"
#include "tests/server/server_test_util.h"

namespace blurr::testing {
namespace {

using ::testing::HasSubstr;
using Health = grpc::health::v1::HealthCheckResponse;

std::string TempDir(const std::string& name) {
  const std::string dir = absl::StrCat(::testing::TempDir(), "/blurr_server_test_", name, "_", getpid());
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

void WriteFile(const std::string& path, const std::string& text) { std::ofstream(path) << text; }

std::string ReadFile(const std::string& path) {
  std::ifstream in(path);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

std::unique_ptr<ServerProcess> MustStart(const std::vector<std::string>& args) {
  std::string error;
  auto p = ServerProcess::Start(args, &error);
  EXPECT_NE(p, nullptr) << error;
  return p;
}

bool WaitServing(const std::shared_ptr<grpc::Channel>& channel) {
  for (int i = 0; i < 1200; ++i) {
    if (HealthStatus(channel, "") == Health::SERVING) return true;
    absl::SleepFor(absl::Milliseconds(50));
  }
  return false;
}

ModelShape Shape(v1::PolicyService::Stub* stub, grpc::ClientContext* ctx) {
  v1::GetServerInfoResponse info;
  EXPECT_TRUE(stub->GetServerInfo(ctx, {}, &info).ok());
  return ShapeOf(info);
}

ModelShape Shape(v1::PolicyService::Stub* stub) {
  auto ctx = Context();
  return Shape(stub, ctx.get());
}

grpc::Status StartEpisode(v1::PolicyService::Stub* stub, const std::string& id, const std::string& preset = "",
                          int steps = 3, grpc::ClientContext* ctx = nullptr) {
  v1::StartEpisodeRequest req;
  req.set_episode_id(id);
  req.set_instruction("put the carrot on the plate");
  req.mutable_options()->set_preset(preset);
  req.mutable_options()->set_num_steps(steps);
  v1::StartEpisodeResponse resp;
  std::unique_ptr<grpc::ClientContext> own;
  if (ctx == nullptr) {
    own = Context();
    ctx = own.get();
  }
  return stub->StartEpisode(ctx, req, &resp);
}

// ---- health -----------------------------------------------------------------------------------------

TEST(ServerLifecycleTest, HealthIsNotServingWhileWarmingThenServingThenDraining) {
  auto server = MustStart({"--warmup_acts", "500"});
  ASSERT_NE(server, nullptr);
  auto channel = Connect(server->address());
  auto stub = PolicyStub(channel);
  // Watch from the start: the first status is NOT_SERVING (warming up).
  auto health = grpc::health::v1::Health::NewStub(channel);
  auto watch_ctx = Context(absl::Seconds(90));
  grpc::health::v1::HealthCheckRequest watch_req;
  watch_req.set_service("blurr.v1.PolicyService");
  auto watch = health->Watch(watch_ctx.get(), watch_req);
  Health first;
  ASSERT_TRUE(watch->Read(&first));
  EXPECT_EQ(first.status(), Health::NOT_SERVING);

  EXPECT_EQ(HealthStatus(channel, ""), Health::NOT_SERVING);
  v1::GetServerInfoResponse info;
  auto ctx = Context();
  const grpc::Status loading = stub->GetServerInfo(ctx.get(), {}, &info);
  EXPECT_EQ(loading.error_code(), grpc::StatusCode::UNAVAILABLE);
  EXPECT_THAT(loading.error_message(), HasSubstr("loading and warming up"));
  EXPECT_EQ(StartEpisode(stub.get(), "early").error_code(), grpc::StatusCode::UNAVAILABLE);

  Health next;
  bool serving = false;
  for (int i = 0; i < 10 && !serving && watch->Read(&next); ++i) serving = next.status() == Health::SERVING;
  ASSERT_TRUE(serving);
  EXPECT_EQ(HealthStatus(channel, ""), Health::SERVING);
  EXPECT_EQ(HealthStatus(channel, "blurr.v1.PolicyService"), Health::SERVING);
  ASSERT_TRUE(StartEpisode(stub.get(), "now").ok());

  server->Signal(SIGTERM);
  bool not_serving = false;
  for (int i = 0; i < 10 && !not_serving && watch->Read(&next); ++i) not_serving = next.status() == Health::NOT_SERVING;
  EXPECT_TRUE(not_serving) << "the Watch must see NOT_SERVING when the drain starts";
  EXPECT_EQ(server->WaitExit(absl::Seconds(30)), 0);
}

// ---- SIGTERM drain ----------------------------------------------------------------------------------

TEST(ServerLifecycleTest, SigtermDrainsRequestsInFlightThenExitsZero) {
  auto server = MustStart({"--warmup_acts", "1"});
  ASSERT_NE(server, nullptr);
  auto channel = Connect(server->address());
  ASSERT_TRUE(WaitServing(channel));
  const ModelShape shape = Shape(PolicyStub(channel).get());

  struct Outcome {
    absl::Time sent, done;
    grpc::StatusCode code;
    std::string message;
  };
  constexpr int kRobots = 6;
  std::vector<std::vector<Outcome>> outcomes(kRobots);
  std::atomic<int> started{0};
  std::vector<std::thread> robots;
  for (int r = 0; r < kRobots; ++r) {
    robots.emplace_back([&, r] {
      // Each robot on its own channel, as separate robots would be.
      auto stub = PolicyStub(Connect(server->address()));
      const std::string id = absl::StrCat("drain-", r);
      if (!StartEpisode(stub.get(), id, "baseline", 50).ok()) return;
      started++;
      for (int i = 0; i < 5000; ++i) {
        Outcome o;
        o.sent = absl::Now();
        v1::ActResponse resp;
        auto ctx = Context(absl::Seconds(30));
        const grpc::Status s = stub->Act(ctx.get(), MakeActRequest(id, shape, i), &resp);
        o.done = absl::Now();
        o.code = s.error_code();
        o.message = s.error_message();
        outcomes[r].push_back(o);
        if (!s.ok()) break;
      }
    });
  }
  for (int i = 0; i < 200 && started.load() < kRobots; ++i) absl::SleepFor(absl::Milliseconds(20));
  ASSERT_EQ(started.load(), kRobots);
  absl::SleepFor(absl::Milliseconds(400));
  const absl::Time signalled = absl::Now();
  server->Signal(SIGTERM);
  for (auto& t : robots) t.join();
  EXPECT_EQ(server->WaitExit(absl::Seconds(60)), 0);

  int ok = 0, refused = 0, in_flight_finished = 0;
  for (int r = 0; r < kRobots; ++r) {
    ASSERT_FALSE(outcomes[r].empty());
    EXPECT_NE(outcomes[r].back().code, grpc::StatusCode::OK) << "robot " << r << " never saw the drain";
    for (const Outcome& o : outcomes[r]) {
      // Nothing is lost: every request either ran to completion or was refused as UNAVAILABLE.
      ASSERT_TRUE(o.code == grpc::StatusCode::OK || o.code == grpc::StatusCode::UNAVAILABLE)
          << "robot " << r << ": " << o.code << " " << o.message;
      if (o.code == grpc::StatusCode::OK) ++ok;
      if (o.code == grpc::StatusCode::UNAVAILABLE) ++refused;
      // Sent well before the signal: the server had it, so it must have finished it.
      if (o.sent < signalled - absl::Milliseconds(50)) {
        EXPECT_EQ(o.code, grpc::StatusCode::OK) << "robot " << r << ": a request in flight was lost: " << o.message;
        if (o.done > signalled) ++in_flight_finished;
      }
    }
  }
  std::fprintf(stderr, "drain: %d OK, %d refused, %d in flight at the signal and finished after it\n", ok, refused,
               in_flight_finished);
  EXPECT_EQ(refused, kRobots);
  EXPECT_GE(in_flight_finished, 1) << "no request was in flight at the signal; the test proves nothing";
}

// ---- bearer token -----------------------------------------------------------------------------------

TEST(ServerLifecycleTest, BearerTokenIsRequiredWhenConfigured) {
  const std::string dir = TempDir("auth");
  WriteFile(dir + "/token", "s3cret-Token_42\n");
  auto server = MustStart({"--warmup_acts", "1", "--auth_token_file", dir + "/token"});
  ASSERT_NE(server, nullptr);
  auto channel = Connect(server->address());
  ASSERT_TRUE(WaitServing(channel));  // health needs no token
  auto stub = PolicyStub(channel);

  v1::GetServerInfoResponse info;
  auto none = Context();
  grpc::Status s = stub->GetServerInfo(none.get(), {}, &info);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_THAT(s.error_message(), HasSubstr("authorization: Bearer <token>"));
  auto wrong = Context();
  wrong->AddMetadata("authorization", "Bearer s3cret-Token_41");
  EXPECT_EQ(stub->GetServerInfo(wrong.get(), {}, &info).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  auto bare = Context();
  bare->AddMetadata("authorization", "s3cret-Token_42");
  EXPECT_EQ(stub->GetServerInfo(bare.get(), {}, &info).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(StartEpisode(stub.get(), "nobody").error_code(), grpc::StatusCode::UNAUTHENTICATED);
  {
    auto sctx = Context();
    auto stream = stub->StreamAct(sctx.get());
    stream->WritesDone();
    EXPECT_EQ(stream->Finish().error_code(), grpc::StatusCode::UNAUTHENTICATED);
  }

  auto authed = [] {
    auto ctx = Context();
    ctx->AddMetadata("authorization", "Bearer s3cret-Token_42");
    return ctx;
  };
  auto good = authed();
  const ModelShape shape = Shape(stub.get(), good.get());
  ASSERT_GT(shape.state_dim, 0);
  auto start_ctx = authed();
  ASSERT_TRUE(StartEpisode(stub.get(), "authed", "", 3, start_ctx.get()).ok());
  v1::ActResponse resp;
  auto act_ctx = authed();
  s = stub->Act(act_ctx.get(), MakeActRequest("authed", shape, 1), &resp);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_EQ(resp.actions_size(), shape.horizon * shape.action_dim);
  auto unauth_act = Context();
  EXPECT_EQ(stub->Act(unauth_act.get(), MakeActRequest("authed", shape, 1), &resp).error_code(),
            grpc::StatusCode::UNAUTHENTICATED);
}

// ---- TLS / mTLS -------------------------------------------------------------------------------------

struct Certs {
  std::string dir;
  bool ok = false;
};

// A CA, a server certificate for localhost / 127.0.0.1 and a client certificate, all signed by it.
Certs MakeCerts() {
  Certs c;
  c.dir = TempDir("tls");
  const std::string d = c.dir;
  const std::string quiet = " >/dev/null 2>&1";
  auto key = [&](const std::string& name) {
    return Shell("openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out " + d + "/" + name + ".key" +
                 quiet);
  };
  auto sign = [&](const std::string& name, const std::string& cn, const std::string& ext) {
    WriteFile(d + "/" + name + ".ext", ext);
    return Shell("openssl req -new -key " + d + "/" + name + ".key -subj /CN=" + cn + " -out " + d + "/" + name +
                 ".csr" + quiet) &&
           Shell("openssl x509 -req -in " + d + "/" + name + ".csr -CA " + d + "/ca.pem -CAkey " + d +
                 "/ca.key -CAcreateserial -days 2 -sha256 -extfile " + d + "/" + name + ".ext -out " + d + "/" + name +
                 ".pem" + quiet);
  };
  c.ok = key("ca") &&
         Shell("openssl req -x509 -new -key " + d + "/ca.key -subj /CN=blurr-test-ca -days 2 -sha256 -addext "
               "basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign -out " +
               d + "/ca.pem" + quiet) &&
         key("server") &&
         sign("server", "localhost",
              "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n"
              "subjectAltName=DNS:localhost,IP:127.0.0.1\n") &&
         key("client") &&
         sign("client", "robot-client", "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth\n");
  return c;
}

enum class ClientCert : uint8_t { kNone, kPresent };

std::shared_ptr<grpc::Channel> TlsChannel(const std::string& address, const Certs& c, ClientCert client_cert) {
  grpc::SslCredentialsOptions o;
  o.pem_root_certs = ReadFile(c.dir + "/ca.pem");
  if (client_cert == ClientCert::kPresent) {
    o.pem_private_key = ReadFile(c.dir + "/client.key");
    o.pem_cert_chain = ReadFile(c.dir + "/client.pem");
  }
  grpc::ChannelArguments args;
  args.SetSslTargetNameOverride("localhost");
  return Connect(address, grpc::SslCredentials(o), &args);
}

grpc::Status Info(const std::shared_ptr<grpc::Channel>& channel, v1::GetServerInfoResponse* info) {
  auto stub = PolicyStub(channel);
  auto ctx = Context(absl::Seconds(10));
  return stub->GetServerInfo(ctx.get(), {}, info);
}

TEST(ServerLifecycleTest, TlsAndMutualTlsRoundTrips) {
  if (!Shell("openssl version >/dev/null 2>&1")) GTEST_SKIP() << "no openssl CLI";
  const Certs certs = MakeCerts();
  ASSERT_TRUE(certs.ok) << "openssl failed in " << certs.dir;
  const std::string d = certs.dir;
  {
    auto server = MustStart({"--warmup_acts", "1", "--tls_cert", d + "/server.pem", "--tls_key", d + "/server.key"});
    ASSERT_NE(server, nullptr);
    auto channel = TlsChannel(server->address(), certs, ClientCert::kNone);
    ASSERT_TRUE(WaitServing(channel));
    v1::GetServerInfoResponse info;
    const grpc::Status s = Info(channel, &info);
    ASSERT_TRUE(s.ok()) << s.error_message();
    EXPECT_EQ(info.model().name(), "pi0-tiny");
    // A full Act over TLS.
    auto stub = PolicyStub(channel);
    ASSERT_TRUE(StartEpisode(stub.get(), "tls").ok());
    v1::ActResponse resp;
    auto ctx = Context();
    ASSERT_TRUE(stub->Act(ctx.get(), MakeActRequest("tls", ShapeOf(info), 1), &resp).ok());
    EXPECT_EQ(resp.actions_size(), info.horizon() * info.action_dim());
    // Plaintext is refused.
    EXPECT_FALSE(Info(Connect(server->address()), &info).ok());
  }
  {
    auto server = MustStart({"--warmup_acts", "1", "--tls_cert", d + "/server.pem", "--tls_key", d + "/server.key",
                             "--tls_client_ca", d + "/ca.pem"});
    ASSERT_NE(server, nullptr);
    auto with_cert = TlsChannel(server->address(), certs, ClientCert::kPresent);
    ASSERT_TRUE(WaitServing(with_cert));
    v1::GetServerInfoResponse info;
    const grpc::Status s = Info(with_cert, &info);
    EXPECT_TRUE(s.ok()) << s.error_message();
    EXPECT_FALSE(Info(TlsChannel(server->address(), certs, ClientCert::kNone), &info).ok())
        << "mTLS must refuse a client without a certificate";
  }
}

// ---- queue, evictions -------------------------------------------------------------------------------

TEST(ServerLifecycleTest, FullQueueIsResourceExhaustedAndServingGoesOn) {
  auto server = MustStart({"--warmup_acts", "1", "--max_queue", "2"});
  ASSERT_NE(server, nullptr);
  auto channel = Connect(server->address());
  ASSERT_TRUE(WaitServing(channel));
  auto stub = PolicyStub(channel);
  const ModelShape shape = Shape(stub.get());
  constexpr int kCalls = 24;
  for (int i = 0; i < kCalls; ++i) ASSERT_TRUE(StartEpisode(stub.get(), absl::StrCat("q", i), "baseline", 50).ok());
  struct Call {
    grpc::ClientContext ctx;
    v1::ActRequest req;
    v1::ActResponse resp;
    grpc::Status status;
    absl::Notification done;
  };
  std::vector<std::unique_ptr<Call>> calls;
  for (int i = 0; i < kCalls; ++i) {
    auto c = std::make_unique<Call>();
    c->ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
    c->req = MakeActRequest(absl::StrCat("q", i), shape, i);
    calls.push_back(std::move(c));
  }
  for (auto& c : calls) {
    Call* raw = c.get();
    stub->async()->Act(&raw->ctx, &raw->req, &raw->resp, [raw](grpc::Status s) {
      raw->status = s;
      raw->done.Notify();
    });
  }
  int ok = 0, full = 0;
  for (auto& c : calls) {
    ASSERT_TRUE(c->done.WaitForNotificationWithTimeout(absl::Seconds(30)));
    if (c->status.ok()) {
      ++ok;
    } else {
      EXPECT_EQ(c->status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << c->status.error_message();
      EXPECT_THAT(c->status.error_message(), HasSubstr("queue is full"));
      EXPECT_THAT(c->status.error_message(), HasSubstr("retry with backoff"));
      ++full;
    }
  }
  EXPECT_GE(ok, 1);
  EXPECT_GE(full, 1);
  EXPECT_EQ(ok + full, kCalls);
  v1::ActResponse resp;
  auto ctx = Context();
  EXPECT_TRUE(stub->Act(ctx.get(), MakeActRequest("q0", shape, 99), &resp).ok());
  const std::string metrics = HttpGet(server->metrics_address(), "/metrics");
  EXPECT_EQ(MetricValue(metrics, R"(blurr_requests_total{code="RESOURCE_EXHAUSTED",rpc="Act"})"), double(full));
}

TEST(ServerLifecycleTest, EvictedEpisodesSayWhy) {
  auto server = MustStart({"--warmup_acts", "1", "--max_episodes", "2", "--episode_ttl", "1s"});
  ASSERT_NE(server, nullptr);
  auto channel = Connect(server->address());
  ASSERT_TRUE(WaitServing(channel));
  auto stub = PolicyStub(channel);
  const ModelShape shape = Shape(stub.get());
  auto act = [&](const std::string& id) {
    v1::ActResponse resp;
    auto ctx = Context();
    return stub->Act(ctx.get(), MakeActRequest(id, shape, 1), &resp);
  };
  ASSERT_TRUE(StartEpisode(stub.get(), "a").ok());
  ASSERT_TRUE(StartEpisode(stub.get(), "b").ok());
  ASSERT_TRUE(StartEpisode(stub.get(), "c").ok());  // evicts a, the least recently used
  grpc::Status s = act("a");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(s.error_message(), HasSubstr("episode 'a' was evicted (least recently used"));
  EXPECT_THAT(s.error_message(), HasSubstr("at most 2 episodes"));
  EXPECT_TRUE(act("c").ok());

  absl::SleepFor(absl::Milliseconds(2600));  // idle TTL 1 s, swept every 250 ms
  s = act("c");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(s.error_message(), HasSubstr("episode 'c' was evicted (idle for longer than the episode TTL of 1s"));
  EXPECT_THAT(act("never").error_message(), HasSubstr("unknown episode 'never'"));

  const std::string metrics = HttpGet(server->metrics_address(), "/metrics");
  EXPECT_GE(MetricValue(metrics, R"(blurr_episode_evictions_total{reason="lru"})").value_or(0), 1);
  EXPECT_GE(MetricValue(metrics, R"(blurr_episode_evictions_total{reason="idle_ttl"})").value_or(0), 2);
  EXPECT_EQ(MetricValue(metrics, R"(blurr_episodes_active{device="cpu:0"})"), 0.0);
  EXPECT_EQ(MetricValue(metrics, R"(blurr_episode_cache_bytes{device="cpu:0"})"), 0.0);
  // StartEpisode brings an evicted ID back.
  ASSERT_TRUE(StartEpisode(stub.get(), "c").ok());
  EXPECT_TRUE(act("c").ok());
}

// ---- flags ------------------------------------------------------------------------------------------

TEST(ServerLifecycleTest, BadFlagsExitWithCodeTwoAndStartupFailuresWithOne) {
  const std::vector<std::string> local = {"--listen", "127.0.0.1:0", "--metrics_listen", ""};
  auto with = [&](std::vector<std::string> args) {
    args.insert(args.end(), local.begin(), local.end());
    return args;
  };
  EXPECT_EQ(ServerProcess::RunToExit({"--help"}), 0);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--bogus_flag"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({})), 2);  // no model
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--checkpoint", "/nonexistent"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--preset", "turbo"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--device", "tpu"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--max_queue", "0"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--max_batch", "-1"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--max_batch", "257"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--tls_cert", "/nonexistent.pem"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "pi0-tiny", "--auth_token_file", "/nonexistent"})), 2);
  EXPECT_EQ(ServerProcess::RunToExit(with({"--synthetic", "no-such-model"})), 1);
  // The port of a running server is taken.
  auto server = MustStart({"--warmup_acts", "0"});
  ASSERT_NE(server, nullptr);
  EXPECT_EQ(ServerProcess::RunToExit({"--synthetic", "pi0-tiny", "--listen", server->address(), "--metrics_listen", ""}),
            1);
}

}  // namespace
}  // namespace blurr::testing

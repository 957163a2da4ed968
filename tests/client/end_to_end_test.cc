// End to end: the real blurr-server (--synthetic pi0-tiny) as a child process on a free loopback
// port, the real C++ client and blurr-cli against it: a full episode, BatchAct, StreamAct, bad
// input → the right code, bearer token and TLS, and the CLI's info / run / load.
// Skips, saying why, when blurr-server is not built.
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "client/cpp/policy_client.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "nlohmann/json.hpp"
#include "tests/client/subprocess.h"
#include "tools/image_io.h"

namespace blurr {
namespace {

using ::testing::HasSubstr;
using testing::CommandResult;
using testing::RunCommand;
using testing::ServerProcess;

constexpr char kServerBinary[] = BLURR_SERVER_BINARY;
constexpr char kCliBinary[] = BLURR_CLI_BINARY;

std::vector<std::string> TinyServerArgs() {
  return {"--synthetic", "pi0-tiny", "--seed", "7", "--listen", "127.0.0.1:0", "--metrics_listen", "127.0.0.1:0"};
}

// Waits (bounded) until the server reports SERVING: it listens before the model is loaded.
absl::Status WaitServing(const std::string& address, const PolicyClientOptions& base = {}) {
  PolicyClientOptions o = base;
  o.target = address;
  o.timeout = absl::Seconds(2);
  auto client = PolicyClient::Create(o);
  if (!client.ok()) return client.status();
  const absl::Time deadline = absl::Now() + absl::Seconds(120);
  absl::Status last;
  while (absl::Now() < deadline) {
    auto info = (*client)->GetServerInfo();
    if (info.ok() && info->serving_status() == "SERVING") return absl::OkStatus();
    last = info.ok() ? absl::UnavailableError(info->serving_status()) : info.status();
    absl::SleepFor(absl::Milliseconds(100));
  }
  return absl::DeadlineExceededError(absl::StrCat("server never reported SERVING: ", last.ToString()));
}

class EndToEndTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    if (access(kServerBinary, X_OK) != 0) return;
    auto server = ServerProcess::Start(kServerBinary, TinyServerArgs(), absl::Seconds(60));
    if (!server.ok()) {
      start_error_ = new std::string(server.status().ToString());
      return;
    }
    if (absl::Status s = WaitServing((*server)->address()); !s.ok()) {
      start_error_ = new std::string(s.ToString());
      return;
    }
    server_ = server->release();
  }
  static void TearDownTestSuite() {
    delete server_;
    server_ = nullptr;
    delete start_error_;
    start_error_ = nullptr;
  }

  void SetUp() override {
    if (access(kServerBinary, X_OK) != 0) {
      GTEST_SKIP() << kServerBinary << " is not built (build target blurr-server)";
    }
    ASSERT_NE(server_, nullptr) << (start_error_ ? *start_error_ : "server did not start");
    PolicyClientOptions o;
    o.target = server_->address();
    auto c = PolicyClient::Create(o);
    ASSERT_TRUE(c.ok()) << c.status();
    client_ = *std::move(c);
    auto info = client_->GetServerInfo();
    ASSERT_TRUE(info.ok()) << info.status();
    info_ = *info;
  }

  v1::StartEpisodeResponse Start(const std::string& id, uint64_t seed) {
    v1::StartEpisodeRequest q;
    q.set_episode_id(id);
    q.set_instruction("put the spoon on the towel");
    q.set_noise_seed(seed);
    q.set_has_noise_seed(true);
    auto r = client_->StartEpisode(q);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? *r : v1::StartEpisodeResponse();
  }

  // One 224×224 RGB camera (resized by the server) and a state of the model's size.
  v1::ActRequest Request(const std::string& id, uint64_t image_seed = 3) const {
    v1::ActRequest q;
    q.set_episode_id(id);
    const RgbImage image = MakeSyntheticImage(224, 224, image_seed);
    AddRgbImage(info_.cameras(0), image.width, image.height, image.pixels, q.mutable_observation());
    for (int i = 0; i < info_.state_dim(); ++i) q.mutable_observation()->add_state(0.1f * static_cast<float>(i) - 0.2f);
    return q;
  }

  static ServerProcess* server_;
  static std::string* start_error_;
  std::unique_ptr<PolicyClient> client_;
  v1::GetServerInfoResponse info_;
};

ServerProcess* EndToEndTest::server_ = nullptr;
std::string* EndToEndTest::start_error_ = nullptr;

void ExpectChunk(const v1::ActResponse& r, const v1::GetServerInfoResponse& info) {
  EXPECT_EQ(r.horizon(), info.horizon());
  EXPECT_EQ(r.action_dim(), info.action_dim());
  ASSERT_EQ(r.actions_size(), r.horizon() * r.action_dim());
  double norm = 0;
  for (float v : r.actions()) {
    ASSERT_TRUE(std::isfinite(v));
    norm += v * v;
  }
  EXPECT_GT(norm, 0.0);
  EXPECT_GT(r.timing().engine_s(), 0.0);
  EXPECT_GE(r.timing().total_s(), r.timing().engine_s());
}

double RelativeL2(const v1::ActResponse& a, const v1::ActResponse& b) {
  double num = 0, den = 0;
  for (int i = 0; i < a.actions_size() && i < b.actions_size(); ++i) {
    num += (a.actions(i) - b.actions(i)) * (a.actions(i) - b.actions(i));
    den += b.actions(i) * b.actions(i);
  }
  return a.actions_size() == b.actions_size() && den > 0 ? std::sqrt(num / den) : 1e9;
}

TEST_F(EndToEndTest, FullEpisode) {
  EXPECT_EQ(info_.model().name(), "pi0-tiny");
  EXPECT_EQ(info_.serving_status(), "SERVING");
  const std::string id = NewEpisodeId();
  const v1::StartEpisodeResponse episode = Start(id, 11);
  ASSERT_EQ(episode.episode_id(), id);
  EXPECT_GT(episode.horizon(), 0);
  EXPECT_GE(episode.action_dim(), 1);
  EXPECT_EQ(episode.state_dim(), info_.state_dim());
  EXPECT_FALSE(episode.replaced());
  EXPECT_EQ(episode.device(), "cpu:0");

  std::vector<v1::ActResponse> chunks;
  for (int i = 0; i < 5; ++i) {
    v1::ActRequest q = Request(id);
    q.set_capture_timestamp_ns(1000 + i);
    auto r = client_->Act(q);
    ASSERT_TRUE(r.ok()) << r.status();
    ExpectChunk(*r, info_);
    EXPECT_EQ(r->episode_id(), id);
    EXPECT_EQ(r->first_step_index(), i);
    EXPECT_EQ(r->capture_timestamp_ns(), 1000 + i);
    chunks.push_back(*r);
  }
  // Fresh noise each Act: the same observation gives a different chunk.
  EXPECT_GT(RelativeL2(chunks[0], chunks[1]), 1e-4);

  // The same seed replays the same chunks (a second episode, same observations).
  const std::string replay = NewEpisodeId();
  Start(replay, 11);
  auto again = client_->Act(Request(replay));
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_LT(RelativeL2(*again, chunks[0]), 1e-5);

  auto ended = client_->EndEpisode(id);
  ASSERT_TRUE(ended.ok()) << ended.status();
  EXPECT_EQ(ended->acts(), 5);
  auto after = client_->Act(Request(id));
  EXPECT_EQ(after.status().code(), absl::StatusCode::kNotFound) << after.status();
  EXPECT_EQ(client_->EndEpisode(id).status().code(), absl::StatusCode::kNotFound);
  EXPECT_TRUE(client_->EndEpisode(replay).ok());
}

TEST_F(EndToEndTest, StartEpisodeWithAnExistingIdReplacesIt) {
  const std::string id = NewEpisodeId();
  Start(id, 1);
  ASSERT_TRUE(client_->Act(Request(id)).ok());
  const v1::StartEpisodeResponse second = Start(id, 1);
  EXPECT_TRUE(second.replaced());
  auto r = client_->Act(Request(id));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->first_step_index(), 0);  // a new episode
  EXPECT_TRUE(client_->EndEpisode(id).ok());
}

TEST_F(EndToEndTest, BatchActItemsMatchSingleActsAndFailOnTheirOwn) {
  const std::string a = NewEpisodeId(), b = NewEpisodeId(), single = NewEpisodeId();
  Start(a, 21);
  Start(b, 22);
  Start(single, 21);
  v1::BatchActRequest batch;
  *batch.add_requests() = Request(a, 5);
  *batch.add_requests() = Request(b, 6);
  *batch.add_requests() = Request("ep-never-started", 5);
  v1::ActRequest bad = Request(a, 5);
  bad.mutable_observation()->mutable_images(0)->set_width(223);  // bytes no longer match the size
  *batch.add_requests() = bad;
  auto items = client_->BatchAct(batch);
  ASSERT_TRUE(items.ok()) << items.status();
  ASSERT_EQ(items->size(), 4u);
  ASSERT_TRUE((*items)[0].ok()) << (*items)[0].status();
  ASSERT_TRUE((*items)[1].ok()) << (*items)[1].status();
  ExpectChunk(*(*items)[0], info_);
  ExpectChunk(*(*items)[1], info_);
  EXPECT_EQ((*items)[0]->episode_id(), a);
  EXPECT_EQ((*items)[1]->episode_id(), b);
  EXPECT_EQ((*items)[2].status().code(), absl::StatusCode::kNotFound) << (*items)[2].status();
  EXPECT_EQ((*items)[3].status().code(), absl::StatusCode::kInvalidArgument) << (*items)[3].status();
  EXPECT_FALSE((*items)[3].status().message().empty());

  // Batched or not, the same episode seed and observation give the same chunk.
  auto alone = client_->Act(Request(single, 5));
  ASSERT_TRUE(alone.ok()) << alone.status();
  EXPECT_LT(RelativeL2(*(*items)[0], *alone), 1e-4);
  for (const std::string& id : {a, b, single}) EXPECT_TRUE(client_->EndEpisode(id).ok());
}

TEST_F(EndToEndTest, StreamActAnswersInOrderAndSurvivesBadMessages) {
  const std::string id = NewEpisodeId();
  Start(id, 31);
  auto stream = client_->OpenActStream(id);
  ASSERT_TRUE(stream.ok()) << stream.status();
  int64_t expected_step = 0;
  for (int i = 0; i < 5; ++i) {
    v1::ActRequest q = Request("");
    if (i == 2) q.mutable_observation()->set_state(0, std::nanf(""));  // this one is refused
    q.set_capture_timestamp_ns(500 + i);
    auto r = (*stream)->Act(q);
    if (i == 2) {
      EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
      continue;
    }
    ASSERT_TRUE(r.ok()) << r.status();
    ExpectChunk(*r, info_);
    EXPECT_EQ(r->first_step_index(), expected_step++);
    EXPECT_EQ(r->capture_timestamp_ns(), 500 + i);
  }
  EXPECT_TRUE((*stream)->Finish().ok());
  auto ended = client_->EndEpisode(id);
  ASSERT_TRUE(ended.ok()) << ended.status();
  EXPECT_EQ(ended->acts(), 4);
}

TEST_F(EndToEndTest, BadInputGetsTheRightCode) {
  const std::string id = NewEpisodeId();
  Start(id, 41);
  struct Case {
    std::string name;
    v1::ActRequest request;
    absl::StatusCode code;
  };
  std::vector<Case> cases;
  {
    v1::ActRequest q = Request(id);
    q.mutable_observation()->mutable_images(0)->set_camera("no_such_camera");
    cases.push_back({"unknown camera", q, absl::StatusCode::kInvalidArgument});
  }
  {
    v1::ActRequest q = Request(id);
    q.mutable_observation()->mutable_images(0)->mutable_data()->resize(100);
    cases.push_back({"short image bytes", q, absl::StatusCode::kInvalidArgument});
  }
  {
    v1::ActRequest q = Request(id);
    q.mutable_observation()->mutable_images(0)->set_encoding(v1::IMAGE_ENCODING_UNSPECIFIED);
    cases.push_back({"no encoding", q, absl::StatusCode::kInvalidArgument});
  }
  {
    v1::ActRequest q = Request(id);
    q.mutable_observation()->add_state(1.0f);
    cases.push_back({"state too long", q, absl::StatusCode::kInvalidArgument});
  }
  {
    v1::ActRequest q = Request(id);
    q.mutable_observation()->set_state(0, std::numeric_limits<float>::infinity());
    cases.push_back({"infinite state", q, absl::StatusCode::kInvalidArgument});
  }
  {
    v1::ActRequest q = Request(id);
    q.mutable_observation()->clear_images();
    cases.push_back({"no image", q, absl::StatusCode::kInvalidArgument});
  }
  cases.push_back({"unknown episode", Request("ep-unknown-" + NewEpisodeId()), absl::StatusCode::kNotFound});
  for (const Case& c : cases) {
    auto r = client_->Act(c.request);
    EXPECT_EQ(r.status().code(), c.code) << c.name << ": " << r.status();
    EXPECT_FALSE(r.status().message().empty()) << c.name;
  }
  // The episode survived every refused request.
  auto ok = client_->Act(Request(id));
  ASSERT_TRUE(ok.ok()) << ok.status();
  EXPECT_EQ(ok->first_step_index(), 0);

  v1::StartEpisodeRequest start;
  start.set_episode_id(NewEpisodeId());
  start.set_instruction("");
  EXPECT_EQ(client_->StartEpisode(start).status().code(), absl::StatusCode::kInvalidArgument);
  start.set_instruction("pick");
  start.mutable_options()->set_num_steps(51);
  EXPECT_EQ(client_->StartEpisode(start).status().code(), absl::StatusCode::kInvalidArgument);
  start.mutable_options()->set_num_steps(0);
  start.mutable_options()->set_preset("turbo");
  EXPECT_EQ(client_->StartEpisode(start).status().code(), absl::StatusCode::kInvalidArgument);
  start.mutable_options()->set_preset("");
  start.set_episode_id(std::string(129, 'x'));
  EXPECT_EQ(client_->StartEpisode(start).status().code(), absl::StatusCode::kInvalidArgument);

  // A deadline that has passed before the call goes out is the client's DEADLINE_EXCEEDED. (A
  // microsecond was not enough: gRPC rounds deadlines up to the millisecond, and a fast Act made it.)
  auto late = client_->Act(Request(id), {.timeout = absl::Nanoseconds(1)});
  EXPECT_EQ(late.status().code(), absl::StatusCode::kDeadlineExceeded) << late.status();
  EXPECT_TRUE(client_->EndEpisode(id).ok());
}

// ---- bearer token and TLS --------------------------------------------------------------------------

std::string TempDir() {
  std::string pattern = (std::filesystem::temp_directory_path() / "blurr-client-test-XXXXXX").string();
  return mkdtemp(pattern.data()) != nullptr ? pattern : "";
}

TEST(EndToEndSecurityTest, BearerTokenAndTls) {
  if (access(kServerBinary, X_OK) != 0) GTEST_SKIP() << kServerBinary << " is not built";
  if (access("/usr/bin/openssl", X_OK) != 0) GTEST_SKIP() << "no /usr/bin/openssl to make test certificates";
  const std::string dir = TempDir();
  ASSERT_FALSE(dir.empty());
  const std::string ca_key = dir + "/ca.key", ca = dir + "/ca.pem", key = dir + "/server.key",
                    csr = dir + "/server.csr", cert = dir + "/server.pem", ext = dir + "/ext.cnf",
                    other_key = dir + "/other.key", other_ca = dir + "/other.pem", token = dir + "/token";
  std::ofstream(ext) << "subjectAltName=IP:127.0.0.1,DNS:localhost\n";
  std::ofstream(token) << "t0ken-" << getpid() << "\n";
  const std::vector<std::vector<std::string>> commands = {
      {"/usr/bin/openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", ca_key, "-out", ca, "-days",
       "1", "-subj", "/CN=blurr test CA"},
      {"/usr/bin/openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj",
       "/CN=localhost"},
      {"/usr/bin/openssl", "x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", cert,
       "-days", "1", "-extfile", ext},
      {"/usr/bin/openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", other_key, "-out", other_ca,
       "-days", "1", "-subj", "/CN=another CA"},
  };
  for (const auto& c : commands) {
    auto r = RunCommand(c, absl::Seconds(60));
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_EQ(r->exit_code, 0) << c[1] << ": " << r->err;
  }
  std::vector<std::string> args = TinyServerArgs();
  args.insert(args.end(), {"--tls_cert", cert, "--tls_key", key, "--auth_token_file", token});
  auto server = ServerProcess::Start(kServerBinary, args, absl::Seconds(60));
  ASSERT_TRUE(server.ok()) << server.status();

  PolicyClientOptions o;
  o.use_tls = true;
  o.tls_root_ca_file = ca;
  o.bearer_token = "t0ken-" + std::to_string(getpid());
  ASSERT_TRUE(WaitServing((*server)->address(), o).ok());
  o.target = (*server)->address();
  auto good = PolicyClient::Create(o);
  ASSERT_TRUE(good.ok());
  EXPECT_TRUE((*good)->GetServerInfo().ok());

  PolicyClientOptions no_token = o;
  no_token.bearer_token = "";
  EXPECT_EQ((*PolicyClient::Create(no_token))->GetServerInfo().status().code(),
            absl::StatusCode::kUnauthenticated);
  PolicyClientOptions wrong_token = o;
  wrong_token.bearer_token = "nope";
  EXPECT_EQ((*PolicyClient::Create(wrong_token))->GetServerInfo().status().code(),
            absl::StatusCode::kUnauthenticated);

  PolicyClientOptions wrong_ca = o;
  wrong_ca.tls_root_ca_file = other_ca;
  wrong_ca.retry.max_attempts = 1;
  EXPECT_EQ((*PolicyClient::Create(wrong_ca))->GetServerInfo().status().code(), absl::StatusCode::kUnavailable);
  PolicyClientOptions plaintext = o;
  plaintext.use_tls = false;
  plaintext.tls_root_ca_file = "";
  plaintext.retry.max_attempts = 1;
  EXPECT_EQ((*PolicyClient::Create(plaintext))->GetServerInfo().status().code(), absl::StatusCode::kUnavailable);

  // blurr-cli with the same settings.
  auto cli = RunCommand({kCliBinary, "info", "--server", (*server)->address(), "--tls_ca", ca, "--token_file", token,
                         "--json"},
                        absl::Seconds(60));
  ASSERT_TRUE(cli.ok());
  EXPECT_EQ(cli->exit_code, 0) << cli->err;
  std::filesystem::remove_all(dir);
}

// ---- blurr-cli -------------------------------------------------------------------------------------

TEST_F(EndToEndTest, CliInfoRunAndLoad) {
  const std::string server = server_->address();
  auto info = RunCommand({kCliBinary, "info", "--server", server, "--json"}, absl::Seconds(60));
  ASSERT_TRUE(info.ok());
  ASSERT_EQ(info->exit_code, 0) << info->err;
  const nlohmann::json info_json = nlohmann::json::parse(info->out, nullptr, false);
  ASSERT_FALSE(info_json.is_discarded()) << info->out;
  EXPECT_EQ(info_json["model"]["name"], "pi0-tiny");
  ASSERT_EQ(info_json["devices"].size(), 1u);
  EXPECT_EQ(info_json["devices"][0]["name"], "cpu:0");

  auto text = RunCommand({kCliBinary, "info", "--server", server}, absl::Seconds(60));
  ASSERT_TRUE(text.ok());
  EXPECT_EQ(text->exit_code, 0);
  EXPECT_THAT(text->out, HasSubstr("pi0-tiny"));
  // Per-device placement: one line per device with its episodes, cache, queue and memory.
  EXPECT_THAT(text->out, HasSubstr("devices  cpu:0: "));
  EXPECT_THAT(text->out, HasSubstr(" running, memory "));

  // run: generated image, JSON.
  auto run = RunCommand({kCliBinary, "run", "--server", server, "--acts", "3", "--json"}, absl::Seconds(120));
  ASSERT_TRUE(run.ok());
  ASSERT_EQ(run->exit_code, 0) << run->err;
  const nlohmann::json run_json = nlohmann::json::parse(run->out, nullptr, false);
  ASSERT_FALSE(run_json.is_discarded()) << run->out;
  ASSERT_EQ(run_json["acts"].size(), 3u);
  for (int i = 0; i < 3; ++i) {
    const nlohmann::json& act = run_json["acts"][i];
    EXPECT_EQ(act["step"], i);
    EXPECT_EQ(act["actions"].size(), static_cast<size_t>(info_.horizon() * info_.action_dim()));
    EXPECT_GT(act["client_s"].get<double>(), act["engine_s"].get<double>());
  }

  // run: an image file, text output with the chunk rows.
  const std::string dir = TempDir();
  ASSERT_FALSE(dir.empty());
  const std::string png = dir + "/frame.png";
  ASSERT_TRUE(WritePng(png, MakeSyntheticImage(64, 48, 9)).ok());
  auto file_run = RunCommand({kCliBinary, "run", "--server", server, "--acts", "2", "--image",
                              absl::StrCat(info_.cameras(0), "=", png), "--stream"},
                             absl::Seconds(120));
  ASSERT_TRUE(file_run.ok());
  EXPECT_EQ(file_run->exit_code, 0) << file_run->err;
  EXPECT_THAT(file_run->out, HasSubstr("act 1: client"));
  EXPECT_THAT(file_run->out, HasSubstr("pi0-tiny on cpu:0"));  // where the episode was placed
  EXPECT_THAT(file_run->out, HasSubstr("[ 0]"));
  EXPECT_THAT(file_run->out, HasSubstr("episode ended after 2 Act(s)"));

  // Bad arguments and files: exit 2; a server-side refusal: exit 1.
  auto missing = RunCommand({kCliBinary, "run", "--server", server, "--image", "base_0_rgb=" + dir + "/none.png"},
                            absl::Seconds(60));
  ASSERT_TRUE(missing.ok());
  EXPECT_EQ(missing->exit_code, 2);
  auto bad_flag = RunCommand({kCliBinary, "load", "--robots", "many"}, absl::Seconds(60));
  ASSERT_TRUE(bad_flag.ok());
  EXPECT_EQ(bad_flag->exit_code, 2);
  auto refused = RunCommand({kCliBinary, "run", "--server", server, "--generate", "no_such_camera"}, absl::Seconds(60));
  ASSERT_TRUE(refused.ok());
  EXPECT_EQ(refused->exit_code, 1);
  EXPECT_THAT(refused->err, HasSubstr("INVALID_ARGUMENT"));
  std::filesystem::remove_all(dir);

  // load: two robots for one second.
  auto load = RunCommand({kCliBinary, "load", "--server", server, "--robots", "2", "--seconds", "1", "--json"},
                         absl::Seconds(120));
  ASSERT_TRUE(load.ok());
  ASSERT_EQ(load->exit_code, 0) << load->err;
  const nlohmann::json j = nlohmann::json::parse(load->out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << load->out;
  EXPECT_EQ(j["robots"], 2);
  EXPECT_GT(j["acts_ok"].get<int64_t>(), 0);
  EXPECT_EQ(j["errors_total"], 0) << j["errors"].dump();
  EXPECT_GT(j["acts_per_second"].get<double>(), 0.0);
  // The server runs one Act per engine pass (default --max_batch 1).
  EXPECT_DOUBLE_EQ(j["batch_size"]["mean"].get<double>(), 1.0);
  EXPECT_EQ(j["batch_size"]["max"], 1);
  for (const char* key : {"latency", "overhead", "engine"}) {
    EXPECT_LE(j[key]["p50_s"].get<double>(), j[key]["p90_s"].get<double>()) << key;
    EXPECT_LE(j[key]["p90_s"].get<double>(), j[key]["p99_s"].get<double>()) << key;
  }
  EXPECT_GT(j["latency"]["p50_s"].get<double>(), j["engine"]["p50_s"].get<double>());
}

TEST(CliTest, UnreachableServerExitsOne) {
  auto r = RunCommand({kCliBinary, "info", "--server", "127.0.0.1:1", "--timeout_ms", "2000"}, absl::Seconds(60));
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->exit_code, 1);
  EXPECT_THAT(r->err, HasSubstr("UNAVAILABLE"));
  auto none = RunCommand({kCliBinary}, absl::Seconds(60));
  ASSERT_TRUE(none.ok());
  EXPECT_EQ(none->exit_code, 2);
  auto unknown = RunCommand({kCliBinary, "dance"}, absl::Seconds(60));
  ASSERT_TRUE(unknown.ok());
  EXPECT_EQ(unknown->exit_code, 2);
}

}  // namespace
}  // namespace blurr

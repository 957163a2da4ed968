// Tests of the BLURR_RETURN_IF_ERROR / BLURR_ASSIGN_OR_RETURN macros.
#include "engine/core/status.h"

#include <memory>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

absl::Status Fails() { return absl::NotFoundError("missing thing"); }

absl::Status ReturnIfError(absl::Status first, int* reached) {
  BLURR_RETURN_IF_ERROR(first);
  ++*reached;
  BLURR_RETURN_IF_ERROR(absl::OkStatus());
  ++*reached;
  return absl::OkStatus();
}

TEST(StatusMacrosTest, ReturnIfErrorPassesOkAndReturnsErrors) {
  int reached = 0;
  EXPECT_TRUE(ReturnIfError(absl::OkStatus(), &reached).ok());
  EXPECT_EQ(reached, 2);
  reached = 0;
  const absl::Status status = ReturnIfError(Fails(), &reached);
  EXPECT_EQ(status.code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(status.message(), "missing thing");
  EXPECT_EQ(reached, 0);
}

TEST(StatusMacrosTest, ReturnIfErrorEvaluatesOnce) {
  int calls = 0;
  auto counted = [&] {
    ++calls;
    return absl::OkStatus();
  };
  auto run = [&]() -> absl::Status {
    BLURR_RETURN_IF_ERROR(counted());
    return absl::OkStatus();
  };
  EXPECT_TRUE(run().ok());
  EXPECT_EQ(calls, 1);
}

absl::StatusOr<std::unique_ptr<int>> MakeInt(int value) {
  if (value < 0) return absl::InvalidArgumentError("negative");
  return std::make_unique<int>(value);
}

absl::StatusOr<int> SumTwo(int a, int b) {
  // Two uses in one scope (unique temporaries per line), a declaration and an existing variable.
  BLURR_ASSIGN_OR_RETURN(std::unique_ptr<int> x, MakeInt(a));
  std::unique_ptr<int> y;
  BLURR_ASSIGN_OR_RETURN(y, MakeInt(b));
  return *x + *y;
}

TEST(StatusMacrosTest, AssignOrReturn) {
  auto ok = SumTwo(3, 4);
  ASSERT_TRUE(ok.ok()) << ok.status();
  EXPECT_EQ(*ok, 7);
  auto first = SumTwo(-1, 4);
  EXPECT_EQ(first.status().code(), absl::StatusCode::kInvalidArgument);
  auto second = SumTwo(1, -4);
  EXPECT_EQ(second.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(second.status().message(), "negative");
}

absl::Status AssignInStatusFunction(int value, int* out) {
  BLURR_ASSIGN_OR_RETURN(auto p, MakeInt(value));
  *out = *p;
  return absl::OkStatus();
}

TEST(StatusMacrosTest, AssignOrReturnInStatusFunction) {
  int out = 0;
  EXPECT_TRUE(AssignInStatusFunction(5, &out).ok());
  EXPECT_EQ(out, 5);
  out = 0;
  EXPECT_EQ(AssignInStatusFunction(-5, &out).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(out, 0);
}

}  // namespace
}  // namespace blurr

// Tests of engine/core/tensor: devices, shapes, host storage, and the bounds of every view.
#include "engine/core/tensor.h"

#include <cstdint>
#include <cstring>
#include <memory>

#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

using ::testing::HasSubstr;

TEST(DeviceTest, ParseDevice) {
  EXPECT_EQ(*ParseDevice("cpu"), Device::Cpu());
  EXPECT_EQ(*ParseDevice("cuda"), Device::Cuda(0));
  EXPECT_EQ(*ParseDevice("cuda:0"), Device::Cuda(0));
  EXPECT_EQ(*ParseDevice("cuda:3"), Device::Cuda(3));
  EXPECT_EQ(*ParseDevice("cuda:1023"), Device::Cuda(1023));
  for (const char* bad : {"", "gpu", "CPU", "cuda:", "cuda:-1", "cuda:1024", "cuda:x", "cuda:1x", "cuda0", " cpu"}) {
    auto parsed = ParseDevice(bad);
    EXPECT_EQ(parsed.status().code(), absl::StatusCode::kInvalidArgument) << "'" << bad << "'";
  }
  EXPECT_THAT(std::string(ParseDevice("tpu").status().message()), HasSubstr("tpu"));
}

TEST(DeviceTest, ToStringRoundTrips) {
  EXPECT_EQ(Device::Cpu().ToString(), "cpu");
  EXPECT_EQ(Device::Cuda(2).ToString(), "cuda:2");
  for (Device d : {Device::Cpu(), Device::Cuda(0), Device::Cuda(7)}) EXPECT_EQ(*ParseDevice(d.ToString()), d);
  EXPECT_TRUE(Device::Cpu().is_cpu());
  EXPECT_FALSE(Device::Cuda(0).is_cpu());
}

TEST(ShapeTest, NumelAndToString) {
  EXPECT_EQ(ShapeNumel({}), 1);
  EXPECT_EQ(ShapeNumel({2, 3, 4}), 24);
  EXPECT_EQ(ShapeNumel({5, 0, 3}), 0);
  EXPECT_EQ(ShapeToString({2048, 1024}), "[2048, 1024]");
  EXPECT_EQ(ShapeToString({}), "[]");
}

TEST(StorageTest, HostStorageIsAlignedAndZeroed) {
  for (size_t bytes : {size_t{0}, size_t{1}, size_t{63}, size_t{64}, size_t{1000}}) {
    auto storage = AllocateHostStorage(bytes);
    ASSERT_TRUE(storage.ok()) << storage.status();
    EXPECT_EQ((*storage)->bytes(), bytes);
    EXPECT_EQ(reinterpret_cast<uintptr_t>((*storage)->data()) % 64, 0u);
    EXPECT_TRUE((*storage)->device().is_cpu());
    const auto* p = static_cast<const unsigned char*>((*storage)->data());
    for (size_t i = 0; i < bytes; ++i) ASSERT_EQ(p[i], 0) << i;
  }
}

TEST(StorageTest, WrapStorageKeepsOwnerAlive) {
  auto owner = std::make_shared<int>(17);
  std::weak_ptr<int> weak = owner;
  auto storage = WrapStorage(owner.get(), sizeof(int), Device::Cpu(), owner);
  owner.reset();
  EXPECT_FALSE(weak.expired());
  EXPECT_EQ(*static_cast<int*>(storage->data()), 17);
  storage.reset();
  EXPECT_TRUE(weak.expired());
}

TEST(TensorTest, HostIsZeroFilled) {
  auto t = Tensor::Host(DType::kF32, {3, 5});
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_TRUE(t->defined());
  EXPECT_EQ(t->rank(), 2);
  EXPECT_EQ(t->dim(0), 3);
  EXPECT_EQ(t->dim(-1), 5);
  EXPECT_EQ(t->numel(), 15);
  EXPECT_EQ(t->nbytes(), 60u);
  for (int i = 0; i < 15; ++i) EXPECT_EQ(t->data<float>()[i], 0.0f);
  EXPECT_EQ(t->DebugString(), "f32[3, 5]@cpu");
  EXPECT_FALSE(Tensor().defined());
  EXPECT_EQ(Tensor::Host(DType::kF32, {2, -1}).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(TensorTest, FromStorageBounds) {
  auto storage = *AllocateHostStorage(64);
  // Exactly fits: 16 floats at 0, 8 floats at byte 32, zero elements at the very end.
  EXPECT_TRUE(Tensor::FromStorage(storage, 0, DType::kF32, {16}).ok());
  EXPECT_TRUE(Tensor::FromStorage(storage, 32, DType::kF32, {2, 4}).ok());
  EXPECT_TRUE(Tensor::FromStorage(storage, 64, DType::kF32, {0}).ok());
  auto t = *Tensor::FromStorage(storage, 8, DType::kU8, {4});
  EXPECT_EQ(t.raw(), static_cast<char*>(storage->data()) + 8);
  EXPECT_EQ(t.byte_offset(), 8u);
  // One element or one byte too far.
  EXPECT_EQ(Tensor::FromStorage(storage, 0, DType::kF32, {17}).status().code(), absl::StatusCode::kOutOfRange);
  EXPECT_EQ(Tensor::FromStorage(storage, 4, DType::kF32, {16}).status().code(), absl::StatusCode::kOutOfRange);
  EXPECT_EQ(Tensor::FromStorage(storage, 63, DType::kBF16, {1}).status().code(), absl::StatusCode::kOutOfRange);
  EXPECT_EQ(Tensor::FromStorage(storage, 65, DType::kU8, {0}).status().code(), absl::StatusCode::kOutOfRange);
  EXPECT_EQ(Tensor::FromStorage(storage, 0, DType::kF32, {4, -4}).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(Tensor::FromStorage(nullptr, 0, DType::kF32, {1}).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(Tensor::FromStorage(storage, 0, DType::kF32, {17}).status().message()), HasSubstr("[17]"));
}

TEST(TensorTest, SliceAndRowShareStorage) {
  auto t = *Tensor::Host(DType::kI32, {4, 3});
  for (int i = 0; i < 12; ++i) t.data<int32_t>()[i] = i;
  Tensor s = t.Slice(1, 3);
  EXPECT_EQ(s.shape(), (Shape{2, 3}));
  EXPECT_EQ(s.storage(), t.storage());
  EXPECT_EQ(s.byte_offset(), 12u);
  EXPECT_EQ(s.data<int32_t>()[0], 3);
  EXPECT_EQ(s.data<int32_t>()[5], 8);
  Tensor r = t.Row(3);
  EXPECT_EQ(r.shape(), (Shape{3}));
  EXPECT_EQ(r.data<int32_t>()[0], 9);
  // Slices of slices accumulate offsets.
  Tensor ss = s.Slice(1, 2);
  EXPECT_EQ(ss.data<int32_t>()[0], 6);
  // Empty slices at either end are fine.
  EXPECT_EQ(t.Slice(0, 0).numel(), 0);
  EXPECT_EQ(t.Slice(4, 4).numel(), 0);
  EXPECT_EQ(t.Slice(4, 4).byte_offset(), 48u);
  // Writes through a view land in the parent.
  s.data<int32_t>()[0] = -1;
  EXPECT_EQ(t.data<int32_t>()[3], -1);
}

TEST(TensorTest, ViewKeepsStorageAlive) {
  std::weak_ptr<Storage> weak;
  {
    const Tensor view = [&] {
      auto parent = *Tensor::Host(DType::kF32, {4, 2});
      parent.data<float>()[6] = 2.5f;
      weak = parent.storage();
      return parent.Slice(3, 4);
    }();
    EXPECT_FALSE(weak.expired());
    EXPECT_EQ(view.data<float>()[0], 2.5f);
  }
  EXPECT_TRUE(weak.expired());
}

TEST(TensorDeathTest, SliceOutOfBoundsAborts) {
  auto t = *Tensor::Host(DType::kF32, {4, 2});
  EXPECT_DEATH(t.Slice(0, 5), "bad slice");
  EXPECT_DEATH(t.Slice(-1, 2), "bad slice");
  EXPECT_DEATH(t.Slice(3, 2), "bad slice");
  EXPECT_DEATH(t.Row(4), "bad slice");
  auto scalar = *Tensor::Host(DType::kF32, {});
  EXPECT_DEATH(scalar.Slice(0, 0), "bad slice");
}

TEST(TensorTest, Reshape) {
  auto t = *Tensor::Host(DType::kF32, {4, 6});
  t.data<float>()[7] = 3.5f;
  auto r = t.Reshape({2, 3, 4});
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->shape(), (Shape{2, 3, 4}));
  EXPECT_EQ(r->raw(), t.raw());
  EXPECT_EQ(r->data<float>()[7], 3.5f);
  EXPECT_TRUE(t.Reshape({24}).ok());
  auto bad = t.Reshape({5, 5});
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(bad.status().message()), HasSubstr("[5, 5]"));
  EXPECT_EQ(t.ReshapeOrDie({6, 4}).shape(), (Shape{6, 4}));
  // Reshape of a slice keeps its offset.
  auto sliced = *t.Slice(2, 4).Reshape({12});
  EXPECT_EQ(sliced.byte_offset(), 48u);
}

TEST(TensorDeathTest, ReshapeOrDieAbortsOnMismatch) {
  auto t = *Tensor::Host(DType::kF32, {4, 6});
  EXPECT_DEATH(t.ReshapeOrDie({7}), "reshape");
}

}  // namespace
}  // namespace blurr

#include "engine/core/tensor.h"

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <new>

#include "engine/core/logging.h"
#include "absl/status/status.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/match.h"

namespace blurr {
namespace {

class HostStorage final : public Storage {
 public:
  HostStorage(void* data, size_t bytes) : Storage(data, bytes, Device::Cpu()) {}
  ~HostStorage() override { std::free(data()); }
};

class BorrowedStorage final : public Storage {
 public:
  BorrowedStorage(void* data, size_t bytes, Device device, std::shared_ptr<const void> keep_alive)
      : Storage(data, bytes, device), keep_alive_(std::move(keep_alive)) {}

 private:
  std::shared_ptr<const void> keep_alive_;
};

}  // namespace

std::string Device::ToString() const {
  return type == DeviceType::kCpu ? std::string("cpu") : absl::StrCat("cuda:", index);
}

absl::StatusOr<Device> ParseDevice(absl::string_view text) {
  if (text == "cpu") return Device::Cpu();
  if (text == "cuda") return Device::Cuda(0);
  if (absl::StartsWith(text, "cuda:")) {
    const absl::string_view digits = text.substr(5);
    int index = -1;
    const bool all_digits = !digits.empty() && digits.size() <= 4 &&
                            std::all_of(digits.begin(), digits.end(), [](char ch) { return ch >= '0' && ch <= '9'; });
    if (all_digits && absl::SimpleAtoi(digits, &index) && index < 1024) {
      return Device::Cuda(index);
    }
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown device '", text, "' (expected cpu, cuda or cuda:N)"));
}

int64_t ShapeNumel(const Shape& shape) {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

std::string ShapeToString(const Shape& shape) { return absl::StrCat("[", absl::StrJoin(shape, ", "), "]"); }

absl::StatusOr<std::shared_ptr<Storage>> AllocateHostStorage(size_t bytes) {
  const size_t rounded = (bytes + 63) / 64 * 64;
  void* data = std::aligned_alloc(64, rounded == 0 ? 64 : rounded);
  if (data == nullptr) {
    return absl::ResourceExhaustedError(absl::StrCat("out of host memory allocating ", bytes, " bytes"));
  }
  std::memset(data, 0, rounded == 0 ? 64 : rounded);
  return std::shared_ptr<Storage>(std::make_shared<HostStorage>(data, bytes));
}

std::shared_ptr<Storage> WrapStorage(void* data, size_t bytes, Device device,
                                     std::shared_ptr<const void> keep_alive) {
  return std::make_shared<BorrowedStorage>(data, bytes, device, std::move(keep_alive));
}

absl::StatusOr<Tensor> Tensor::Host(DType dtype, Shape shape) {
  for (int64_t d : shape) {
    if (d < 0) return absl::InvalidArgumentError(absl::StrCat("negative dimension in ", ShapeToString(shape)));
  }
  const size_t bytes = static_cast<size_t>(ShapeNumel(shape)) * DTypeSize(dtype);
  auto storage = AllocateHostStorage(bytes);
  if (!storage.ok()) return storage.status();
  return FromStorage(*std::move(storage), 0, dtype, std::move(shape));
}

absl::StatusOr<Tensor> Tensor::FromStorage(std::shared_ptr<Storage> storage, size_t byte_offset, DType dtype,
                                           Shape shape) {
  if (storage == nullptr) return absl::InvalidArgumentError("tensor storage is null");
  for (int64_t d : shape) {
    if (d < 0) return absl::InvalidArgumentError(absl::StrCat("negative dimension in ", ShapeToString(shape)));
  }
  const size_t bytes = static_cast<size_t>(ShapeNumel(shape)) * DTypeSize(dtype);
  if (byte_offset > storage->bytes() || bytes > storage->bytes() - byte_offset) {
    return absl::OutOfRangeError(absl::StrCat("tensor ", DTypeName(dtype), ShapeToString(shape), " at offset ",
                                              byte_offset, " does not fit in a storage of ", storage->bytes(),
                                              " bytes"));
  }
  Tensor t;
  t.storage_ = std::move(storage);
  t.byte_offset_ = byte_offset;
  t.dtype_ = dtype;
  t.shape_ = std::move(shape);
  return t;
}

Tensor Tensor::Slice(int64_t begin, int64_t end) const {
  BLURR_CHECK(rank() >= 1 && begin >= 0 && begin <= end && end <= shape_[0])
      << "bad slice [" << begin << ", " << end << ") of " << DebugString();
  const int64_t row_elems = shape_[0] == 0 ? 0 : numel() / shape_[0];
  Tensor t = *this;
  t.byte_offset_ += static_cast<size_t>(begin * row_elems) * DTypeSize(dtype_);
  t.shape_[0] = end - begin;
  return t;
}

Tensor Tensor::Row(int64_t i) const {
  Tensor t = Slice(i, i + 1);
  t.shape_.erase(t.shape_.begin());
  return t;
}

absl::StatusOr<Tensor> Tensor::Reshape(Shape shape) const {
  if (ShapeNumel(shape) != numel()) {
    return absl::InvalidArgumentError(
        absl::StrCat("cannot reshape ", DebugString(), " to ", ShapeToString(shape)));
  }
  Tensor t = *this;
  t.shape_ = std::move(shape);
  return t;
}

Tensor Tensor::ReshapeOrDie(Shape shape) const {
  auto t = Reshape(std::move(shape));
  BLURR_CHECK(t.ok()) << t.status();
  return *std::move(t);
}

std::string Tensor::DebugString() const {
  return absl::StrCat(DTypeName(dtype_), ShapeToString(shape_), "@", device().ToString());
}

}  // namespace blurr

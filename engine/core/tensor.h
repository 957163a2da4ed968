// Tensor: a typed, shaped view of bytes on one device, sharing ownership of its storage.
//
// Tensors are always contiguous (row-major). Views (Slice, Reshape, View) share the storage of the
// tensor they come from, so carving many tensors out of one allocation is cheap: the weights of a
// model and the activation arena of a backend are each one allocation.
#pragma once

#include <cstddef>
#include <cstdint>
#include <initializer_list>
#include <memory>
#include <string>

#include "absl/container/inlined_vector.h"
#include "absl/status/statusor.h"
#include "engine/core/dtype.h"

namespace blurr {

enum class DeviceType : uint8_t { kCpu, kCuda };

struct Device {
  DeviceType type = DeviceType::kCpu;
  int index = 0;

  static Device Cpu() { return Device{DeviceType::kCpu, 0}; }
  static Device Cuda(int index) { return Device{DeviceType::kCuda, index}; }
  bool is_cpu() const { return type == DeviceType::kCpu; }
  // "cpu" or "cuda:N".
  std::string ToString() const;
  friend bool operator==(const Device&, const Device&) = default;
};

// Parses "cpu", "cuda" (= cuda:0) or "cuda:N".
absl::StatusOr<Device> ParseDevice(absl::string_view text);

using Shape = absl::InlinedVector<int64_t, 4>;

// Number of elements of a shape (1 for rank 0).
int64_t ShapeNumel(const Shape& shape);
// "[2048, 1024]".
std::string ShapeToString(const Shape& shape);

// Owns (or borrows) one block of bytes on a device. Backends subclass it for device memory.
class Storage {
 public:
  Storage(void* data, size_t bytes, Device device) : data_(data), bytes_(bytes), device_(device) {}
  virtual ~Storage() = default;
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;

  void* data() const { return data_; }
  size_t bytes() const { return bytes_; }
  Device device() const { return device_; }

 private:
  void* data_;
  size_t bytes_;
  Device device_;
};

// Host memory, 64-byte aligned, zero-initialised.
absl::StatusOr<std::shared_ptr<Storage>> AllocateHostStorage(size_t bytes);
// Borrowed memory kept alive by `keep_alive` (e.g. an mmapped file); nullptr means unowned.
std::shared_ptr<Storage> WrapStorage(void* data, size_t bytes, Device device,
                                     std::shared_ptr<const void> keep_alive);

class Tensor {
 public:
  Tensor() = default;

  // A new zero-filled host tensor.
  static absl::StatusOr<Tensor> Host(DType dtype, Shape shape);
  // A tensor viewing `storage` at `byte_offset`; checks that it fits.
  static absl::StatusOr<Tensor> FromStorage(std::shared_ptr<Storage> storage, size_t byte_offset,
                                            DType dtype, Shape shape);

  bool defined() const { return storage_ != nullptr; }
  DType dtype() const { return dtype_; }
  const Shape& shape() const { return shape_; }
  int rank() const { return static_cast<int>(shape_.size()); }
  // Size of dimension `i`; negative `i` counts from the end.
  int64_t dim(int i) const { return shape_[i < 0 ? shape_.size() + i : i]; }
  int64_t numel() const { return ShapeNumel(shape_); }
  size_t nbytes() const { return static_cast<size_t>(numel()) * DTypeSize(dtype_); }
  Device device() const { return storage_ ? storage_->device() : Device::Cpu(); }
  const std::shared_ptr<Storage>& storage() const { return storage_; }
  size_t byte_offset() const { return byte_offset_; }

  void* raw() const { return static_cast<char*>(storage_->data()) + byte_offset_; }
  template <typename T>
  T* data() const {
    return static_cast<T*>(raw());
  }

  // Rows [begin, end) along dimension 0, sharing storage. Requires 0 <= begin <= end <= dim(0).
  Tensor Slice(int64_t begin, int64_t end) const;
  // Row `i` along dimension 0 with that dimension removed.
  Tensor Row(int64_t i) const;
  // Same bytes, new shape with the same element count.
  absl::StatusOr<Tensor> Reshape(Shape shape) const;
  // Same as Reshape for callers that know the element counts agree (checked; aborts otherwise:
  // a mismatch is a programming error, never caused by input).
  Tensor ReshapeOrDie(Shape shape) const;

  // "bf16[2048, 1024]@cuda:0".
  std::string DebugString() const;

 private:
  std::shared_ptr<Storage> storage_;
  size_t byte_offset_ = 0;
  DType dtype_ = DType::kF32;
  Shape shape_;
};

}  // namespace blurr

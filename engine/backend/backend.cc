#include "engine/backend/backend.h"

#include "engine/core/status.h"

namespace blurr {

absl::StatusOr<Tensor> Backend::Allocate(DType dtype, Shape shape) {
  for (int64_t d : shape) {
    if (d < 0) return absl::InvalidArgumentError("Allocate: negative dimension in " + ShapeToString(shape));
  }
  const size_t bytes = static_cast<size_t>(ShapeNumel(shape)) * DTypeSize(dtype);
  BLURR_ASSIGN_OR_RETURN(std::shared_ptr<Storage> storage, AllocateStorage(bytes));
  return Tensor::FromStorage(std::move(storage), 0, dtype, std::move(shape));
}

}  // namespace blurr

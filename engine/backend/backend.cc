#include "engine/backend/backend.h"

#include "absl/strings/str_cat.h"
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

namespace {

absl::Status CheckTimeSlot(absl::string_view op, int slot) {
  if (slot < 0 || slot >= Backend::kTimeSlots) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": slot must be in [0, ", Backend::kTimeSlots, "), got ", slot));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status Backend::MarkTime(int slot) {
  BLURR_RETURN_IF_ERROR(CheckTimeSlot("MarkTime", slot));
  BLURR_RETURN_IF_ERROR(RecordMark(slot));
  marked_[slot] = true;
  return absl::OkStatus();
}

absl::StatusOr<double> Backend::SecondsBetween(int from_slot, int to_slot) {
  BLURR_RETURN_IF_ERROR(CheckTimeSlot("SecondsBetween", from_slot));
  BLURR_RETURN_IF_ERROR(CheckTimeSlot("SecondsBetween", to_slot));
  if (!marked_[from_slot] || !marked_[to_slot]) {
    return absl::FailedPreconditionError("SecondsBetween: a slot was never marked");
  }
  return MarkSeconds(from_slot, to_slot);
}

absl::Status Backend::RecordMark(int slot) {
  BLURR_RETURN_IF_ERROR(Synchronize());
  host_marks_[slot] = std::chrono::steady_clock::now();
  return absl::OkStatus();
}

absl::StatusOr<double> Backend::MarkSeconds(int from_slot, int to_slot) {
  return std::chrono::duration<double>(host_marks_[to_slot] - host_marks_[from_slot]).count();
}

}  // namespace blurr

#include "engine/backend/op_checks.h"

#include "absl/strings/str_cat.h"

namespace blurr::op_checks {

bool IsFloat(DType dtype) {
  switch (dtype) {
    case DType::kF32:
    case DType::kBF16:
    case DType::kF16:
      return true;
    case DType::kI32:
    case DType::kU8:
      return false;
  }
  return false;
}

bool IsKnown(GemmEpilogue epilogue) {
  switch (epilogue) {
    case GemmEpilogue::kNone:
    case GemmEpilogue::kGeluTanh:
    case GemmEpilogue::kSilu:
      return true;
  }
  return false;
}

bool IsKnown(GemmOutput output) {
  switch (output) {
    case GemmOutput::kOverwrite:
    case GemmOutput::kAccumulate:
      return true;
  }
  return false;
}

bool IsKnown(AttentionImpl impl) {
  switch (impl) {
    case AttentionImpl::kNaive:
    case AttentionImpl::kFused:
      return true;
  }
  return false;
}

bool HasShape(const Tensor& t, std::initializer_list<int64_t> dims) {
  if (t.rank() != static_cast<int>(dims.size())) return false;
  int i = 0;
  for (int64_t d : dims) {
    if (d != kAnyDim && t.dim(i) != d) return false;
    ++i;
  }
  return true;
}

absl::Status ShapeError(absl::string_view op, absl::string_view arg, absl::string_view expected, const Tensor& t) {
  return absl::InvalidArgumentError(
      absl::StrCat(op, ": ", arg, " must be ", expected, ", got ", ShapeToString(t.shape())));
}

}  // namespace blurr::op_checks

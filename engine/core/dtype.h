// Element types and exact conversions between them.
//
// BF16 and F16 are stored as raw uint16_t bit patterns. Float -> half conversions round to nearest,
// ties to even, keep NaN a (quiet) NaN and overflow to infinity, as the hardware does.
#pragma once

#include <cstddef>
#include <cstdint>
#include "absl/strings/string_view.h"

#include "absl/status/statusor.h"

namespace blurr {

enum class DType : uint8_t {
  kF32,
  kBF16,
  kF16,
  kI32,  // positions, token ids, sequence lengths
  kU8,   // images, masks
};

// Bytes per element.
size_t DTypeSize(DType dtype);
// "f32", "bf16", "f16", "i32", "u8".
absl::string_view DTypeName(DType dtype);
// Parses the names above (and the safetensors spellings "F32", "BF16", "F16", "I32", "U8").
absl::StatusOr<DType> ParseDType(absl::string_view name);

uint16_t FloatToBf16(float value);
float Bf16ToFloat(uint16_t bits);
uint16_t FloatToF16(float value);
float F16ToFloat(uint16_t bits);

// Converts `count` elements of `src_dtype` at `src` to float at `dst`. Only floating dtypes.
void ConvertToFloat(DType src_dtype, const void* src, float* dst, size_t count);
// Converts `count` floats to `dst_dtype`. Only floating dtypes.
void ConvertFromFloat(const float* src, DType dst_dtype, void* dst, size_t count);

}  // namespace blurr

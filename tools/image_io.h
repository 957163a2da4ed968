// Reading and writing RGB images for the command-line tools and demos: PNG (libpng) and PPM.
//
// Every file is decoded to 8-bit RGB, row-major, no padding between rows:
//   PNG: 8-bit RGB as is; RGBA and gray+alpha drop the alpha channel (no compositing); gray and
//        1/2/4-bit gray are replicated to R=G=B; palette images are expanded; 16-bit channels
//        keep their high byte (what PIL and OpenCV do). Interlaced files are supported. No gamma
//        or colour-profile conversion is applied.
//   PPM: binary P6 and ASCII P3, maxval 1..255 (a maxval below 255 is rescaled to 0..255).
// The format is chosen by the file's magic bytes, not its name. Anything wrong with a file
// (missing, truncated, corrupt, unsupported) is an error status; nothing here aborts.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace blurr {

struct RgbImage {
  int width = 0;
  int height = 0;
  std::vector<uint8_t> pixels;  // (height, width, 3) row-major RGB
};

// Largest width or height accepted when reading (and writing), and largest pixel count, so a
// hostile header cannot make us allocate gigabytes.
inline constexpr int kImageMaxSide = 16384;
inline constexpr int64_t kImageMaxPixels = int64_t{1} << 27;  // 128 Mpixel, 384 MiB of RGB

// Reads a PNG or PPM file. NotFound when the file does not exist; InvalidArgument for an
// unsupported format or a truncated or corrupt file (the message names the file and the cause).
absl::StatusOr<RgbImage> ReadImageFile(const std::string& path);

// Decodes an in-memory PNG or PPM file; `name` is used in error messages.
absl::StatusOr<RgbImage> DecodeImage(absl::string_view bytes, absl::string_view name);

// Write binary PPM (P6, maxval 255) and 8-bit RGB PNG. InvalidArgument when the image's sizes and
// pixel count disagree; an error when the file cannot be written.
absl::Status WritePpm(const std::string& path, const RgbImage& image);
absl::Status WritePng(const std::string& path, const RgbImage& image);

// A deterministic, non-trivial test pattern for demos and tests: colour gradients plus a few
// filled rectangles and discs whose positions and colours come from blurr::Rng(seed). The same
// (width, height, seed) gives the same pixels on every platform. Non-positive sizes give an
// empty 0x0 image.
RgbImage MakeSyntheticImage(int width, int height, uint64_t seed);

}  // namespace blurr

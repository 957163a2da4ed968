// Image files for the tools. PNG goes through libpng's classic API: it reports errors by
// longjmp-ing to a setjmp point, so each libpng session runs in a function (RunPngRead /
// RunPngWrite) whose frame holds only trivially destructible locals, with every C++ object owned
// by its caller; the error callback copies libpng's message into the session context first.
#include "tools/image_io.h"

#include <fcntl.h>
#include <png.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <csetjmp>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "engine/core/random.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

constexpr unsigned char kPngSignature[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
// Files larger than this are refused before reading (a 16384^2 RGBA PNG is far smaller).
constexpr int64_t kImageFileMaxBytes = int64_t{1} << 30;

// ---- Files ---------------------------------------------------------------------------------

absl::Status ErrnoStatus(int err, absl::string_view what, absl::string_view path) {
  const std::string message = absl::StrCat(what, " ", path, ": ", std::strerror(err));
  switch (err) {
    case ENOENT:
    case ENOTDIR:
      return absl::NotFoundError(message);
    case EACCES:
    case EPERM:
      return absl::PermissionDeniedError(message);
    default:
      return absl::UnavailableError(message);
  }
}

class FdCloser {
 public:
  explicit FdCloser(int fd) : fd_(fd) {}
  ~FdCloser() {
    if (fd_ >= 0) ::close(fd_);
  }
  FdCloser(const FdCloser&) = delete;
  FdCloser& operator=(const FdCloser&) = delete;
  // Closes now and reports the result (a failed close can mean lost writes).
  int Close() {
    const int rc = ::close(fd_);
    fd_ = -1;
    return rc;
  }

 private:
  int fd_;
};

absl::StatusOr<std::string> ReadWholeFile(const std::string& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return ErrnoStatus(errno, "cannot open image", path);
  FdCloser closer(fd);
  struct stat st;
  if (::fstat(fd, &st) != 0) return ErrnoStatus(errno, "cannot stat image", path);
  if (!S_ISREG(st.st_mode)) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": not a regular file"));
  }
  if (st.st_size > kImageFileMaxBytes) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": file of ", st.st_size, " bytes is larger than the limit of ", kImageFileMaxBytes));
  }
  std::string bytes(static_cast<size_t>(st.st_size), '\0');
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::read(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) return ErrnoStatus(errno, "cannot read image", path);
    if (n == 0) break;  // the file shrank while we read it
    done += static_cast<size_t>(n);
  }
  bytes.resize(done);
  return bytes;
}

absl::Status WriteWholeFile(const std::string& path, absl::string_view bytes) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return ErrnoStatus(errno, "cannot create", path);
  FdCloser closer(fd);
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) return ErrnoStatus(errno, "cannot write", path);
    done += static_cast<size_t>(n);
  }
  if (closer.Close() != 0) return ErrnoStatus(errno, "cannot close", path);
  return absl::OkStatus();
}

absl::Status CheckSize(int64_t width, int64_t height, absl::string_view name) {
  if (width <= 0 || height <= 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ": image size ", width, "x", height, " is empty"));
  }
  if (width > kImageMaxSide || height > kImageMaxSide || width * height > kImageMaxPixels) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": image size ", width, "x", height,
                                                   " exceeds the limit (", kImageMaxSide,
                                                   " per side, ", kImageMaxPixels, " pixels)"));
  }
  return absl::OkStatus();
}

absl::Status CheckImage(const RgbImage& image, absl::string_view name) {
  BLURR_RETURN_IF_ERROR(CheckSize(image.width, image.height, name));
  const size_t expected = static_cast<size_t>(image.width) * image.height * 3;
  if (image.pixels.size() != expected) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": ", image.width, "x", image.height,
                                                   " RGB image needs ", expected, " bytes, has ",
                                                   image.pixels.size()));
  }
  return absl::OkStatus();
}

// ---- PNG -----------------------------------------------------------------------------------

struct PngSession {
  // Reading: the encoded file. Writing: the encoded output grows here.
  const unsigned char* input = nullptr;
  size_t input_size = 0;
  size_t input_pos = 0;
  std::string output;
  std::string error;  // libpng's message when a session fails
};

[[noreturn]] void PngErrorFn(png_structp png, png_const_charp message) {
  auto* session = static_cast<PngSession*>(png_get_error_ptr(png));
  session->error = message != nullptr ? message : "unknown libpng error";
  png_longjmp(png, 1);
}

// libpng warnings (e.g. about colour profiles) do not affect the decoded pixels.
void PngWarningFn(png_structp, png_const_charp) {}

void PngReadFn(png_structp png, png_bytep out, size_t length) {
  auto* session = static_cast<PngSession*>(png_get_io_ptr(png));
  if (session->input_size - session->input_pos < length) png_error(png, "file is truncated");
  std::memcpy(out, session->input + session->input_pos, length);
  session->input_pos += length;
}

void PngWriteFn(png_structp png, png_bytep data, size_t length) {
  auto* session = static_cast<PngSession*>(png_get_io_ptr(png));
  session->output.append(reinterpret_cast<const char*>(data), length);
}

void PngFlushFn(png_structp) {}

// Decodes into `image` (sizes and pixels) using `rows` as scratch. Returns false, with
// session->error set, on any failure.
bool RunPngRead(png_structp png, png_infop info, PngSession* session, RgbImage* image,
                std::vector<png_bytep>* rows) {
  if (setjmp(png_jmpbuf(png))) return false;
  png_set_read_fn(png, session, PngReadFn);
  png_set_user_limits(png, kImageMaxSide, kImageMaxSide);
  png_read_info(png, info);

  png_uint_32 width = 0;
  png_uint_32 height = 0;
  int bit_depth = 0;
  int color_type = 0;
  png_get_IHDR(png, info, &width, &height, &bit_depth, &color_type, nullptr, nullptr, nullptr);
  if (static_cast<int64_t>(width) * height > kImageMaxPixels) {
    session->error = absl::StrCat("image size ", width, "x", height, " exceeds the limit of ",
                                  kImageMaxPixels, " pixels");
    return false;
  }
  // Everything to 8-bit RGB: high byte of 16-bit channels, palette expanded, gray replicated,
  // alpha (including palette transparency) dropped.
  if (bit_depth == 16) png_set_strip_16(png);
  if (color_type == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(png);
  if (color_type == PNG_COLOR_TYPE_GRAY && bit_depth < 8) png_set_expand_gray_1_2_4_to_8(png);
  if (color_type == PNG_COLOR_TYPE_GRAY || color_type == PNG_COLOR_TYPE_GRAY_ALPHA) {
    png_set_gray_to_rgb(png);
  }
  png_set_strip_alpha(png);
  png_set_interlace_handling(png);
  png_read_update_info(png, info);
  if (png_get_channels(png, info) != 3 || png_get_bit_depth(png, info) != 8 ||
      png_get_rowbytes(png, info) != static_cast<size_t>(width) * 3) {
    session->error = absl::StrCat("unexpected layout after conversion (color type ", color_type,
                                  ", bit depth ", bit_depth, ")");
    return false;
  }
  image->width = static_cast<int>(width);
  image->height = static_cast<int>(height);
  image->pixels.resize(static_cast<size_t>(width) * height * 3);
  rows->resize(height);
  for (png_uint_32 y = 0; y < height; ++y) {
    (*rows)[y] = image->pixels.data() + static_cast<size_t>(y) * width * 3;
  }
  png_read_image(png, rows->data());
  png_read_end(png, nullptr);
  return true;
}

absl::StatusOr<RgbImage> DecodePng(absl::string_view bytes, absl::string_view name) {
  PngSession session;
  session.input = reinterpret_cast<const unsigned char*>(bytes.data());
  session.input_size = bytes.size();
  png_structp png =
      png_create_read_struct(PNG_LIBPNG_VER_STRING, &session, PngErrorFn, PngWarningFn);
  if (png == nullptr) return absl::ResourceExhaustedError("png_create_read_struct failed");
  png_infop info = png_create_info_struct(png);
  if (info == nullptr) {
    png_destroy_read_struct(&png, nullptr, nullptr);
    return absl::ResourceExhaustedError("png_create_info_struct failed");
  }
  RgbImage image;
  std::vector<png_bytep> rows;
  const bool ok = RunPngRead(png, info, &session, &image, &rows);
  png_destroy_read_struct(&png, &info, nullptr);
  if (!ok) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": corrupt PNG: ", session.error));
  }
  return image;
}

bool RunPngWrite(png_structp png, png_infop info, PngSession* session, const RgbImage& image,
                 std::vector<png_bytep>* rows) {
  if (setjmp(png_jmpbuf(png))) return false;
  png_set_write_fn(png, session, PngWriteFn, PngFlushFn);
  png_set_IHDR(png, info, static_cast<png_uint_32>(image.width),
               static_cast<png_uint_32>(image.height), 8, PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  rows->resize(static_cast<size_t>(image.height));
  for (int y = 0; y < image.height; ++y) {
    // libpng's row type is non-const, but writing only reads the rows.
    (*rows)[y] =
        const_cast<png_bytep>(image.pixels.data() + static_cast<size_t>(y) * image.width * 3);
  }
  png_write_image(png, rows->data());
  png_write_end(png, nullptr);
  return true;
}

// ---- PPM -----------------------------------------------------------------------------------

bool IsPnmSpace(char c) {
  return c == ' ' || c == '\t' || c == '\n' || c == '\v' || c == '\f' || c == '\r';
}

class PnmReader {
 public:
  explicit PnmReader(absl::string_view bytes) : bytes_(bytes) {}

  // Skips whitespace and "#" comments, then reads an unsigned decimal number. Fails on anything
  // else, at end of input, and above `max_value`.
  bool ReadNumber(int64_t max_value, int64_t* value) {
    while (pos_ < bytes_.size()) {
      if (IsPnmSpace(bytes_[pos_])) {
        ++pos_;
      } else if (bytes_[pos_] == '#') {
        while (pos_ < bytes_.size() && bytes_[pos_] != '\n' && bytes_[pos_] != '\r') ++pos_;
      } else {
        break;
      }
    }
    if (pos_ >= bytes_.size() || bytes_[pos_] < '0' || bytes_[pos_] > '9') return false;
    int64_t v = 0;
    while (pos_ < bytes_.size() && bytes_[pos_] >= '0' && bytes_[pos_] <= '9') {
      v = v * 10 + (bytes_[pos_] - '0');
      if (v > max_value) return false;
      ++pos_;
    }
    *value = v;
    return true;
  }

  bool at_end() const { return pos_ >= bytes_.size(); }
  size_t pos() const { return pos_; }
  char peek() const { return bytes_[pos_]; }
  void Advance(size_t n) { pos_ += n; }
  absl::string_view rest() const { return bytes_.substr(pos_); }

 private:
  absl::string_view bytes_;
  size_t pos_ = 0;
};

absl::StatusOr<RgbImage> DecodePpm(absl::string_view bytes, absl::string_view name) {
  const bool binary = bytes[1] == '6';
  PnmReader reader(bytes);
  reader.Advance(2);
  int64_t width = 0;
  int64_t height = 0;
  int64_t maxval = 0;
  constexpr int64_t kNumberLimit = int64_t{1} << 31;
  if (!reader.ReadNumber(kNumberLimit, &width) || !reader.ReadNumber(kNumberLimit, &height) ||
      !reader.ReadNumber(kNumberLimit, &maxval)) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ": bad PPM header (expected width, height and maxval)",
                     reader.at_end() ? ": file is truncated" : ""));
  }
  BLURR_RETURN_IF_ERROR(CheckSize(width, height, name));
  if (maxval < 1 || maxval > 65535) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": bad PPM maxval ", maxval));
  }
  if (maxval > 255) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ": 16-bit PPM (maxval ", maxval, ") is not supported"));
  }
  RgbImage image;
  image.width = static_cast<int>(width);
  image.height = static_cast<int>(height);
  const size_t num_values = static_cast<size_t>(width * height * 3);
  image.pixels.resize(num_values);
  const auto scale = [maxval](int64_t v) {
    return static_cast<uint8_t>(maxval == 255 ? v : (v * 255 + maxval / 2) / maxval);
  };
  if (binary) {
    // Exactly one whitespace byte separates the header from the raster.
    if (reader.at_end() || !IsPnmSpace(reader.peek())) {
      return absl::InvalidArgumentError(
          absl::StrCat(name, reader.at_end() ? ": PPM file is truncated after its header"
                                             : ": PPM header not followed by whitespace"));
    }
    reader.Advance(1);
    const absl::string_view raster = reader.rest();
    if (raster.size() < num_values) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": PPM file is truncated: ", num_values,
                                                     " pixel bytes expected, ", raster.size(),
                                                     " present"));
    }
    for (size_t i = 0; i < num_values; ++i) {
      const auto v = static_cast<unsigned char>(raster[i]);
      if (v > maxval) {
        return absl::InvalidArgumentError(
            absl::StrCat(name, ": PPM sample ", int{v}, " exceeds maxval ", maxval));
      }
      image.pixels[i] = scale(v);
    }
    return image;
  }
  for (size_t i = 0; i < num_values; ++i) {
    int64_t v = 0;
    if (!reader.ReadNumber(maxval, &v)) {
      if (reader.at_end()) {
        return absl::InvalidArgumentError(absl::StrCat(name,
                                                       ": PPM (P3) file is truncated: ", num_values,
                                                       " samples expected, ", i, " present"));
      }
      return absl::InvalidArgumentError(absl::StrCat(
          name, ": bad PPM (P3) sample ", i, " (not a number, or above maxval ", maxval, ")"));
    }
    image.pixels[i] = scale(v);
  }
  return image;
}

// ---- Format detection ----------------------------------------------------------------------

bool StartsWith(absl::string_view bytes, absl::string_view prefix) {
  return bytes.substr(0, prefix.size()) == prefix;
}

}  // namespace

absl::StatusOr<RgbImage> DecodeImage(absl::string_view bytes, absl::string_view name) {
  const absl::string_view png_signature(reinterpret_cast<const char*>(kPngSignature),
                                        sizeof(kPngSignature));
  if (bytes.empty()) return absl::InvalidArgumentError(absl::StrCat(name, ": file is empty"));
  if (StartsWith(bytes, png_signature)) return DecodePng(bytes, name);
  if (bytes.size() < png_signature.size() && StartsWith(png_signature, bytes)) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": PNG file is truncated"));
  }
  if (bytes.size() >= 2 && bytes[0] == 'P' && (bytes[1] == '6' || bytes[1] == '3')) {
    return DecodePpm(bytes, name);
  }
  absl::string_view known;
  if (bytes.size() >= 2 && bytes[0] == 'P' && bytes[1] >= '1' && bytes[1] <= '7') {
    known = "PBM/PGM/PAM (only P6 and P3 PPM are supported)";
  } else if (StartsWith(bytes, "\xFF\xD8\xFF")) {
    known = "JPEG";
  } else if (StartsWith(bytes, "GIF8")) {
    known = "GIF";
  } else if (StartsWith(bytes, "BM")) {
    known = "BMP";
  } else if (StartsWith(bytes, "RIFF") && bytes.substr(8, 4) == "WEBP") {
    known = "WebP";
  }
  if (!known.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ": unsupported image format ", known, "; use PNG or PPM"));
  }
  return absl::InvalidArgumentError(
      absl::StrCat(name, ": unsupported image format (not PNG or PPM)"));
}

absl::StatusOr<RgbImage> ReadImageFile(const std::string& path) {
  BLURR_ASSIGN_OR_RETURN(const std::string bytes, ReadWholeFile(path));
  return DecodeImage(bytes, path);
}

absl::Status WritePpm(const std::string& path, const RgbImage& image) {
  BLURR_RETURN_IF_ERROR(CheckImage(image, path));
  std::string out = absl::StrCat("P6\n", image.width, " ", image.height, "\n255\n");
  out.append(reinterpret_cast<const char*>(image.pixels.data()), image.pixels.size());
  return WriteWholeFile(path, out);
}

absl::Status WritePng(const std::string& path, const RgbImage& image) {
  BLURR_RETURN_IF_ERROR(CheckImage(image, path));
  PngSession session;
  png_structp png =
      png_create_write_struct(PNG_LIBPNG_VER_STRING, &session, PngErrorFn, PngWarningFn);
  if (png == nullptr) return absl::ResourceExhaustedError("png_create_write_struct failed");
  png_infop info = png_create_info_struct(png);
  if (info == nullptr) {
    png_destroy_write_struct(&png, nullptr);
    return absl::ResourceExhaustedError("png_create_info_struct failed");
  }
  std::vector<png_bytep> rows;
  const bool ok = RunPngWrite(png, info, &session, image, &rows);
  png_destroy_write_struct(&png, &info);
  if (!ok) return absl::InternalError(absl::StrCat(path, ": PNG encoding failed: ", session.error));
  return WriteWholeFile(path, session.output);
}

RgbImage MakeSyntheticImage(int width, int height, uint64_t seed) {
  RgbImage image;
  if (width <= 0 || height <= 0) return image;
  image.width = width;
  image.height = height;
  image.pixels.resize(static_cast<size_t>(width) * height * 3);
  Rng rng(seed);
  // Background: three gradients (horizontal, vertical, diagonal) with seed-dependent phases.
  const int phase_r = static_cast<int>(rng.NextU64() % 256);
  const int phase_g = static_cast<int>(rng.NextU64() % 256);
  const int phase_b = static_cast<int>(rng.NextU64() % 256);
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      uint8_t* p = &image.pixels[(static_cast<size_t>(y) * width + x) * 3];
      p[0] = static_cast<uint8_t>((x * 255 / std::max(width - 1, 1) + phase_r) & 255);
      p[1] = static_cast<uint8_t>((y * 255 / std::max(height - 1, 1) + phase_g) & 255);
      p[2] =
          static_cast<uint8_t>(((x + y) * 255 / std::max(width + height - 2, 1) + phase_b) & 255);
    }
  }
  // Shapes: alternately filled rectangles and discs, each up to a third of the image.
  constexpr int kNumShapes = 7;
  for (int s = 0; s < kNumShapes; ++s) {
    const uint8_t color[3] = {static_cast<uint8_t>(rng.NextU64()),
                              static_cast<uint8_t>(rng.NextU64()),
                              static_cast<uint8_t>(rng.NextU64())};
    const int cx = static_cast<int>(rng.NextU64() % static_cast<uint64_t>(width));
    const int cy = static_cast<int>(rng.NextU64() % static_cast<uint64_t>(height));
    const int rx = 1 + static_cast<int>(rng.NextU64() % static_cast<uint64_t>(width / 6 + 1));
    const int ry = 1 + static_cast<int>(rng.NextU64() % static_cast<uint64_t>(height / 6 + 1));
    const bool disc = (s % 2) == 1;
    for (int y = std::max(cy - ry, 0); y <= std::min(cy + ry, height - 1); ++y) {
      for (int x = std::max(cx - rx, 0); x <= std::min(cx + rx, width - 1); ++x) {
        if (disc) {
          // Inside the ellipse (dx/rx)^2 + (dy/ry)^2 <= 1, in integers.
          const int64_t dx = x - cx;
          const int64_t dy = y - cy;
          if (dx * dx * ry * ry + dy * dy * rx * rx > int64_t{rx} * rx * ry * ry) continue;
        }
        uint8_t* p = &image.pixels[(static_cast<size_t>(y) * width + x) * 3];
        p[0] = color[0];
        p[1] = color[1];
        p[2] = color[2];
      }
    }
  }
  return image;
}

}  // namespace blurr

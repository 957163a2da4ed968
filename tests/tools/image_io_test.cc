#include "tools/image_io.h"

#include <png.h>
#include <unistd.h>

#include <csetjmp>
#include <cstdint>
#include <cstdio>
#include <fstream>
#include <iterator>
#include <set>
#include <string>
#include <vector>

#include "engine/core/random.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

using ::testing::HasSubstr;

// Every path handed out is removed when the test program ends.
class TempFiles : public ::testing::Environment {
 public:
  std::string Path(const std::string& name) {
    paths_.push_back(::testing::TempDir() + "blurr_image_io_" + std::to_string(::getpid()) + "_" +
                     name);
    return paths_.back();
  }
  void TearDown() override {
    for (const std::string& path : paths_) std::remove(path.c_str());
  }

 private:
  std::vector<std::string> paths_;
};

TempFiles* const temp_files =
    static_cast<TempFiles*>(::testing::AddGlobalTestEnvironment(new TempFiles));

std::string TempPath(const std::string& name) { return temp_files->Path(name); }

void WriteBytes(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(out.good()) << path;
}

std::string ReadBytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

std::vector<uint8_t> RandomBytes(Rng& rng, size_t n) {
  std::vector<uint8_t> out(n);
  for (uint8_t& b : out) b = static_cast<uint8_t>(rng.NextU64() >> 56);
  return out;
}

// A PNG written directly with libpng, in any colour type / bit depth, to test the conversions.
// `rows` holds packed sample data exactly as stored in the file (16-bit big-endian).
struct RawPng {
  int width = 0;
  int height = 0;
  int color_type = PNG_COLOR_TYPE_RGB;
  int bit_depth = 8;
  bool interlaced = false;
  std::vector<uint8_t> rows;           // height * rowbytes
  std::vector<png_color> palette;      // for PNG_COLOR_TYPE_PALETTE
  std::vector<uint8_t> palette_alpha;  // tRNS for palette images
};

int Channels(int color_type) {
  switch (color_type) {
    case PNG_COLOR_TYPE_GRAY:
      return 1;
    case PNG_COLOR_TYPE_GRAY_ALPHA:
      return 2;
    case PNG_COLOR_TYPE_RGB:
      return 3;
    case PNG_COLOR_TYPE_RGB_ALPHA:
      return 4;
    case PNG_COLOR_TYPE_PALETTE:
      return 1;
  }
  return 0;
}

size_t RowBytes(const RawPng& png) {
  return (static_cast<size_t>(png.width) * Channels(png.color_type) * png.bit_depth + 7) / 8;
}

// Only POD locals here: libpng longjmps back to the setjmp on error.
bool WriteRawPngImpl(FILE* file, const RawPng& raw, std::vector<png_bytep>* row_ptrs) {
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (png == nullptr || info == nullptr) return false;
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    return false;
  }
  png_init_io(png, file);
  png_set_IHDR(png, info, raw.width, raw.height, raw.bit_depth, raw.color_type,
               raw.interlaced ? PNG_INTERLACE_ADAM7 : PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  if (!raw.palette.empty()) {
    png_set_PLTE(png, info, raw.palette.data(), static_cast<int>(raw.palette.size()));
  }
  if (!raw.palette_alpha.empty()) {
    png_set_tRNS(png, info, raw.palette_alpha.data(), static_cast<int>(raw.palette_alpha.size()),
                 nullptr);
  }
  png_write_info(png, info);
  png_write_image(png, row_ptrs->data());
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return true;
}

void WriteRawPng(const std::string& path, RawPng raw) {
  ASSERT_EQ(raw.rows.size(), RowBytes(raw) * raw.height);
  std::vector<png_bytep> row_ptrs(raw.height);
  for (int y = 0; y < raw.height; ++y) row_ptrs[y] = raw.rows.data() + y * RowBytes(raw);
  FILE* file = std::fopen(path.c_str(), "wb");
  ASSERT_NE(file, nullptr) << path;
  const bool ok = WriteRawPngImpl(file, raw, &row_ptrs);
  std::fclose(file);
  ASSERT_TRUE(ok) << "libpng failed writing " << path;
}

absl::StatusOr<RgbImage> WriteAndRead(const std::string& name, const RawPng& raw) {
  const std::string path = TempPath(name);
  WriteRawPng(path, raw);
  auto image = ReadImageFile(path);
  std::remove(path.c_str());
  return image;
}

void ExpectInvalid(const absl::StatusOr<RgbImage>& image, const std::string& substring) {
  ASSERT_FALSE(image.ok());
  EXPECT_EQ(image.status().code(), absl::StatusCode::kInvalidArgument) << image.status();
  EXPECT_THAT(std::string(image.status().message()), HasSubstr(substring));
}

TEST(ImageIoTest, PngRoundTripIsExact) {
  const RgbImage image = MakeSyntheticImage(37, 23, 5);
  const std::string path = TempPath("roundtrip.png");
  ASSERT_TRUE(WritePng(path, image).ok());
  EXPECT_EQ(ReadBytes(path).substr(1, 3), "PNG");
  auto read = ReadImageFile(path);
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_EQ(read->width, 37);
  EXPECT_EQ(read->height, 23);
  EXPECT_EQ(read->pixels, image.pixels);
}

TEST(ImageIoTest, PngRoundTripOfRandomPixels) {
  Rng rng(17);
  RgbImage image;
  image.width = 64;
  image.height = 1;
  image.pixels = RandomBytes(rng, 64 * 3);
  const std::string path = TempPath("random.png");
  ASSERT_TRUE(WritePng(path, image).ok());
  auto read = ReadImageFile(path);
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_EQ(read->pixels, image.pixels);
}

TEST(ImageIoTest, PpmRoundTripIsExact) {
  const RgbImage image = MakeSyntheticImage(31, 17, 8);
  const std::string path = TempPath("roundtrip.ppm");
  ASSERT_TRUE(WritePpm(path, image).ok());
  const std::string bytes = ReadBytes(path);
  const std::string header = "P6\n31 17\n255\n";
  EXPECT_EQ(bytes.substr(0, header.size()), header);
  EXPECT_EQ(bytes.size(), header.size() + 31 * 17 * 3);
  auto read = ReadImageFile(path);
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_EQ(read->width, 31);
  EXPECT_EQ(read->height, 17);
  EXPECT_EQ(read->pixels, image.pixels);
}

TEST(ImageIoTest, FormatComesFromMagicBytesNotTheName) {
  const RgbImage image = MakeSyntheticImage(9, 7, 2);
  const std::string png_named_ppm = TempPath("actually_png.ppm");
  const std::string ppm_named_png = TempPath("actually_ppm.png");
  ASSERT_TRUE(WritePng(png_named_ppm, image).ok());
  ASSERT_TRUE(WritePpm(ppm_named_png, image).ok());
  auto a = ReadImageFile(png_named_ppm);
  auto b = ReadImageFile(ppm_named_png);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->pixels, image.pixels);
  EXPECT_EQ(b->pixels, image.pixels);
}

TEST(ImageIoTest, RgbaPngDropsAlphaWithoutCompositing) {
  Rng rng(1);
  RawPng raw;
  raw.width = 13;
  raw.height = 5;
  raw.color_type = PNG_COLOR_TYPE_RGB_ALPHA;
  raw.rows = RandomBytes(rng, 13 * 5 * 4);
  for (size_t i = 3; i < raw.rows.size(); i += 4 * 3) raw.rows[i] = 0;  // some fully transparent
  auto image = WriteAndRead("rgba.png", raw);
  ASSERT_TRUE(image.ok()) << image.status();
  ASSERT_EQ(image->pixels.size(), 13u * 5 * 3);
  for (size_t p = 0; p < 13 * 5; ++p) {
    for (int c = 0; c < 3; ++c) ASSERT_EQ(image->pixels[p * 3 + c], raw.rows[p * 4 + c]) << p;
  }
}

TEST(ImageIoTest, GrayPngIsReplicatedToRgb) {
  Rng rng(2);
  RawPng raw;
  raw.width = 11;
  raw.height = 6;
  raw.color_type = PNG_COLOR_TYPE_GRAY;
  raw.rows = RandomBytes(rng, 11 * 6);
  auto image = WriteAndRead("gray.png", raw);
  ASSERT_TRUE(image.ok()) << image.status();
  ASSERT_EQ(image->pixels.size(), 11u * 6 * 3);
  for (size_t p = 0; p < 11 * 6; ++p) {
    for (int c = 0; c < 3; ++c) ASSERT_EQ(image->pixels[p * 3 + c], raw.rows[p]) << p;
  }
}

TEST(ImageIoTest, GrayAlphaPngDropsAlpha) {
  Rng rng(3);
  RawPng raw;
  raw.width = 7;
  raw.height = 4;
  raw.color_type = PNG_COLOR_TYPE_GRAY_ALPHA;
  raw.rows = RandomBytes(rng, 7 * 4 * 2);
  auto image = WriteAndRead("gray_alpha.png", raw);
  ASSERT_TRUE(image.ok()) << image.status();
  for (size_t p = 0; p < 7 * 4; ++p) {
    for (int c = 0; c < 3; ++c) ASSERT_EQ(image->pixels[p * 3 + c], raw.rows[p * 2]) << p;
  }
}

TEST(ImageIoTest, FourBitGrayIsScaledTo8Bit) {
  RawPng raw;
  raw.width = 16;
  raw.height = 2;
  raw.color_type = PNG_COLOR_TYPE_GRAY;
  raw.bit_depth = 4;
  // Row 0: levels 0..15; row 1: 15..0. Two pixels per byte, high nibble first.
  for (int y = 0; y < 2; ++y) {
    for (int x = 0; x < 16; x += 2) {
      const int a = y == 0 ? x : 15 - x;
      const int b = y == 0 ? x + 1 : 14 - x;
      raw.rows.push_back(static_cast<uint8_t>(a << 4 | b));
    }
  }
  auto image = WriteAndRead("gray4.png", raw);
  ASSERT_TRUE(image.ok()) << image.status();
  for (int y = 0; y < 2; ++y) {
    for (int x = 0; x < 16; ++x) {
      const int level = y == 0 ? x : 15 - x;
      EXPECT_EQ(image->pixels[(y * 16 + x) * 3 + 1], level * 17) << x << "," << y;
    }
  }
}

TEST(ImageIoTest, SixteenBitPngKeepsTheHighByte) {
  Rng rng(4);
  RawPng rgb;
  rgb.width = 9;
  rgb.height = 3;
  rgb.color_type = PNG_COLOR_TYPE_RGB;
  rgb.bit_depth = 16;
  rgb.rows = RandomBytes(rng, 9 * 3 * 3 * 2);
  rgb.rows[0] = 0x12;  // 0x12FF: high byte 0x12, rounding would give 0x13
  rgb.rows[1] = 0xFF;
  auto image = WriteAndRead("rgb16.png", rgb);
  ASSERT_TRUE(image.ok()) << image.status();
  ASSERT_EQ(image->pixels.size(), 9u * 3 * 3);
  for (size_t i = 0; i < image->pixels.size(); ++i) {
    ASSERT_EQ(image->pixels[i], rgb.rows[i * 2]) << i;  // big-endian: high byte first
  }
  EXPECT_EQ(image->pixels[0], 0x12);

  RawPng gray;
  gray.width = 5;
  gray.height = 5;
  gray.color_type = PNG_COLOR_TYPE_GRAY;
  gray.bit_depth = 16;
  gray.rows = RandomBytes(rng, 5 * 5 * 2);
  auto gray_image = WriteAndRead("gray16.png", gray);
  ASSERT_TRUE(gray_image.ok()) << gray_image.status();
  for (size_t p = 0; p < 25; ++p) {
    for (int c = 0; c < 3; ++c) ASSERT_EQ(gray_image->pixels[p * 3 + c], gray.rows[p * 2]) << p;
  }

  RawPng rgba;
  rgba.width = 4;
  rgba.height = 4;
  rgba.color_type = PNG_COLOR_TYPE_RGB_ALPHA;
  rgba.bit_depth = 16;
  rgba.rows = RandomBytes(rng, 4 * 4 * 4 * 2);
  auto rgba_image = WriteAndRead("rgba16.png", rgba);
  ASSERT_TRUE(rgba_image.ok()) << rgba_image.status();
  for (size_t p = 0; p < 16; ++p) {
    for (int c = 0; c < 3; ++c) {
      ASSERT_EQ(rgba_image->pixels[p * 3 + c], rgba.rows[(p * 4 + c) * 2]) << p;
    }
  }
}

TEST(ImageIoTest, PalettePngIsExpandedAndTransparencyDropped) {
  Rng rng(5);
  RawPng raw;
  raw.width = 10;
  raw.height = 3;
  raw.color_type = PNG_COLOR_TYPE_PALETTE;
  raw.palette = {{200, 10, 30}, {0, 255, 0}, {1, 2, 3}, {90, 80, 70}, {255, 255, 255}};
  for (int i = 0; i < 30; ++i) raw.rows.push_back(static_cast<uint8_t>(rng.NextU64() % 5));
  for (const bool with_trns : {false, true}) {
    if (with_trns) raw.palette_alpha = {0, 128, 255, 7};
    auto image = WriteAndRead(with_trns ? "palette_trns.png" : "palette.png", raw);
    ASSERT_TRUE(image.ok()) << image.status();
    ASSERT_EQ(image->pixels.size(), 30u * 3);
    for (size_t p = 0; p < 30; ++p) {
      const png_color& c = raw.palette[raw.rows[p]];
      ASSERT_EQ(image->pixels[p * 3 + 0], c.red) << p;
      ASSERT_EQ(image->pixels[p * 3 + 1], c.green) << p;
      ASSERT_EQ(image->pixels[p * 3 + 2], c.blue) << p;
    }
  }
}

TEST(ImageIoTest, InterlacedPngIsDeinterlaced) {
  Rng rng(6);
  RawPng raw;
  raw.width = 19;
  raw.height = 11;
  raw.color_type = PNG_COLOR_TYPE_RGB;
  raw.interlaced = true;
  raw.rows = RandomBytes(rng, 19 * 11 * 3);
  auto image = WriteAndRead("interlaced.png", raw);
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(image->pixels, raw.rows);
}

TEST(ImageIoTest, TruncatedPngIsAnErrorAtEveryLength) {
  const RgbImage image = MakeSyntheticImage(40, 30, 9);
  const std::string path = TempPath("full.png");
  ASSERT_TRUE(WritePng(path, image).ok());
  const std::string bytes = ReadBytes(path);
  ASSERT_GT(bytes.size(), 100u);
  const std::string cut_path = TempPath("cut.png");
  // Inside the signature, inside IHDR, inside IDAT, and inside IEND.
  for (size_t len : {size_t{4}, size_t{8}, size_t{12}, size_t{20}, size_t{40}, bytes.size() / 2,
                     bytes.size() - 20, bytes.size() - 1}) {
    WriteBytes(cut_path, bytes.substr(0, len));
    auto read = ReadImageFile(cut_path);
    ASSERT_FALSE(read.ok()) << "length " << len;
    EXPECT_EQ(read.status().code(), absl::StatusCode::kInvalidArgument) << read.status();
    EXPECT_THAT(std::string(read.status().message()), HasSubstr("PNG")) << len;
  }
  WriteBytes(cut_path, bytes.substr(0, bytes.size() / 2));
  EXPECT_THAT(std::string(ReadImageFile(cut_path).status().message()), HasSubstr("truncated"));
}

TEST(ImageIoTest, CorruptPngIsAnError) {
  const RgbImage image = MakeSyntheticImage(40, 30, 10);
  const std::string path = TempPath("corrupt.png");
  ASSERT_TRUE(WritePng(path, image).ok());
  const std::string good = ReadBytes(path);
  // Byte 20 is inside IHDR's data (its CRC then fails); the middle byte is inside IDAT.
  for (size_t offset : {size_t{20}, good.size() / 2}) {
    std::string bad = good;
    bad[offset] = static_cast<char>(bad[offset] ^ 0x5A);
    WriteBytes(path, bad);
    ExpectInvalid(ReadImageFile(path), "corrupt PNG");
  }
  // A valid signature followed by garbage.
  Rng rng(12);
  const std::vector<uint8_t> noise = RandomBytes(rng, 500);
  WriteBytes(path, good.substr(0, 8) + std::string(noise.begin(), noise.end()));
  ExpectInvalid(ReadImageFile(path), "corrupt PNG");
}

// Random damage to valid files must give either an image of the right shape or an error, never
// a crash (run under ASan to see stray reads too).
TEST(ImageIoTest, RandomlyDamagedFilesNeverCrash) {
  const RgbImage image = MakeSyntheticImage(24, 16, 21);
  const std::string png_path = TempPath("damage_src.png");
  const std::string ppm_path = TempPath("damage_src.ppm");
  ASSERT_TRUE(WritePng(png_path, image).ok());
  ASSERT_TRUE(WritePpm(ppm_path, image).ok());
  const std::string sources[] = {ReadBytes(png_path), ReadBytes(ppm_path)};
  const std::string path = TempPath("damaged.bin");
  Rng rng(77);
  int errors = 0;
  for (int trial = 0; trial < 400; ++trial) {
    std::string bytes = sources[trial % 2];
    const int flips = 1 + static_cast<int>(rng.NextU64() % 4);
    for (int f = 0; f < flips; ++f) {
      bytes[rng.NextU64() % bytes.size()] = static_cast<char>(rng.NextU64());
    }
    if (rng.NextU64() % 3 == 0) bytes.resize(rng.NextU64() % bytes.size());
    WriteBytes(path, bytes);
    auto read = ReadImageFile(path);
    if (read.ok()) {
      ASSERT_EQ(read->pixels.size(), static_cast<size_t>(read->width) * read->height * 3);
    } else {
      ++errors;
    }
  }
  EXPECT_GT(errors, 100);
}

TEST(ImageIoTest, GarbageAndUnsupportedFilesAreErrors) {
  const std::string path = TempPath("garbage.bin");
  Rng rng(13);
  for (int trial = 0; trial < 20; ++trial) {
    std::vector<uint8_t> noise = RandomBytes(rng, 1 + rng.NextU64() % 300);
    if (noise[0] == 0x89 || noise[0] == 'P') noise[0] = 'x';
    WriteBytes(path, std::string(noise.begin(), noise.end()));
    ExpectInvalid(ReadImageFile(path), "unsupported image format");
  }
  WriteBytes(path, "");
  ExpectInvalid(ReadImageFile(path), "empty");
  WriteBytes(path, std::string("\xFF\xD8\xFF\xE0 jfif..."));
  ExpectInvalid(ReadImageFile(path), "JPEG");
  WriteBytes(path, "P5\n2 2\n255\nabcd");
  ExpectInvalid(ReadImageFile(path), "P6 and P3");
  WriteBytes(path, "hello, world\n");
  ExpectInvalid(ReadImageFile(path), "not PNG or PPM");
}

TEST(ImageIoTest, ParsesAsciiP3) {
  const std::string path = TempPath("ascii.ppm");
  WriteBytes(path,
             "P3\n# a comment\n3 2 # trailing comment\n255\n"
             "255 0 0   0 255 0   0 0 255\n"
             "10 20 30\t40 50 60\n70 80 90\n");
  auto image = ReadImageFile(path);
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(image->width, 3);
  EXPECT_EQ(image->height, 2);
  EXPECT_EQ(image->pixels, (std::vector<uint8_t>{255, 0, 0, 0, 255, 0, 0, 0, 255, 10, 20, 30, 40,
                                                 50, 60, 70, 80, 90}));
}

TEST(ImageIoTest, SmallMaxvalIsRescaled) {
  const std::string path = TempPath("maxval.ppm");
  WriteBytes(path, "P3 2 1 10\n0 3 10 7 1 9\n");
  auto ascii = ReadImageFile(path);
  ASSERT_TRUE(ascii.ok()) << ascii.status();
  // v * 255 / 10 rounded to nearest, halves up: 76.5 -> 77, 178.5 -> 179, 25.5 -> 26.
  EXPECT_EQ(ascii->pixels, (std::vector<uint8_t>{0, 77, 255, 179, 26, 230}));
  WriteBytes(path, std::string("P6\n# binary\n2 1\n10\n\x00\x03\x0a\x07\x01\x09", 25));
  auto binary = ReadImageFile(path);
  ASSERT_TRUE(binary.ok()) << binary.status();
  EXPECT_EQ(binary->pixels, ascii->pixels);
}

TEST(ImageIoTest, BadPpmFilesAreErrors) {
  const std::string path = TempPath("bad.ppm");
  WriteBytes(path, "P6\n4 4\n255\n" + std::string(4 * 4 * 3 - 1, 'x'));
  ExpectInvalid(ReadImageFile(path), "truncated");
  WriteBytes(path, "P6\n4 4\n255");
  ExpectInvalid(ReadImageFile(path), "truncated");
  WriteBytes(path, "P6\n4 4");
  ExpectInvalid(ReadImageFile(path), "truncated");
  WriteBytes(path, "P3\n2 2\n255\n1 2 3 4 5 6\n");
  ExpectInvalid(ReadImageFile(path), "truncated");
  WriteBytes(path, "P3\n1 1\n100\n1 200 3\n");
  ExpectInvalid(ReadImageFile(path), "maxval");
  WriteBytes(path, "P3\n1 1\n255\n1 x 3\n");
  ExpectInvalid(ReadImageFile(path), "bad PPM (P3) sample");
  WriteBytes(path, std::string("P6\n1 1\n10\n\x01\x0b\x02"));
  ExpectInvalid(ReadImageFile(path), "exceeds maxval");
  WriteBytes(path, "P6\n1 1\n65535\n123456");
  ExpectInvalid(ReadImageFile(path), "16-bit");
  WriteBytes(path, "P6\n1 1\n0\nabc");
  ExpectInvalid(ReadImageFile(path), "maxval");
  WriteBytes(path, "P6\n-3 2\n255\n");
  ExpectInvalid(ReadImageFile(path), "bad PPM header");
  WriteBytes(path, "P6\n0 2\n255\n");
  ExpectInvalid(ReadImageFile(path), "empty");
  // A header claiming a huge image is refused before anything is allocated.
  WriteBytes(path, "P6\n100000 100000\n255\nxyz");
  ExpectInvalid(ReadImageFile(path), "exceeds the limit");
  WriteBytes(path, "P6\n99999999999999999999 2\n255\n");
  ExpectInvalid(ReadImageFile(path), "bad PPM header");
}

TEST(ImageIoTest, MissingFileIsNotFound) {
  auto image = ReadImageFile("/nonexistent/dir/blurr_image.png");
  ASSERT_FALSE(image.ok());
  EXPECT_EQ(image.status().code(), absl::StatusCode::kNotFound) << image.status();
  EXPECT_THAT(std::string(image.status().message()), HasSubstr("/nonexistent/dir/blurr_image.png"));
  auto dir = ReadImageFile(::testing::TempDir());
  EXPECT_FALSE(dir.ok());
}

TEST(ImageIoTest, WritingBadImagesOrPathsFails) {
  RgbImage bad;
  bad.width = 4;
  bad.height = 4;
  bad.pixels.resize(4 * 4 * 3 - 1);
  EXPECT_EQ(WritePng(TempPath("bad.png"), bad).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(WritePpm(TempPath("bad.ppm"), bad).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(WritePng(TempPath("empty.png"), RgbImage{}).code(), absl::StatusCode::kInvalidArgument);
  const RgbImage good = MakeSyntheticImage(4, 4, 1);
  EXPECT_FALSE(WritePng("/nonexistent/dir/out.png", good).ok());
  EXPECT_FALSE(WritePpm("/nonexistent/dir/out.ppm", good).ok());
}

TEST(ImageIoTest, SyntheticImageIsDeterministicAndNonTrivial) {
  const RgbImage a = MakeSyntheticImage(96, 64, 42);
  const RgbImage b = MakeSyntheticImage(96, 64, 42);
  const RgbImage c = MakeSyntheticImage(96, 64, 43);
  EXPECT_EQ(a.width, 96);
  EXPECT_EQ(a.height, 64);
  ASSERT_EQ(a.pixels.size(), 96u * 64 * 3);
  EXPECT_EQ(a.pixels, b.pixels);
  EXPECT_NE(a.pixels, c.pixels);
  std::set<uint32_t> colors;
  for (size_t p = 0; p < 96 * 64; ++p) {
    colors.insert(uint32_t{a.pixels[p * 3]} << 16 | uint32_t{a.pixels[p * 3 + 1]} << 8 |
                  a.pixels[p * 3 + 2]);
  }
  EXPECT_GT(colors.size(), 500u);
  // Pinned: the pattern must not change silently between platforms or releases (FNV-1a).
  uint64_t hash = 1469598103934665603ull;
  for (uint8_t v : a.pixels) hash = (hash ^ v) * 1099511628211ull;
  EXPECT_EQ(hash, 6354809263669986648ull);
  EXPECT_TRUE(MakeSyntheticImage(0, 10, 1).pixels.empty());
  EXPECT_TRUE(MakeSyntheticImage(10, -1, 1).pixels.empty());
  EXPECT_EQ(MakeSyntheticImage(1, 1, 7).pixels.size(), 3u);
}

}  // namespace
}  // namespace blurr

#include "engine/core/random.h"

#include <cmath>

namespace blurr {
namespace {

uint64_t SplitMix64(uint64_t& state) {
  uint64_t z = (state += 0x9e3779b97f4a7c15ull);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}

uint64_t Rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

}  // namespace

Rng::Rng(uint64_t seed) {
  uint64_t state = seed;
  for (uint64_t& s : s_) s = SplitMix64(state);
}

uint64_t Rng::NextU64() {
  const uint64_t result = Rotl(s_[1] * 5, 7) * 9;
  const uint64_t t = s_[1] << 17;
  s_[2] ^= s_[0];
  s_[3] ^= s_[1];
  s_[1] ^= s_[2];
  s_[0] ^= s_[3];
  s_[2] ^= t;
  s_[3] = Rotl(s_[3], 45);
  return result;
}

float Rng::Uniform() { return static_cast<float>(NextU64() >> 40) * 0x1p-24f; }

float Rng::Normal() {
  if (has_spare_) {
    has_spare_ = false;
    return static_cast<float>(spare_);
  }
  // u1 in (0, 1] so the log is finite.
  const double u1 = (static_cast<double>(NextU64() >> 11) + 1.0) * 0x1p-53;
  const double u2 = static_cast<double>(NextU64() >> 11) * 0x1p-53;
  const double r = std::sqrt(-2.0 * std::log(u1));
  const double theta = 2.0 * 3.14159265358979323846 * u2;
  spare_ = r * std::sin(theta);
  has_spare_ = true;
  return static_cast<float>(r * std::cos(theta));
}

void Rng::FillNormal(float* out, size_t n, float stddev) {
  for (size_t i = 0; i < n; ++i) out[i] = Normal() * stddev;
}

uint64_t DeriveSeed(uint64_t seed, const char* stream, size_t stream_len) {
  // FNV-1a over the stream name, mixed with the seed.
  uint64_t h = 0xcbf29ce484222325ull;
  for (size_t i = 0; i < stream_len; ++i) {
    h ^= static_cast<unsigned char>(stream[i]);
    h *= 0x100000001b3ull;
  }
  uint64_t state = seed ^ h;
  return SplitMix64(state);
}

}  // namespace blurr

// Deterministic random numbers, identical on every platform and compiler (no <random>
// distributions, whose output is implementation-defined). Used for synthetic weights and for the
// flow-matching noise of each episode, so a seed reproduces a chunk bit for bit.
#pragma once

#include <cstddef>
#include <cstdint>

namespace blurr {

// xoshiro256** seeded through SplitMix64.
class Rng {
 public:
  explicit Rng(uint64_t seed);

  uint64_t NextU64();
  // Uniform in [0, 1) with 24 random bits.
  float Uniform();
  // Standard normal (Box-Muller, computed in double).
  float Normal();
  // Fills `out[0..n)` with Normal() * stddev.
  void FillNormal(float* out, size_t n, float stddev);

 private:
  uint64_t s_[4];
  bool has_spare_ = false;
  double spare_ = 0.0;
};

// A seed derived from a base seed and a stream name, so independent streams (one per weight
// tensor, say) do not depend on the order they are drawn in.
uint64_t DeriveSeed(uint64_t seed, const char* stream, size_t stream_len);

}  // namespace blurr

// CPU reference kernels. Simple loops, written to be obviously right rather than fast; the heavy
// lifting is delegated to OpenBLAS sgemm (GEMMs, patch embedding), which threads itself. Row loops
// that are worth it are split over std::thread by ParallelFor; every row is computed by exactly
// one thread in a fixed order, so results are deterministic.
#include "engine/backend/cpu/cpu_kernels.h"

#include <cblas.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <numbers>
#include <system_error>
#include <thread>
#include <vector>

namespace blurr::cpu {
namespace {

// Below this much work per thread, starting a thread costs more than it saves.
constexpr int64_t kMinWorkPerThread = int64_t{1} << 16;
constexpr int kMaxThreads = 16;

inline float GeluTanh(float x) {
  constexpr float kSqrt2OverPi = 0.7978845608028654f;  // sqrt(2/pi)
  return 0.5f * x * (1.0f + std::tanh(kSqrt2OverPi * (x + 0.044715f * x * x * x)));
}

inline float Silu(float x) { return x / (1.0f + std::exp(-x)); }

blasint Blas(int64_t v) { return static_cast<blasint>(v); }

// a·b over n floats with eight interleaved partial sums combined in a fixed order: vectorizable,
// yet the same bits for the same inputs wherever it runs.
inline float Dot(const float* a, const float* b, int64_t n) {
  float partial[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    for (int l = 0; l < 8; ++l) partial[l] += a[i + l] * b[i + l];
  }
  float tail = 0.0f;
  for (; i < n; ++i) tail += a[i] * b[i];
  return ((partial[0] + partial[1]) + (partial[2] + partial[3])) +
         ((partial[4] + partial[5]) + (partial[6] + partial[7])) + tail;
}

}  // namespace

void ParallelFor(int64_t n, int64_t cost_per_item, const std::function<void(int64_t, int64_t)>& fn) {
  if (n <= 0) return;
  const int64_t hardware = std::max<int64_t>(1, std::thread::hardware_concurrency());
  const int64_t by_work = std::max<int64_t>(1, n * std::max<int64_t>(1, cost_per_item) / kMinWorkPerThread);
  const int64_t threads = std::min({hardware, int64_t{kMaxThreads}, n, by_work});
  if (threads <= 1) {
    fn(0, n);
    return;
  }
  const int64_t chunk = (n + threads - 1) / threads;
  std::vector<std::thread> pool;
  pool.reserve(static_cast<size_t>(threads - 1));
  int64_t begin = chunk;  // this thread takes [0, chunk)
  for (; begin < n; begin += chunk) {
    const int64_t end = std::min(n, begin + chunk);
    try {
      pool.emplace_back(fn, begin, end);
    } catch (const std::system_error&) {
      break;  // no more threads: the rest runs inline below
    }
  }
  fn(0, std::min(n, chunk));
  for (; begin < n; begin += chunk) fn(begin, std::min(n, begin + chunk));
  for (std::thread& thread : pool) thread.join();
}

void Gemm(const float* x, const float* w, const float* bias, int64_t m, int64_t n, int64_t k, GemmEpilogue epilogue,
          GemmOutput output, float* y) {
  if (m == 0 || n == 0) return;
  // Bias goes into y first so sgemm can add the product onto it (beta = 1).
  float beta = 1.0f;
  if (output == GemmOutput::kOverwrite) {
    if (bias != nullptr) {
      for (int64_t i = 0; i < m; ++i) std::memcpy(y + i * n, bias, static_cast<size_t>(n) * sizeof(float));
    } else {
      beta = 0.0f;
      if (k == 0) std::fill(y, y + m * n, 0.0f);
    }
  } else if (bias != nullptr) {
    for (int64_t i = 0; i < m; ++i) {
      for (int64_t j = 0; j < n; ++j) y[i * n + j] += bias[j];
    }
  }
  if (k > 0) {
    cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, Blas(m), Blas(n), Blas(k), 1.0f, x, Blas(k), w, Blas(k), beta,
                y, Blas(n));
  }
  switch (epilogue) {
    case GemmEpilogue::kNone:
      return;
    case GemmEpilogue::kGeluTanh:
      ParallelFor(m, n * 16, [&](int64_t begin, int64_t end) {
        for (int64_t i = begin * n; i < end * n; ++i) y[i] = GeluTanh(y[i]);
      });
      return;
    case GemmEpilogue::kSilu:
      ParallelFor(m, n * 16, [&](int64_t begin, int64_t end) {
        for (int64_t i = begin * n; i < end * n; ++i) y[i] = Silu(y[i]);
      });
      return;
    case GemmEpilogue::kGeluTanhGate:  // not elementwise: the backend runs Gemm kNone + GeluTanhGate
      return;
  }
}

void RmsNorm(const float* x, const float* w, float eps, int64_t m, int64_t c, float* out) {
  ParallelFor(m, c * 4, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* xi = x + i * c;
      float* oi = out + i * c;
      double sum_sq = 0.0;
      for (int64_t j = 0; j < c; ++j) sum_sq += static_cast<double>(xi[j]) * xi[j];
      const double inv_rms = 1.0 / std::sqrt(sum_sq / static_cast<double>(c) + eps);
      for (int64_t j = 0; j < c; ++j) oi[j] = static_cast<float>(xi[j] * inv_rms * (1.0 + w[j]));
    }
  });
}

void LayerNorm(const float* x, const float* w, const float* b, float eps, int64_t m, int64_t c, float* out) {
  ParallelFor(m, c * 6, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* xi = x + i * c;
      float* oi = out + i * c;
      double sum = 0.0;
      for (int64_t j = 0; j < c; ++j) sum += xi[j];
      const double mean = sum / static_cast<double>(c);
      double sum_sq = 0.0;  // two passes: no cancellation for inputs with a large mean
      for (int64_t j = 0; j < c; ++j) sum_sq += (xi[j] - mean) * (xi[j] - mean);
      const double inv_std = 1.0 / std::sqrt(sum_sq / static_cast<double>(c) + eps);
      for (int64_t j = 0; j < c; ++j) oi[j] = static_cast<float>((xi[j] - mean) * inv_std * w[j] + b[j]);
    }
  });
}

void Add(const float* a, const float* b, int64_t m, int64_t c, int64_t b_rows, float* out) {
  const int64_t b_stride = b_rows == 1 ? 0 : c;
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t j = 0; j < c; ++j) out[i * c + j] = a[i * c + j] + b[i * b_stride + j];
  }
}

namespace {

// timescale_i = max_wavelength^(2i/HD), in double.
std::vector<double> RopeTimescales(int head_dim, float max_wavelength) {
  const int64_t half = head_dim / 2;
  std::vector<double> timescale(static_cast<size_t>(half));
  for (int64_t i = 0; i < half; ++i) {
    timescale[i] = std::pow(static_cast<double>(max_wavelength), 2.0 * static_cast<double>(i) / head_dim);
  }
  return timescale;
}

}  // namespace

void RopeTable(const int32_t* positions, int64_t t, int head_dim, float max_wavelength, double* table) {
  const int64_t half = head_dim / 2;
  const std::vector<double> timescale = RopeTimescales(head_dim, max_wavelength);
  for (int64_t r = 0; r < t; ++r) {
    for (int64_t i = 0; i < half; ++i) {
      const double angle = static_cast<double>(positions[r]) / timescale[i];
      table[(r * half + i) * 2] = std::cos(angle);
      table[(r * half + i) * 2 + 1] = std::sin(angle);
    }
  }
}

void SplitQkvRope(const float* qkv, const int32_t* positions, const double* table, int64_t t, int num_heads,
                  int num_kv_heads, int head_dim, float max_wavelength, float* q, float* k, float* v,
                  const int32_t* kv_rows) {
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  const int64_t row_width = q_width + 2 * kv_width;
  const int64_t half = head_dim / 2;
  // angle_i = pos / timescale_i, all in double (or the table's rotations, computed the same way).
  const std::vector<double> timescale =
      positions != nullptr && table == nullptr ? RopeTimescales(head_dim, max_wavelength) : std::vector<double>();
  ParallelFor(t, row_width * 4, [&](int64_t begin, int64_t end) {
    std::vector<double> cos_a(static_cast<size_t>(half)), sin_a(static_cast<size_t>(half));
    for (int64_t r = begin; r < end; ++r) {
      const float* src = qkv + r * row_width;
      float* q_row = q + r * q_width;
      const int64_t kr = kv_rows != nullptr ? kv_rows[r] : r;
      float* k_row = k + kr * kv_width;
      std::memcpy(v + kr * kv_width, src + q_width + kv_width, static_cast<size_t>(kv_width) * sizeof(float));
      if (positions == nullptr && table == nullptr) {
        std::memcpy(q_row, src, static_cast<size_t>(q_width) * sizeof(float));
        std::memcpy(k_row, src + q_width, static_cast<size_t>(kv_width) * sizeof(float));
        continue;
      }
      for (int64_t i = 0; i < half; ++i) {
        if (table != nullptr) {
          cos_a[i] = table[(r * half + i) * 2];
          sin_a[i] = table[(r * half + i) * 2 + 1];
        } else {
          const double angle = static_cast<double>(positions[r]) / timescale[i];
          cos_a[i] = std::cos(angle);
          sin_a[i] = std::sin(angle);
        }
      }
      // x = [x1 | x2] -> [x1·cos − x2·sin | x2·cos + x1·sin], per head.
      const auto rotate = [&](const float* head_src, float* head_dst) {
        for (int64_t i = 0; i < half; ++i) {
          const double x1 = head_src[i];
          const double x2 = head_src[i + half];
          head_dst[i] = static_cast<float>(x1 * cos_a[i] - x2 * sin_a[i]);
          head_dst[i + half] = static_cast<float>(x2 * cos_a[i] + x1 * sin_a[i]);
        }
      };
      for (int h = 0; h < num_heads; ++h) rotate(src + h * head_dim, q_row + h * head_dim);
      for (int h = 0; h < num_kv_heads; ++h) rotate(src + q_width + h * head_dim, k_row + h * head_dim);
    }
  });
}

void GeluTanhGate(const float* gate_up, int64_t m, int64_t f, float* out) {
  ParallelFor(m, f * 16, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* gate = gate_up + i * 2 * f;
      const float* up = gate + f;
      for (int64_t j = 0; j < f; ++j) out[i * f + j] = GeluTanh(gate[j]) * up[j];
    }
  });
}

void Activation(const float* x, int64_t n, GemmEpilogue act, float* out) {
  switch (act) {
    case GemmEpilogue::kNone:
      if (out != x) std::memmove(out, x, static_cast<size_t>(n) * sizeof(float));
      return;
    case GemmEpilogue::kGeluTanh:
      ParallelFor(n, 16, [&](int64_t begin, int64_t end) {
        for (int64_t i = begin; i < end; ++i) out[i] = GeluTanh(x[i]);
      });
      return;
    case GemmEpilogue::kSilu:
      ParallelFor(n, 16, [&](int64_t begin, int64_t end) {
        for (int64_t i = begin; i < end; ++i) out[i] = Silu(x[i]);
      });
      return;
    case GemmEpilogue::kGeluTanhGate:  // not elementwise: rejected by the backend
      return;
  }
}

void Softmax(const float* x, int64_t rows, int64_t n, float* out) {
  ParallelFor(rows, n * 8, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* xi = x + i * n;
      float* oi = out + i * n;
      float max = -std::numeric_limits<float>::infinity();
      for (int64_t j = 0; j < n; ++j) max = std::max(max, xi[j]);
      if (max == -std::numeric_limits<float>::infinity()) {
        std::fill(oi, oi + n, 0.0f);
        continue;
      }
      double sum = 0.0;
      for (int64_t j = 0; j < n; ++j) {
        oi[j] = std::exp(xi[j] - max);
        sum += oi[j];
      }
      const float inv = static_cast<float>(1.0 / sum);
      for (int64_t j = 0; j < n; ++j) oi[j] *= inv;
    }
  });
}

void Attention(const float* q, const float* k, const float* v, const int32_t* kv_len, const uint8_t* key_valid,
               int64_t tq, int64_t tk, int num_heads, int num_kv_heads, int head_dim, float scale, float* out) {
  const int64_t q_stride = int64_t{num_heads} * head_dim;
  const int64_t kv_stride = int64_t{num_kv_heads} * head_dim;
  const int group = num_heads / num_kv_heads;
  // One query row at a time, all heads together (a key row is loaded once for its query heads).
  // Only visible keys are ever read, in increasing order, so a row's result depends on nothing but
  // its own query and the keys it sees: not on Tq, Tk, other rows, the thread split, or the
  // contents (even NaN) of masked keys.
  ParallelFor(tq, int64_t{num_heads} * tk * head_dim * 4, [&](int64_t begin, int64_t end) {
    std::vector<float> scores(static_cast<size_t>(int64_t{num_heads} * tk));  // [NH, Tk] of one row
    std::vector<float> acc(static_cast<size_t>(q_stride));
    for (int64_t i = begin; i < end; ++i) {
      const float* q_row = q + i * q_stride;
      float* out_row = out + i * q_stride;
      const int64_t n = kv_len[i];
      const auto visible = [&](int64_t j) { return key_valid == nullptr || key_valid[j] != 0; };
      bool any = false;
      for (int64_t j = 0; j < n; ++j) {
        if (!visible(j)) continue;
        any = true;
        for (int g = 0; g < num_kv_heads; ++g) {
          const float* k_row = k + j * kv_stride + int64_t{g} * head_dim;
          for (int h = g * group; h < (g + 1) * group; ++h) {
            scores[h * tk + j] = scale * Dot(q_row + int64_t{h} * head_dim, k_row, head_dim);
          }
        }
      }
      if (!any) {
        std::fill(out_row, out_row + q_stride, 0.0f);
        continue;
      }
      // Softmax over the visible keys of each head: probabilities overwrite the scores.
      for (int h = 0; h < num_heads; ++h) {
        float* s = scores.data() + h * tk;
        float max = -std::numeric_limits<float>::infinity();
        for (int64_t j = 0; j < n; ++j) {
          if (visible(j)) max = std::max(max, s[j]);
        }
        double sum = 0.0;
        for (int64_t j = 0; j < n; ++j) {
          if (!visible(j)) continue;
          s[j] = std::exp(s[j] - max);
          sum += s[j];
        }
        const float inv = static_cast<float>(1.0 / sum);
        for (int64_t j = 0; j < n; ++j) {
          if (visible(j)) s[j] *= inv;
        }
      }
      // out = P·V, accumulated over the visible keys in order.
      std::fill(acc.begin(), acc.end(), 0.0f);
      for (int64_t j = 0; j < n; ++j) {
        if (!visible(j)) continue;
        for (int g = 0; g < num_kv_heads; ++g) {
          const float* v_row = v + j * kv_stride + int64_t{g} * head_dim;
          for (int h = g * group; h < (g + 1) * group; ++h) {
            const float p = scores[h * tk + j];
            float* a = acc.data() + int64_t{h} * head_dim;
            for (int d = 0; d < head_dim; ++d) a[d] += p * v_row[d];
          }
        }
      }
      std::memcpy(out_row, acc.data(), static_cast<size_t>(q_stride) * sizeof(float));
    }
  });
}

void PatchEmbed(const float* images, const float* w, const float* b, const float* pos, int64_t n, int64_t s, int64_t p,
                int64_t d, float* out) {
  const int64_t grid = s / p;
  const int64_t tokens = grid * grid;
  const int64_t rows = n * tokens;
  const int64_t patch = 3 * p * p;  // channel-major within a patch, as the conv weight [D, 3, p, p]
  if (rows == 0 || d == 0) return;
  std::vector<float> patches(static_cast<size_t>(rows * patch));
  ParallelFor(rows, patch, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t image = r / tokens;
      const int64_t gy = (r % tokens) / grid;
      const int64_t gx = r % grid;
      float* dst = patches.data() + r * patch;
      for (int64_t c = 0; c < 3; ++c) {
        for (int64_t ky = 0; ky < p; ++ky) {
          const float* src = images + ((image * 3 + c) * s + gy * p + ky) * s + gx * p;
          std::memcpy(dst + (c * p + ky) * p, src, static_cast<size_t>(p) * sizeof(float));
        }
      }
    }
  });
  for (int64_t r = 0; r < rows; ++r) {
    const float* pos_row = pos + (r % tokens) * d;
    for (int64_t j = 0; j < d; ++j) out[r * d + j] = b[j] + pos_row[j];
  }
  cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, Blas(rows), Blas(d), Blas(patch), 1.0f, patches.data(),
              Blas(patch), w, Blas(patch), 1.0f, out, Blas(d));
}

ResizePadGeometry ComputeResizePadGeometry(int64_t h, int64_t w, int64_t size) {
  // Python: ratio = max(cur_width / width, cur_height / height); int(cur_height / ratio).
  const double ratio =
      std::max(static_cast<double>(w) / static_cast<double>(size), static_cast<double>(h) / static_cast<double>(size));
  ResizePadGeometry g;
  // A very elongated image could round a side to 0 (PIL would refuse); keep at least one row.
  g.resized_h = std::clamp<int64_t>(static_cast<int64_t>(static_cast<double>(h) / ratio), 1, size);
  g.resized_w = std::clamp<int64_t>(static_cast<int64_t>(static_cast<double>(w) / ratio), 1, size);
  g.pad_top = (size - g.resized_h) / 2;
  g.pad_left = (size - g.resized_w) / 2;
  return g;
}

void ResizeWithPad(const uint8_t* rgb, int64_t h, int64_t w, int64_t size, float* out) {
  const ResizePadGeometry g = ComputeResizePadGeometry(h, w, size);
  const int64_t plane = size * size;
  std::fill(out, out + 3 * plane, -1.0f);  // black padding: 0 -> 0/255·2 − 1

  // Source taps along one axis: src = (dst + 0.5)·scale − 0.5, clamped to [0, in − 1].
  struct Tap {
    int64_t i0, i1;
    float frac;
  };
  const auto taps = [](int64_t in, int64_t out_len) {
    std::vector<Tap> result(static_cast<size_t>(out_len));
    const double scale = static_cast<double>(in) / static_cast<double>(out_len);
    for (int64_t o = 0; o < out_len; ++o) {
      const double src = std::clamp((static_cast<double>(o) + 0.5) * scale - 0.5, 0.0, static_cast<double>(in - 1));
      const int64_t i0 = static_cast<int64_t>(src);  // src >= 0: truncation is floor
      result[o] = Tap{i0, std::min(i0 + 1, in - 1), static_cast<float>(src - static_cast<double>(i0))};
    }
    return result;
  };
  const std::vector<Tap> xs = taps(w, g.resized_w);
  const std::vector<Tap> ys = taps(h, g.resized_h);

  ParallelFor(g.resized_h, g.resized_w * 3 * 8, [&](int64_t begin, int64_t end) {
    for (int64_t y = begin; y < end; ++y) {
      const Tap& ty = ys[y];
      const uint8_t* row0 = rgb + ty.i0 * w * 3;
      const uint8_t* row1 = rgb + ty.i1 * w * 3;
      for (int64_t x = 0; x < g.resized_w; ++x) {
        const Tap& tx = xs[x];
        for (int64_t c = 0; c < 3; ++c) {
          const float p00 = row0[tx.i0 * 3 + c], p01 = row0[tx.i1 * 3 + c];
          const float p10 = row1[tx.i0 * 3 + c], p11 = row1[tx.i1 * 3 + c];
          // With frac == 0 (an axis that is not resized) these are exactly p00 / p10.
          const float top = p00 + tx.frac * (p01 - p00);
          const float bottom = p10 + tx.frac * (p11 - p10);
          const float value = top + ty.frac * (bottom - top);
          out[c * plane + (g.pad_top + y) * size + g.pad_left + x] = value / 255.0f * 2.0f - 1.0f;
        }
      }
    }
  });
}

void TimeEmbedding(const float* times, int64_t count, int64_t dim, float min_period, float max_period, float* out) {
  const int64_t half = dim / 2;
  std::vector<double> period(static_cast<size_t>(half));
  for (int64_t i = 0; i < half; ++i) {
    const double fraction = half == 1 ? 0.0 : static_cast<double>(i) / static_cast<double>(half - 1);
    period[i] = static_cast<double>(min_period) *
                std::pow(static_cast<double>(max_period) / static_cast<double>(min_period), fraction);
  }
  for (int64_t r = 0; r < count; ++r) {
    for (int64_t i = 0; i < half; ++i) {
      const double theta = 2.0 * std::numbers::pi * static_cast<double>(times[r]) / period[i];
      out[r * dim + i] = static_cast<float>(std::sin(theta));
      out[r * dim + half + i] = static_cast<float>(std::cos(theta));
    }
  }
}

void EulerUpdate(float* x, const float* v, int64_t n, float dt) {
  for (int64_t i = 0; i < n; ++i) x[i] += dt * v[i];
}

}  // namespace blurr::cpu

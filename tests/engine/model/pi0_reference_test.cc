// The whole Act against an independent, deliberately literal reference written here in double
// precision: the training-form pi0 of pi0-spec.md — one joint pass of both experts over the full
// [images; text; state; actions] sequence at every step, the cumsum attention mask of section 2.3,
// positions cumsum(mask) − 1, every camera slot and all text slots present (padding masked), no
// KV cache, no shortcut. It shares no code with engine/model or the backends, so a wrong mask,
// position, order or formula in the engine shows up here.
#include <cmath>
#include <vector>

#include <gtest/gtest.h>

#include "model_test_util.h"

namespace blurr {
namespace {

using Mat = std::vector<double>;  // row-major

struct Ref {
  const Pi0Config& c;
  const HostWeights& w;

  Mat W(const std::string& name) const {
    const Tensor& t = w.at(name);
    std::vector<float> f(t.numel());
    ConvertToFloat(t.dtype(), t.raw(), f.data(), f.size());
    return Mat(f.begin(), f.end());
  }
  // y [m, n] = x [m, k] · W[n, k]ᵀ + b
  static Mat Linear(const Mat& x, int64_t m, int64_t k, const Mat& wt, int64_t n, const Mat* b) {
    Mat y(m * n);
    for (int64_t i = 0; i < m; ++i) {
      for (int64_t j = 0; j < n; ++j) {
        double acc = b ? (*b)[j] : 0.0;
        for (int64_t q = 0; q < k; ++q) acc += x[i * k + q] * wt[j * k + q];
        y[i * n + j] = acc;
      }
    }
    return y;
  }
  static double GeluTanh(double x) {
    return 0.5 * x * (1.0 + std::tanh(std::sqrt(2.0 / M_PI) * (x + 0.044715 * x * x * x)));
  }
  static void LayerNorm(Mat& x, int64_t m, int64_t d, const Mat& g, const Mat& b, double eps, Mat& out) {
    out.assign(m * d, 0);
    for (int64_t i = 0; i < m; ++i) {
      double mean = 0, var = 0;
      for (int64_t j = 0; j < d; ++j) mean += x[i * d + j];
      mean /= d;
      for (int64_t j = 0; j < d; ++j) var += (x[i * d + j] - mean) * (x[i * d + j] - mean);
      var /= d;
      for (int64_t j = 0; j < d; ++j) out[i * d + j] = (x[i * d + j] - mean) / std::sqrt(var + eps) * g[j] + b[j];
    }
  }
  static Mat RmsNorm(const Mat& x, int64_t m, int64_t d, const Mat& w, double eps) {
    Mat out(m * d);
    for (int64_t i = 0; i < m; ++i) {
      double ms = 0;
      for (int64_t j = 0; j < d; ++j) ms += x[i * d + j] * x[i * d + j];
      const double r = 1.0 / std::sqrt(ms / d + eps);
      for (int64_t j = 0; j < d; ++j) out[i * d + j] = x[i * d + j] * r * (1.0 + w[j]);
    }
    return out;
  }
  // Multi-head attention over rows with allowed(i, j); q [T, NH·HD], k/v [T, NKV·HD].
  template <typename Allowed>
  static Mat Attend(const Mat& q, const Mat& k, const Mat& v, int64_t t, int nh, int nkv, int hd, Allowed allowed) {
    Mat out(t * nh * hd, 0.0);
    const double scale = 1.0 / std::sqrt(static_cast<double>(hd));
    std::vector<double> s(t);
    for (int h = 0; h < nh; ++h) {
      const int kh = h / (nh / nkv);
      for (int64_t i = 0; i < t; ++i) {
        double mx = -1e300;
        bool any = false;
        for (int64_t j = 0; j < t; ++j) {
          if (!allowed(i, j)) continue;
          double dot = 0;
          for (int d = 0; d < hd; ++d) dot += q[(i * nh + h) * hd + d] * k[(j * nkv + kh) * hd + d];
          s[j] = dot * scale;
          mx = std::max(mx, s[j]);
          any = true;
        }
        if (!any) continue;
        double sum = 0;
        for (int64_t j = 0; j < t; ++j) {
          if (allowed(i, j)) sum += (s[j] = std::exp(s[j] - mx));
        }
        for (int64_t j = 0; j < t; ++j) {
          if (!allowed(i, j)) continue;
          for (int d = 0; d < hd; ++d) out[(i * nh + h) * hd + d] += s[j] / sum * v[(j * nkv + kh) * hd + d];
        }
      }
    }
    return out;
  }
  static void Rope(Mat& x, int64_t t, int heads, int hd, const std::vector<int>& pos, double base) {
    const int half = hd / 2;
    for (int64_t i = 0; i < t; ++i) {
      for (int h = 0; h < heads; ++h) {
        double* p = &x[(i * heads + h) * hd];
        for (int d = 0; d < half; ++d) {
          const double ang = pos[i] / std::pow(base, 2.0 * d / hd);
          const double x1 = p[d], x2 = p[d + half];
          p[d] = x1 * std::cos(ang) - x2 * std::sin(ang);
          p[d + half] = x2 * std::cos(ang) + x1 * std::sin(ang);
        }
      }
    }
  }

  // SigLIP + projector on one S×S image given as [3, S, S] in [−1, 1] → [T, C].
  Mat Vision(const Mat& img) const {
    const VisionConfig& v = c.vision;
    const int s = v.image_size, p = v.patch_size, g = v.grid(), t = v.num_tokens(), d = v.width;
    const std::string vp = kVisionPrefix;
    const Mat pw = W(vp + "embeddings.patch_embedding.weight"), pb = W(vp + "embeddings.patch_embedding.bias");
    const Mat pos = W(vp + "embeddings.position_embedding.weight");
    Mat x(t * d);
    for (int gy = 0; gy < g; ++gy) {
      for (int gx = 0; gx < g; ++gx) {
        for (int o = 0; o < d; ++o) {
          double acc = pb[o];
          for (int ch = 0; ch < 3; ++ch)
            for (int ky = 0; ky < p; ++ky)
              for (int kx = 0; kx < p; ++kx)
                acc += pw[((o * 3 + ch) * p + ky) * p + kx] * img[(ch * s + gy * p + ky) * s + gx * p + kx];
          x[(gy * g + gx) * d + o] = acc + pos[(gy * g + gx) * d + o];
        }
      }
    }
    Mat h;
    for (int l = 0; l < v.depth; ++l) {
      const std::string lp = vp + "encoder.layers." + std::to_string(l) + ".";
      LayerNorm(x, t, d, W(lp + "layer_norm1.weight"), W(lp + "layer_norm1.bias"), v.layer_norm_eps, h);
      Mat b;
      b = W(lp + "self_attn.q_proj.bias");
      Mat q = Linear(h, t, d, W(lp + "self_attn.q_proj.weight"), d, &b);
      b = W(lp + "self_attn.k_proj.bias");
      Mat k = Linear(h, t, d, W(lp + "self_attn.k_proj.weight"), d, &b);
      b = W(lp + "self_attn.v_proj.bias");
      Mat vv = Linear(h, t, d, W(lp + "self_attn.v_proj.weight"), d, &b);
      Mat a = Attend(q, k, vv, t, v.num_heads, v.num_heads, v.head_dim(), [](int64_t, int64_t) { return true; });
      b = W(lp + "self_attn.out_proj.bias");
      Mat o = Linear(a, t, d, W(lp + "self_attn.out_proj.weight"), d, &b);
      for (size_t i = 0; i < x.size(); ++i) x[i] += o[i];
      LayerNorm(x, t, d, W(lp + "layer_norm2.weight"), W(lp + "layer_norm2.bias"), v.layer_norm_eps, h);
      b = W(lp + "mlp.fc1.bias");
      Mat m = Linear(h, t, d, W(lp + "mlp.fc1.weight"), v.mlp_dim, &b);
      for (double& e : m) e = GeluTanh(e);
      b = W(lp + "mlp.fc2.bias");
      o = Linear(m, t, v.mlp_dim, W(lp + "mlp.fc2.weight"), d, &b);
      for (size_t i = 0; i < x.size(); ++i) x[i] += o[i];
    }
    LayerNorm(x, t, d, W(vp + "post_layernorm.weight"), W(vp + "post_layernorm.bias"), v.layer_norm_eps, h);
    const Mat pjb = W(std::string(kProjectorPrefix) + "bias");
    return Linear(h, t, d, W(std::string(kProjectorPrefix) + "weight"), c.llm.width, &pjb);
  }

  // One velocity evaluation: the joint pass over prefix embeddings `pre` [P, C] (with validity)
  // and the suffix for x_t at time t.
  Mat Velocity(const Mat& pre, const std::vector<int>& pre_valid, const Mat& state, const Mat& x_t, double t) const {
    const GemmaConfig& g = c.llm;
    const GemmaConfig& ge = c.expert;
    const int64_t p = static_cast<int64_t>(pre_valid.size());
    const int h = c.action_horizon, a = c.action_dim, e = ge.width;
    const int64_t s = 1 + h, total = p + s;
    // Suffix embeddings.
    Mat suf(s * e);
    const Mat sb = W("state_proj.bias");
    const Mat st = Linear(state, 1, a, W("state_proj.weight"), e, &sb);
    std::copy(st.begin(), st.end(), suf.begin());
    const Mat ab = W("action_in_proj.bias");
    const Mat act = Linear(x_t, h, a, W("action_in_proj.weight"), e, &ab);
    Mat cat(h * 2 * e);
    for (int i = 0; i < h; ++i) {
      for (int j = 0; j < e; ++j) cat[i * 2 * e + j] = act[i * e + j];
      const int half = e / 2;
      for (int j = 0; j < half; ++j) {
        const double frac = half == 1 ? 0.0 : static_cast<double>(j) / (half - 1);
        const double period = c.time_min_period * std::pow(double(c.time_max_period) / c.time_min_period, frac);
        const double theta = 2.0 * M_PI * t / period;
        cat[i * 2 * e + e + j] = std::sin(theta);
        cat[i * 2 * e + e + half + j] = std::cos(theta);
      }
    }
    const Mat tib = W("action_time_mlp_in.bias");
    Mat hid = Linear(cat, h, 2 * e, W("action_time_mlp_in.weight"), e, &tib);
    for (double& v : hid) v = v / (1.0 + std::exp(-v));
    const Mat tob = W("action_time_mlp_out.bias");
    const Mat emb = Linear(hid, h, e, W("action_time_mlp_out.weight"), e, &tob);
    std::copy(emb.begin(), emb.end(), suf.begin() + e);

    // Mask and positions over the whole sequence (spec 2.3, 2.4).
    std::vector<int> valid(total, 1), cum(total), pos(total);
    for (int64_t i = 0; i < p; ++i) valid[i] = pre_valid[i];
    int run = 0;
    for (int64_t i = 0; i < total; ++i) {
      const int ar = (i == p || i == p + 1) ? 1 : 0;  // state token, first action token
      run += ar;
      cum[i] = run;
    }
    int vc = 0;
    for (int64_t i = 0; i < total; ++i) {
      vc += valid[i];
      pos[i] = vc - 1;
    }
    auto allowed = [&](int64_t i, int64_t j) { return cum[j] <= cum[i] && valid[i] && valid[j]; };

    Mat xp = pre, xs = suf;
    const int nh = g.num_heads, nkv = g.num_kv_heads, hd = g.head_dim;
    for (int l = 0; l < g.depth; ++l) {
      Mat q(total * nh * hd), k(total * nkv * hd), v(total * nkv * hd);
      auto project = [&](const std::string& prefix, const GemmaConfig& cfg, const Mat& x, int64_t rows, int64_t row0) {
        const std::string lp = prefix + "layers." + std::to_string(l) + ".";
        const Mat hn = RmsNorm(x, rows, cfg.width, W(lp + "input_layernorm.weight"), cfg.rms_norm_eps);
        const Mat qq = Linear(hn, rows, cfg.width, W(lp + "self_attn.q_proj.weight"), nh * hd, nullptr);
        const Mat kk = Linear(hn, rows, cfg.width, W(lp + "self_attn.k_proj.weight"), nkv * hd, nullptr);
        const Mat vv = Linear(hn, rows, cfg.width, W(lp + "self_attn.v_proj.weight"), nkv * hd, nullptr);
        std::copy(qq.begin(), qq.end(), q.begin() + row0 * nh * hd);
        std::copy(kk.begin(), kk.end(), k.begin() + row0 * nkv * hd);
        std::copy(vv.begin(), vv.end(), v.begin() + row0 * nkv * hd);
      };
      project(kLlmPrefix, g, xp, p, 0);
      project(kExpertPrefix, ge, xs, s, p);
      Rope(q, total, nh, hd, pos, c.rope_max_wavelength);
      Rope(k, total, nkv, hd, pos, c.rope_max_wavelength);
      const Mat att = Attend(q, k, v, total, nh, nkv, hd, allowed);
      auto finish = [&](const std::string& prefix, const GemmaConfig& cfg, Mat& x, int64_t rows, int64_t row0) {
        const std::string lp = prefix + "layers." + std::to_string(l) + ".";
        const Mat part(att.begin() + row0 * nh * hd, att.begin() + (row0 + rows) * nh * hd);
        const Mat o = Linear(part, rows, nh * hd, W(lp + "self_attn.o_proj.weight"), cfg.width, nullptr);
        for (size_t i = 0; i < x.size(); ++i) x[i] += o[i];
        const Mat hn = RmsNorm(x, rows, cfg.width, W(lp + "post_attention_layernorm.weight"), cfg.rms_norm_eps);
        const Mat gate = Linear(hn, rows, cfg.width, W(lp + "mlp.gate_proj.weight"), cfg.mlp_dim, nullptr);
        const Mat up = Linear(hn, rows, cfg.width, W(lp + "mlp.up_proj.weight"), cfg.mlp_dim, nullptr);
        Mat m(rows * cfg.mlp_dim);
        for (size_t i = 0; i < m.size(); ++i) m[i] = GeluTanh(gate[i]) * up[i];
        const Mat down = Linear(m, rows, cfg.mlp_dim, W(lp + "mlp.down_proj.weight"), cfg.width, nullptr);
        for (size_t i = 0; i < x.size(); ++i) x[i] += down[i];
      };
      finish(kLlmPrefix, g, xp, p, 0);
      finish(kExpertPrefix, ge, xs, s, p);
    }
    const Mat out = RmsNorm(xs, s, e, W(std::string(kExpertPrefix) + "norm.weight"), ge.rms_norm_eps);
    const Mat last(out.begin() + e, out.end());
    const Mat ob = W("action_out_proj.bias");
    return Linear(last, h, e, W("action_out_proj.weight"), a, &ob);
  }
};

TEST(Pi0ReferenceTest, ActMatchesTheLiteralTrainingFormReference) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0-tiny").value();
  auto m = testing_util::MakeTestModel(c, 31);
  ASSERT_NE(m, nullptr);
  const Ref ref{c, m->weights};
  const int s = c.vision.image_size;
  const int t = c.vision.num_tokens();
  Rng rng(8);
  // Camera 0 present at exactly S×S (resize is the identity, tested on its own); camera 1 absent.
  std::vector<uint8_t> img(static_cast<size_t>(s) * s * 3);
  for (uint8_t& px : img) px = static_cast<uint8_t>(rng.NextU64() & 0xff);
  std::vector<int32_t> ids;
  std::vector<uint8_t> mask;
  testing_util::RandomPrompt(c, 7, 13, ids, mask);
  std::vector<float> state(c.action_dim), noise(c.action_horizon * c.action_dim);
  rng.FillNormal(state.data(), state.size(), 1.0f);
  rng.FillNormal(noise.data(), noise.size(), 1.0f);

  // Reference prefix: both camera slots (the absent one black = −1 and masked), all text slots.
  Mat chw(3 * s * s), black(3 * s * s, -1.0);
  for (int y = 0; y < s; ++y)
    for (int x = 0; x < s; ++x)
      for (int ch = 0; ch < 3; ++ch) chw[(ch * s + y) * s + x] = img[(y * s + x) * 3 + ch] / 255.0 * 2.0 - 1.0;
  const Mat v0 = ref.Vision(chw), v1 = ref.Vision(black);
  const int64_t cw = c.llm.width;
  Mat pre;
  std::vector<int> valid;
  pre.insert(pre.end(), v0.begin(), v0.end());
  valid.insert(valid.end(), t, 1);
  pre.insert(pre.end(), v1.begin(), v1.end());
  valid.insert(valid.end(), t, 0);
  const Mat table = ref.W(kEmbeddingName);
  for (int i = 0; i < c.max_token_len; ++i) {
    for (int64_t j = 0; j < cw; ++j) pre.push_back(table[ids[i] * cw + j] * std::sqrt(double(cw)));
    valid.push_back(mask[i]);
  }
  const Mat st(state.begin(), state.end());
  Mat x(noise.begin(), noise.end());
  InferenceOptions o;
  o.precision = Precision::kFp32;
  o.num_steps = 3;
  o.attention = AttentionImpl::kNaive;
  o.graphs = CudaGraphs::kOff;
  const float dt = -1.0f / o.num_steps;
  float time = 1.0f;
  for (int k = 0; k < o.num_steps; ++k, time += dt) {
    const Mat vel = ref.Velocity(pre, valid, st, x, time);
    for (size_t i = 0; i < x.size(); ++i) x[i] += dt * vel[i];
  }
  const std::vector<float> expected(x.begin(), x.end());

  testing_util::Observation obs;
  obs.images = {img, {}};
  obs.cameras = {CameraInput{img.data(), s, s, true}, CameraInput{}};
  obs.state = state;
  obs.noise = noise;
  // Every execution path: prefix reuse on and off, all exact shortcuts on (compacted prefix,
  // cached state K/V, ...) and all off (padded prefix, masks, every token every step).
  for (PrefixReuse reuse : {PrefixReuse::kPerAct, PrefixReuse::kNone}) {
    for (const ExactShortcuts& sc : {ExactShortcuts{}, ExactShortcuts{false, false, false, false}}) {
      o.prefix_reuse = reuse;
      auto ep = m->model->PrepareEpisode(ids, mask, o, sc).value();
      auto r = m->model->Act(ep, obs.Request());
      ASSERT_TRUE(r.ok()) << r.status();
      const double err = testing_util::RelL2(r->actions, expected);
      EXPECT_LT(err, 1e-5) << "prefix_reuse " << static_cast<int>(reuse) << " compact " << sc.compact_prefix;
      RecordProperty("rel_l2_" + std::to_string(static_cast<int>(reuse)) + std::to_string(sc.compact_prefix), std::to_string(err));
    }
  }
}

}  // namespace
}  // namespace blurr

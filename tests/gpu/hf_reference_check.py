#!/usr/bin/env python3
"""Independent reference check of BLURR's pi0 engine, built from the transformers library's modules.

    python3 tests/gpu/hf_reference_check.py --checkpoint CKPT_DIR --dump a.safetensors [--dump b ...]
    python3 tests/gpu/hf_reference_check.py --self-test

The checkpoint is a directory written by blurr-make-checkpoint (openpi layout, or LeRobot's; any
float dtype; config.json's "blurr" block gives the geometry). Each dump is written by blurr-dump on
that checkpoint: fixed prompt, images, state and noise, plus the engine's vision tokens, per-layer
prefix K/V, the velocity of one step and the full chunk.

Two references are computed, both in float64 by default:

  hf        transformers' own modules with the checkpoint's weights: SiglipVisionModel (no pooling
            head) + a Linear projector; GemmaModel for the prefix LM over inputs_embeds =
            [image tokens; text embeddings·√C] with the pi0 mask and positions cumsum(mask) − 1,
            whose returned cache holds the per-layer (post-RoPE) K/V; a second GemmaModel for the
            action expert, run over the suffix [state; actions] with that K/V as past_key_values and
            the pi0 suffix mask; the pi0 heads (state_proj, action_in_proj, sinusoidal time
            embedding, action_time_mlp_in/out with swish, action_out_proj) around it; 10 Euler steps.
  explicit  the same model written out in plain torch, in the training form: one joint pass of
            both experts over [prefix; suffix] with openpi's cumsum mask at every step (no cache).

The reference lays the prefix out as openpi does (every camera slot, an absent camera as a black
image with its mask off; every text slot, padding masked) and compares only the valid rows with the
engine's compacted prefix. Errors are relative L2 (‖engine − ref‖ / ‖ref‖) in float64. Pass: every
quantity within --tol (default 1e-4 for an fp32 dump, 3e-2 for bf16) of both references.

transformers-version details are checked at run time, not assumed: whether GemmaModel multiplies
inputs_embeds by √hidden inside forward (transformers < 5.4 does; ≥ 5.4 moved the scale into the
embedding module) — a forward pre-hook on the first layer measures it and the input is pre-divided;
GemmaRMSNorm's (1 + w) form; the activation; RoPE's inverse frequencies; that a custom 4D additive
mask is used as given (not combined with a causal mask); and the cache API (DynamicCache .layers[i]
.keys, .key_cache[i] or legacy tuples).

--self-test needs no dump: random tiny weights of the pi0-tiny geometry, and checks the references
against each other (HF modules vs the explicit joint pass; the cached expert step vs the joint
full-sequence pass; compaction of padding; masked tokens having no effect).

Exit status: 0 pass, 1 a check failed, 2 bad arguments or inputs, 3 transformers (or torch) missing.
Needs torch and numpy; transformers for the hf reference (--reference explicit runs without it).
"""

import argparse
import copy
import inspect
import json
import math
import os
import re
import struct
import sys
import time

try:
    import numpy as np
    import torch
    import torch.nn.functional as F
except ImportError as _missing:  # reported in main()
    torch = None
    _IMPORT_ERROR = _missing

NEG = -2.3819763e38  # openpi's masked-logit value (pi0-spec 1.4)

VISION_PREFIX = "paligemma_with_expert.paligemma.model.vision_tower.vision_model."
VISION_TOWER = "paligemma_with_expert.paligemma.model.vision_tower."
PROJECTOR = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear."
LLM_PREFIX = "paligemma_with_expert.paligemma.model.language_model."
EXPERT_PREFIX = "paligemma_with_expert.gemma_expert.model."
EMBEDDING = "paligemma_with_expert.paligemma.lm_head.weight"
EMBED_TOKENS = LLM_PREFIX + "embed_tokens.weight"
EXPERT_LM_HEAD = "paligemma_with_expert.gemma_expert.lm_head.weight"


class UsageError(Exception):
    pass


def log(*args):
    print(*args, file=sys.stderr, flush=True)


# ---- safetensors (numpy; no dependency on the safetensors package) -------------------------------

_ST_DTYPES = {"F32": "float32", "F64": "float64", "F16": "float16", "I32": "int32", "I64": "int64", "U8": "uint8",
              "I8": "int8", "BOOL": "bool"}


def read_safetensors(path):
    """Returns ({name: np.ndarray}, metadata). BF16 is widened to float32 exactly."""
    with open(path, "rb") as f:
        raw = f.read(8)
        if len(raw) != 8:
            raise UsageError(f"{path}: not a safetensors file (too short)")
        (n,) = struct.unpack("<Q", raw)
        if n > 100_000_000:
            raise UsageError(f"{path}: header of {n} bytes is too large")
        header = json.loads(f.read(n))
    data = np.memmap(path, dtype=np.uint8, mode="r", offset=8 + n)
    meta = header.pop("__metadata__", {}) or {}
    out = {}
    for name, info in header.items():
        begin, end = info["data_offsets"]
        buf = data[begin:end]
        shape = tuple(info["shape"])
        dt = info["dtype"]
        if dt == "BF16":
            bits = np.frombuffer(buf, dtype="<u2").astype(np.uint32) << 16
            arr = bits.view(np.float32).reshape(shape)
        elif dt in _ST_DTYPES:
            arr = np.frombuffer(buf, dtype=np.dtype(_ST_DTYPES[dt]).newbyteorder("<")).reshape(shape)
        else:
            raise UsageError(f"{path}: tensor {name} has unsupported dtype {dt}")
        out[name] = arr
    return out, meta


def _canonical_names(names):
    """Maps on-disk keys to the canonical (openpi) names, as engine/loader/checkpoint.cc does."""
    openpi = any(n.startswith(LLM_PREFIX + "layers.") for n in names)
    prefixed = any(n.startswith("model." + LLM_PREFIX + "layers.") for n in names)
    lerobot = any(n.startswith("model.paligemma_with_expert.paligemma.language_model.model.layers.") for n in names)
    if openpi + prefixed + lerobot != 1:
        raise UsageError("checkpoint: cannot tell the tensor layout (openpi, model.-prefixed openpi, lerobot)")
    rules = [("paligemma_with_expert.paligemma.language_model.lm_head.weight", EMBEDDING),
             ("paligemma_with_expert.paligemma.vision_tower.", VISION_TOWER),
             ("paligemma_with_expert.paligemma.multi_modal_projector.",
              "paligemma_with_expert.paligemma.model.multi_modal_projector."),
             ("paligemma_with_expert.paligemma.language_model.model.", LLM_PREFIX)]
    mapping = {}
    for n in names:
        key = n
        if (prefixed or lerobot) and key.startswith("model."):
            key = key[len("model."):]
        if lerobot:
            for old, new in rules:
                if key.startswith(old):
                    key = new + key[len(old):]
                    break
        mapping[n] = key
    return mapping


def read_checkpoint(ckpt_dir):
    """Returns ({canonical name: np.ndarray}, config.json dict)."""
    single = os.path.join(ckpt_dir, "model.safetensors")
    index = os.path.join(ckpt_dir, "model.safetensors.index.json")
    tensors = {}
    if os.path.exists(single):
        tensors, _ = read_safetensors(single)
    elif os.path.exists(index):
        with open(index) as f:
            weight_map = json.load(f)["weight_map"]
        for shard in sorted(set(weight_map.values())):
            part, _ = read_safetensors(os.path.join(ckpt_dir, shard))
            tensors.update(part)
    else:
        raise UsageError(f"{ckpt_dir}: no model.safetensors or model.safetensors.index.json")
    mapping = _canonical_names(list(tensors))
    weights = {mapping[n]: t for n, t in tensors.items()}
    if EMBEDDING not in weights and EMBED_TOKENS in weights:
        weights[EMBEDDING] = weights[EMBED_TOKENS]
    weights.pop(EMBED_TOKENS, None)
    weights.pop(EXPERT_LM_HEAD, None)
    cfg_path = os.path.join(ckpt_dir, "config.json")
    config = {}
    if os.path.exists(cfg_path):
        with open(cfg_path) as f:
            config = json.load(f)
    return weights, config


# ---- geometry (the "blurr" block of config.json; presets as engine/model/pi0_config.cc) ---------

PRESETS = {
    "pi0": {
        "vision": dict(image_size=224, patch_size=14, width=1152, depth=27, mlp_dim=4304, num_heads=16,
                       layer_norm_eps=1e-6),
        "llm": dict(width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256, rms_norm_eps=1e-6),
        "expert": dict(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256,
                       rms_norm_eps=1e-6),
        "vocab_size": 257152, "action_dim": 32, "action_horizon": 50, "max_token_len": 48,
        "camera_names": ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"],
        "rope_max_wavelength": 10000.0, "time_min_period": 4e-3, "time_max_period": 4.0,
    },
    "pi0-tiny": {
        "vision": dict(image_size=32, patch_size=8, width=48, depth=2, mlp_dim=96, num_heads=4, layer_norm_eps=1e-6),
        "llm": dict(width=64, depth=2, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16, rms_norm_eps=1e-6),
        "expert": dict(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16, rms_norm_eps=1e-6),
        "vocab_size": 1024, "action_dim": 8, "action_horizon": 10, "max_token_len": 16,
        "camera_names": ["base_0_rgb", "left_wrist_0_rgb"],
        "rope_max_wavelength": 10000.0, "time_min_period": 4e-3, "time_max_period": 4.0,
    },
}


class Geometry:
    def __init__(self, block):
        preset = block.get("preset", "pi0")
        if preset not in PRESETS:
            raise UsageError(f"unknown preset '{preset}' in the blurr block")
        g = copy.deepcopy(PRESETS[preset])
        for key, value in block.items():
            if key in ("preset", "name"):
                continue
            if key in ("vision", "llm", "expert"):
                g[key].update(value)
            else:
                g[key] = value
        self.name = block.get("name", preset)
        self.vision = argparse.Namespace(**g["vision"])
        self.llm = argparse.Namespace(**g["llm"])
        self.expert = argparse.Namespace(**g["expert"])
        self.vocab_size = int(g["vocab_size"])
        self.action_dim = int(g["action_dim"])
        self.horizon = int(g["action_horizon"])
        self.max_token_len = int(g["max_token_len"])
        self.camera_names = list(g["camera_names"])
        self.rope_theta = float(g["rope_max_wavelength"])
        self.time_min_period = float(g["time_min_period"])
        self.time_max_period = float(g["time_max_period"])
        v = self.vision
        self.tokens_per_image = (v.image_size // v.patch_size) ** 2
        self.max_cameras = len(self.camera_names)
        self.suffix_len = 1 + self.horizon

    def describe(self):
        v, l, e = self.vision, self.llm, self.expert
        return (f"{self.name}: vision {v.width}x{v.depth} ({v.image_size}px/{v.patch_size}), "
                f"llm {l.width}x{l.depth}, expert {e.width}x{e.depth}, heads {l.num_heads}/{l.num_kv_heads}x"
                f"{l.head_dim}, vocab {self.vocab_size}, {self.max_cameras} cameras, {self.max_token_len} text slots, "
                f"H={self.horizon}, A={self.action_dim}")


def weight_table(g):
    """[(canonical name, shape, role)] — every tensor the model reads (engine/model/weight_table.cc)."""
    t = []
    v = g.vision
    d = v.width
    t += [(VISION_PREFIX + "embeddings.patch_embedding.weight", (d, 3, v.patch_size, v.patch_size), "patch"),
          (VISION_PREFIX + "embeddings.patch_embedding.bias", (d,), "bias"),
          (VISION_PREFIX + "embeddings.position_embedding.weight", (g.tokens_per_image, d), "pos")]
    for i in range(v.depth):
        p = f"{VISION_PREFIX}encoder.layers.{i}."
        t += [(p + "layer_norm1.weight", (d,), "ln"), (p + "layer_norm1.bias", (d,), "bias")]
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            t += [(f"{p}self_attn.{proj}.weight", (d, d), "out" if proj == "out_proj" else "linear"),
                  (f"{p}self_attn.{proj}.bias", (d,), "bias")]
        t += [(p + "layer_norm2.weight", (d,), "ln"), (p + "layer_norm2.bias", (d,), "bias"),
              (p + "mlp.fc1.weight", (v.mlp_dim, d), "linear"), (p + "mlp.fc1.bias", (v.mlp_dim,), "bias"),
              (p + "mlp.fc2.weight", (d, v.mlp_dim), "out"), (p + "mlp.fc2.bias", (d,), "bias")]
    t += [(VISION_PREFIX + "post_layernorm.weight", (d,), "ln"), (VISION_PREFIX + "post_layernorm.bias", (d,), "bias"),
          (PROJECTOR + "weight", (g.llm.width, d), "linear"), (PROJECTOR + "bias", (g.llm.width,), "bias"),
          (EMBEDDING, (g.vocab_size, g.llm.width), "embed")]
    for prefix, c in ((LLM_PREFIX, g.llm), (EXPERT_PREFIX, g.expert)):
        w = c.width
        q, kv = c.num_heads * c.head_dim, c.num_kv_heads * c.head_dim
        for i in range(c.depth):
            p = f"{prefix}layers.{i}."
            t += [(p + "input_layernorm.weight", (w,), "rms"), (p + "self_attn.q_proj.weight", (q, w), "linear"),
                  (p + "self_attn.k_proj.weight", (kv, w), "linear"), (p + "self_attn.v_proj.weight", (kv, w), "linear"),
                  (p + "self_attn.o_proj.weight", (w, q), "out"), (p + "post_attention_layernorm.weight", (w,), "rms"),
                  (p + "mlp.gate_proj.weight", (c.mlp_dim, w), "linear"), (p + "mlp.up_proj.weight", (c.mlp_dim, w), "linear"),
                  (p + "mlp.down_proj.weight", (w, c.mlp_dim), "out")]
        t += [(prefix + "norm.weight", (w,), "rms")]
    e, a = g.expert.width, g.action_dim
    t += [("state_proj.weight", (e, a), "linear"), ("state_proj.bias", (e,), "bias"),
          ("action_in_proj.weight", (e, a), "linear"), ("action_in_proj.bias", (e,), "bias"),
          ("action_time_mlp_in.weight", (e, 2 * e), "linear"), ("action_time_mlp_in.bias", (e,), "bias"),
          ("action_time_mlp_out.weight", (e, e), "linear"), ("action_time_mlp_out.bias", (e,), "bias"),
          ("action_out_proj.weight", (a, e), "linear"), ("action_out_proj.bias", (a,), "bias")]
    return t


def check_weights(g, weights):
    table = weight_table(g)
    names = {n for n, _, _ in table}
    missing = [n for n in names if n not in weights]
    extra = [n for n in weights if n not in names]
    bad = [f"{n}: expected {list(s)}, got {list(weights[n].shape)}" for n, s, _ in table
           if n in weights and tuple(weights[n].shape) != tuple(s)]
    if missing or extra or bad:
        raise UsageError("checkpoint does not match its geometry: " +
                         "; ".join([f"missing {missing[:4]}"] * bool(missing) + [f"unexpected {extra[:4]}"] * bool(extra) +
                                   bad[:4]))


def random_weights(g, seed):
    """Tiny random weights with the synthetic roles' scales (engine/loader/synthetic.h)."""
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape, role in weight_table(g):
        x = torch.randn(shape, generator=gen, dtype=torch.float64)
        if role == "linear":
            x = x / math.sqrt(shape[-1])
        elif role == "out":
            depth = g.vision.depth if name.startswith(VISION_PREFIX) else g.llm.depth
            x = x * 0.5 / math.sqrt(shape[-1] * depth)
        elif role == "patch":
            x = x / math.sqrt(shape[1] * shape[2] * shape[3])
        elif role == "rms":
            x = x * 0.1
        elif role == "ln":
            x = 1 + 0.05 * x
        elif role in ("bias", "pos"):
            x = 0.02 * x
        elif role == "embed":
            x = x / math.sqrt(shape[-1])
        out[name] = x.numpy()
    return out


# ---- the pi0 math shared by both references (heads, masks, time embedding) -----------------------

def linear(x, w, b=None):
    y = x @ w.transpose(-1, -2)
    return y if b is None else y + b


def time_embedding(t, dim, min_period, max_period, dtype, device):
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, dtype=torch.float64, device=device)
    period = min_period * (max_period / min_period) ** fraction
    theta = 2.0 * math.pi * float(t) / period
    return torch.cat([torch.sin(theta), torch.cos(theta)]).to(dtype)


def suffix_embed(W, g, state, x_t, t):
    """[state token; H action tokens] (pi0-spec 3.3)."""
    state_tok = linear(state[None], W["state_proj.weight"], W["state_proj.bias"])
    a = linear(x_t, W["action_in_proj.weight"], W["action_in_proj.bias"])
    tau = time_embedding(t, g.expert.width, g.time_min_period, g.time_max_period, x_t.dtype, x_t.device)
    h = linear(torch.cat([a, tau[None].expand(a.shape[0], -1)], dim=-1), W["action_time_mlp_in.weight"],
               W["action_time_mlp_in.bias"])
    h = F.silu(h)
    e = linear(h, W["action_time_mlp_out.weight"], W["action_time_mlp_out.bias"])
    return torch.cat([state_tok, e], dim=0)


def att_2d(pad, ar):
    """openpi make_attn_mask: query i sees key j iff cumsum(ar)[j] <= cumsum(ar)[i] and both are valid."""
    c = torch.cumsum(ar, 0)
    return (c[None, :] <= c[:, None]) & pad[:, None] & pad[None, :]


def additive(att, dtype):
    zero = torch.zeros((), dtype=dtype, device=att.device)
    return torch.where(att, zero, torch.full((), NEG, dtype=dtype, device=att.device))


def suffix_ar(g, device):
    ar = torch.zeros(g.suffix_len, dtype=torch.long, device=device)
    ar[0] = 1  # state token
    ar[1] = 1  # first action token
    return ar


def flow_times(num_steps):
    """t_k as openpi feeds them: t = 1, t += dt in float32."""
    dt = np.float32(-1.0) / np.float32(num_steps)
    t = np.float32(1.0)
    out = []
    for _ in range(num_steps):
        out.append(float(t))
        t = np.float32(t + dt)
    return out, float(dt)


class Inputs:
    """One observation in openpi's full layout: every camera slot and every text slot."""

    def __init__(self, g, W, images_by_slot, prompt_ids, prompt_mask, state, noise, dtype, device):
        s = g.vision.image_size
        self.images = torch.full((g.max_cameras, 3, s, s), -1.0, dtype=dtype, device=device)  # absent: black
        self.image_valid = torch.zeros(g.max_cameras, dtype=torch.bool, device=device)
        for slot, img in images_by_slot.items():
            self.images[slot] = torch.as_tensor(np.asarray(img, dtype=np.float64), device=device).to(dtype)
            self.image_valid[slot] = True
        self.prompt_ids = torch.as_tensor(np.asarray(prompt_ids, dtype=np.int64), device=device)
        self.prompt_mask = torch.as_tensor(np.asarray(prompt_mask) != 0, device=device)
        emb = np.asarray(W[EMBEDDING])[np.asarray(prompt_ids, dtype=np.int64)].astype(np.float64)
        self.text_embed = torch.as_tensor(emb, device=device).to(dtype) * math.sqrt(g.llm.width)
        self.state = torch.as_tensor(np.asarray(state, dtype=np.float64), device=device).to(dtype)
        self.noise = torch.as_tensor(np.asarray(noise, dtype=np.float64), device=device).to(dtype)
        t = g.tokens_per_image
        self.prefix_valid = torch.cat([self.image_valid.repeat_interleave(t), self.prompt_mask])

    def prefix_embed(self, image_tokens):  # image_tokens [ncam, T, C]
        return torch.cat([image_tokens.reshape(-1, image_tokens.shape[-1]), self.text_embed], dim=0)


# ---- explicit reference (plain torch) ------------------------------------------------------------

def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * w + b


def rms_norm(x, w, eps):
    return x * torch.rsqrt((x * x).mean(-1, keepdim=True) + eps) * (1.0 + w)


def rope(x, pos, theta):
    """x [T, heads, HD] at positions pos [T]: half-split RoPE, angles in float64."""
    hd = x.shape[-1]
    half = hd // 2
    i = torch.arange(half, dtype=torch.float64, device=x.device)
    timescale = theta ** (2.0 * i / hd)
    ang = pos.to(torch.float64)[:, None] / timescale[None, :]
    cos, sin = torch.cos(ang).to(x.dtype)[:, None, :], torch.sin(ang).to(x.dtype)[:, None, :]
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)


class ExplicitPi0:
    name = "explicit"

    def __init__(self, g, W):
        self.g, self.W = g, W

    def vision_tokens(self, images):
        g, W, v = self.g, self.W, self.g.vision
        x = F.conv2d(images, W[VISION_PREFIX + "embeddings.patch_embedding.weight"],
                     W[VISION_PREFIX + "embeddings.patch_embedding.bias"], stride=v.patch_size)
        x = x.flatten(2).transpose(1, 2) + W[VISION_PREFIX + "embeddings.position_embedding.weight"][None]
        n, t, d = x.shape
        nh, hd = v.num_heads, d // v.num_heads
        for i in range(v.depth):
            p = f"{VISION_PREFIX}encoder.layers.{i}."
            h = layer_norm(x, W[p + "layer_norm1.weight"], W[p + "layer_norm1.bias"], v.layer_norm_eps)
            q, k, vv = (linear(h, W[f"{p}self_attn.{s}_proj.weight"], W[f"{p}self_attn.{s}_proj.bias"])
                        .reshape(n, t, nh, hd).transpose(1, 2) for s in "qkv")
            a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1) @ vv
            x = x + linear(a.transpose(1, 2).reshape(n, t, d), W[p + "self_attn.out_proj.weight"],
                           W[p + "self_attn.out_proj.bias"])
            h = layer_norm(x, W[p + "layer_norm2.weight"], W[p + "layer_norm2.bias"], v.layer_norm_eps)
            h = F.gelu(linear(h, W[p + "mlp.fc1.weight"], W[p + "mlp.fc1.bias"]), approximate="tanh")
            x = x + linear(h, W[p + "mlp.fc2.weight"], W[p + "mlp.fc2.bias"])
        x = layer_norm(x, W[VISION_PREFIX + "post_layernorm.weight"], W[VISION_PREFIX + "post_layernorm.bias"],
                       v.layer_norm_eps)
        return linear(x, W[PROJECTOR + "weight"], W[PROJECTOR + "bias"])

    def gemma(self, segments, mask, positions, cache=None):
        """Gemma layers over [segment 0; segment 1; ...] sharing one attention per layer (pi0-spec 2.5).

        segments: [(weight prefix, config, x [T_i, C_i])]. mask: additive [Tq, Tk] where the keys are
        [cache rows; every segment's rows]. cache: optional per-layer (K, V) [Tc, NKV, HD] placed
        before the segments' keys. Returns (final-normed outputs per segment, per-layer (K, V) of
        the segments' rows, post-RoPE)."""
        W = self.W
        c0 = segments[0][1]
        nh, nkv, hd = c0.num_heads, c0.num_kv_heads, c0.head_dim
        xs = [x for _, _, x in segments]
        kvs = []
        for layer in range(c0.depth):
            qs, ks, vs = [], [], []
            for (prefix, c, _), x in zip(segments, xs):
                p = f"{prefix}layers.{layer}."
                h = rms_norm(x, W[p + "input_layernorm.weight"], c.rms_norm_eps)
                qs.append(linear(h, W[p + "self_attn.q_proj.weight"]).reshape(-1, nh, hd))
                ks.append(linear(h, W[p + "self_attn.k_proj.weight"]).reshape(-1, nkv, hd))
                vs.append(linear(h, W[p + "self_attn.v_proj.weight"]).reshape(-1, nkv, hd))
            q = rope(torch.cat(qs), positions, self.g.rope_theta)
            k = rope(torch.cat(ks), positions, self.g.rope_theta)
            v = torch.cat(vs)
            kvs.append((k, v))
            if cache is not None:
                k = torch.cat([cache[layer][0], k])
                v = torch.cat([cache[layer][1], v])
            rep = nh // nkv
            kh = k.repeat_interleave(rep, dim=1).transpose(0, 1)  # [NH, Tk, HD]
            vh = v.repeat_interleave(rep, dim=1).transpose(0, 1)
            scores = (q.transpose(0, 1) * (hd ** -0.5)) @ kh.transpose(-1, -2) + mask[None]
            out = (torch.softmax(scores, dim=-1) @ vh).transpose(0, 1).reshape(-1, nh * hd)
            row = 0
            new_xs = []
            for (prefix, c, _), x in zip(segments, xs):
                p = f"{prefix}layers.{layer}."
                o = out[row:row + x.shape[0]]
                row += x.shape[0]
                x = x + linear(o, W[p + "self_attn.o_proj.weight"])
                h = rms_norm(x, W[p + "post_attention_layernorm.weight"], c.rms_norm_eps)
                m = F.gelu(linear(h, W[p + "mlp.gate_proj.weight"]), approximate="tanh") * linear(h, W[p + "mlp.up_proj.weight"])
                new_xs.append(x + linear(m, W[p + "mlp.down_proj.weight"]))
            xs = new_xs
        outs = [rms_norm(x, W[prefix + "norm.weight"], c.rms_norm_eps) for (prefix, c, _), x in zip(segments, xs)]
        return outs, kvs

    def prefix_kv(self, prefix_embed, valid):
        zeros = torch.zeros(valid.shape[0], dtype=torch.long, device=valid.device)
        mask = additive(att_2d(valid, zeros), prefix_embed.dtype)
        pos = torch.cumsum(valid.long(), 0) - 1
        _, kvs = self.gemma([(LLM_PREFIX, self.g.llm, prefix_embed)], mask, pos)
        return kvs

    def velocity_joint(self, prefix_embed, valid, state, x_t, t):
        """The training form: both experts in one pass over [prefix; suffix], openpi's cumsum mask."""
        g = self.g
        suffix = suffix_embed(self.W, g, state, x_t, t)
        pad = torch.cat([valid, torch.ones(g.suffix_len, dtype=torch.bool, device=valid.device)])
        ar = torch.cat([torch.zeros(valid.shape[0], dtype=torch.long, device=valid.device), suffix_ar(g, valid.device)])
        mask = additive(att_2d(pad, ar), x_t.dtype)
        pos = torch.cumsum(pad.long(), 0) - 1
        outs, _ = self.gemma([(LLM_PREFIX, g.llm, prefix_embed), (EXPERT_PREFIX, g.expert, suffix)], mask, pos)
        return linear(outs[1][1:], self.W["action_out_proj.weight"], self.W["action_out_proj.bias"])

    def velocity_cached(self, kvs, valid, state, x_t, t):
        """The inference form: the expert alone over the suffix, attending to the cached prefix K/V."""
        g = self.g
        suffix = suffix_embed(self.W, g, state, x_t, t)
        p = valid.shape[0]
        pad = torch.cat([valid, torch.ones(g.suffix_len, dtype=torch.bool, device=valid.device)])
        ar = torch.cat([torch.zeros(p, dtype=torch.long, device=valid.device), suffix_ar(g, valid.device)])
        mask = additive(att_2d(pad, ar)[p:], x_t.dtype)
        pos = (torch.cumsum(pad.long(), 0) - 1)[p:]
        outs, _ = self.gemma([(EXPERT_PREFIX, g.expert, suffix)], mask, pos, cache=kvs)
        return linear(outs[0][1:], self.W["action_out_proj.weight"], self.W["action_out_proj.bias"])

    def run(self, inp, num_steps):
        tokens = self.vision_tokens(inp.images)
        prefix = inp.prefix_embed(tokens)
        kvs = self.prefix_kv(prefix, inp.prefix_valid)
        times, dt = flow_times(num_steps)
        v1 = self.velocity_joint(prefix, inp.prefix_valid, inp.state, inp.noise, 1.0)
        x = inp.noise.clone()
        for t in times:
            x = x + dt * self.velocity_joint(prefix, inp.prefix_valid, inp.state, x, t)
        return dict(tokens=tokens, kv=[(k, v) for k, v in kvs], velocity=v1, chunk=x)


# ---- the transformers reference ------------------------------------------------------------------

def _set_eager(config):
    for attr in ("_attn_implementation", "attn_implementation"):
        try:
            setattr(config, attr, "eager")
        except Exception:  # noqa: BLE001 - a read-only attribute in some versions
            pass


def _make_config(cls, required, optional):
    """cls(**required, **optional), dropping optional keys this transformers version rejects (a
    strict config class); every optional key it took or not is then set as an attribute where possible."""
    optional = dict(optional)
    while True:
        try:
            cfg = cls(**required, **optional)
            break
        except TypeError as e:
            bad = [k for k in optional if f"'{k}'" in str(e)]
            if not bad:
                raise
            for k in bad:
                optional.pop(k)
    _set_eager(cfg)
    return cfg


def _align_prefix(module, state_dict):
    """The checkpoint's keys renamed to the module's own: transformers versions differ in whether a
    wrapper's submodule name (SiglipVisionModel's `vision_model.`) is part of its state-dict keys,
    so a leading component is dropped or added when that makes the keys match."""
    want = set(module.state_dict().keys())
    have = set(state_dict)
    if have & want:
        return state_dict
    heads = {k.split(".", 1)[0] for k in have if "." in k}
    if len(heads) == 1:  # e.g. every key starts with "vision_model."
        head = heads.pop() + "."
        stripped = {k[len(head):]: t for k, t in state_dict.items()}
        if set(stripped) & want:
            return stripped
    heads = {k.split(".", 1)[0] for k in want if "." in k}
    if len(heads) == 1:
        head = heads.pop() + "."
        added = {head + k: t for k, t in state_dict.items()}
        if set(added) & want:
            return added
    return state_dict


def _load_exact(module, state_dict, allowed_missing, what):
    state_dict = _align_prefix(module, state_dict)
    result = module.load_state_dict(state_dict, strict=False)
    missing, unexpected = list(result.missing_keys), list(result.unexpected_keys)
    bad = [k for k in missing if not any(re.search(p, k) for p in allowed_missing)]
    if bad or unexpected:
        raise RuntimeError(f"{what}: weights do not map onto transformers' module: missing {bad[:5]}, "
                           f"unexpected {unexpected[:5]}")


def _cache_layers(cache, depth):
    """Per-layer (K, V) [B, NKV, T, HD] of a transformers cache, whatever its API."""
    out = []
    for i in range(depth):
        if hasattr(cache, "layers") and not isinstance(cache, (tuple, list)):
            layer = cache.layers[i]
            out.append((layer.keys, layer.values))
        elif hasattr(cache, "key_cache"):
            out.append((cache.key_cache[i], cache.value_cache[i]))
        else:
            out.append((cache[i][0], cache[i][1]))
    return out


class HFPi0:
    name = "hf"

    def __init__(self, g, W, dtype, device):
        import transformers
        from transformers import GemmaConfig, GemmaModel, SiglipVisionConfig, SiglipVisionModel
        self.g, self.W, self.dtype, self.device = g, W, dtype, device
        self.version = transformers.__version__
        self.notes = []
        v = g.vision
        vcfg = _make_config(SiglipVisionConfig, dict(
            hidden_size=v.width, intermediate_size=v.mlp_dim, num_hidden_layers=v.depth, num_attention_heads=v.num_heads,
            num_channels=3, image_size=v.image_size, patch_size=v.patch_size, hidden_act="gelu_pytorch_tanh",
            layer_norm_eps=v.layer_norm_eps), dict(attention_dropout=0.0, vision_use_head=False,
                                                   attn_implementation="eager"))
        self.siglip = SiglipVisionModel(vcfg).to(device=device, dtype=dtype).eval()
        sd = {k[len(VISION_TOWER):]: t for k, t in W.items() if k.startswith(VISION_TOWER)}
        _load_exact(self.siglip, sd, [r"position_ids$", r"(^|\.)head\."], "SiglipVisionModel")
        if hasattr(getattr(self.siglip, "vision_model", self.siglip), "head"):
            self.notes.append("SigLIP has a pooling head despite vision_use_head=False (unused: last_hidden_state is read)")
        self.llm = self._gemma(GemmaConfig, GemmaModel, g.llm, LLM_PREFIX, "prefix LM")
        self.expert = self._gemma(GemmaConfig, GemmaModel, g.expert, EXPERT_PREFIX, "action expert")
        self.llm_in_scale = self._input_scale(self.llm, g.llm, "prefix LM")
        self.expert_in_scale = self._input_scale(self.expert, g.expert, "action expert")
        self._check_custom_mask(self.llm, g.llm, "prefix LM")
        self._check_custom_mask(self.expert, g.expert, "action expert")
        impls = {getattr(m.config, "_attn_implementation", "?") for m in (self.siglip, self.llm, self.expert)}
        self.notes.append(f"attention implementation: {', '.join(sorted(str(i) for i in impls))}")

    def _gemma(self, GemmaConfig, GemmaModel, c, prefix, what):
        required = dict(vocab_size=2, hidden_size=c.width, intermediate_size=c.mlp_dim, num_hidden_layers=c.depth,
                        num_attention_heads=c.num_heads, num_key_value_heads=c.num_kv_heads, head_dim=c.head_dim,
                        rms_norm_eps=c.rms_norm_eps)
        optional = dict(hidden_act="gelu_pytorch_tanh", hidden_activation="gelu_pytorch_tanh",
                        max_position_embeddings=8192, attention_bias=False, attention_dropout=0.0, pad_token_id=0,
                        bos_token_id=1, eos_token_id=1, attn_implementation="eager", use_cache=True)
        params = inspect.signature(GemmaConfig.__init__).parameters
        if "rope_parameters" in params:  # transformers 5
            optional["rope_parameters"] = {"rope_type": "default", "rope_theta": self.g.rope_theta}
        else:
            optional["rope_theta"] = self.g.rope_theta
        cfg = _make_config(GemmaConfig, required, optional)
        model = GemmaModel(cfg).to(device=self.device, dtype=self.dtype).eval()
        # RMSNorm form, on a zero weight: (1 + w) gives the plain normalized x, w gives zeros.
        norm = model.norm
        x = torch.randn(3, c.width, dtype=self.dtype, device=self.device)
        with torch.no_grad():
            saved = norm.weight.detach().clone()
            norm.weight.zero_()
            y = norm(x)
            norm.weight.copy_(saved)
        plain = x * torch.rsqrt((x * x).mean(-1, keepdim=True) + c.rms_norm_eps)
        if rel_l2(y, plain) < 1e-5:
            offset = 0.0
        elif float(y.abs().max()) == 0.0:
            offset = 1.0
            self.notes.append(f"{what}: GemmaRMSNorm multiplies by w, not 1 + w: loading 1 + w")
        else:
            raise RuntimeError(f"{what}: GemmaRMSNorm is neither the (1 + w) nor the w form")
        # The MLP activation.
        act = model.layers[0].mlp.act_fn
        probe = torch.linspace(-4, 4, 101, dtype=self.dtype, device=self.device)
        if rel_l2(act(probe), F.gelu(probe, approximate="tanh")) > 1e-6:
            raise RuntimeError(f"{what}: the MLP activation is not gelu (tanh approximation)")
        # RoPE inverse frequencies.
        rot = getattr(model, "rotary_emb", None) or getattr(model.layers[0].self_attn, "rotary_emb", None)
        if rot is not None and hasattr(rot, "inv_freq"):
            hd = c.head_dim
            want = 1.0 / (self.g.rope_theta ** (torch.arange(0, hd, 2, dtype=torch.float64) / hd))
            got = rot.inv_freq.detach().to("cpu", torch.float64)
            if got.shape != want.shape or rel_l2(got, want) > 1e-6:
                raise RuntimeError(f"{what}: RoPE inverse frequencies differ from theta {self.g.rope_theta}")
        else:
            self.notes.append(f"{what}: no rotary_emb.inv_freq to check (the self-test covers RoPE)")
        sd = {k[len(prefix):]: t for k, t in self.W.items() if k.startswith(prefix)}
        if offset:
            sd = {k: (t + offset if k.endswith("layernorm.weight") or k == "norm.weight" else t) for k, t in sd.items()}
        # embed_tokens is never used (inputs_embeds are given); rotary buffers are computed, not loaded.
        _load_exact(model, sd, [r"^embed_tokens\.", r"(^|\.)rotary_emb\.", r"inv_freq$"], f"GemmaModel ({what})")
        return model

    def _input_scale(self, model, c, what):
        """What GemmaModel.forward multiplies inputs_embeds by before the first layer (1 or √hidden)."""
        seen = {}
        layer = model.layers[0]
        forward = layer.forward

        def spy(*args, **kwargs):  # records the first layer's input, whatever the call convention
            seen["x"] = (args[0] if args else kwargs["hidden_states"]).detach().clone()
            return forward(*args, **kwargs)

        layer.forward = spy
        try:
            x = torch.randn(1, 3, c.width, dtype=self.dtype, device=self.device)
            mask = torch.zeros(1, 1, 3, 3, dtype=self.dtype, device=self.device)
            pos = torch.arange(3, device=self.device)[None]
            with torch.no_grad():
                model(inputs_embeds=x, attention_mask=mask, position_ids=pos, use_cache=False)
        finally:
            del layer.forward  # back to the class's method
        ratio = float(seen["x"].norm() / x.norm())
        if abs(ratio - 1.0) < 1e-6:
            scale = 1.0
        elif abs(ratio - math.sqrt(c.width)) / math.sqrt(c.width) < 1e-5:
            scale = ratio
            self.notes.append(f"{what}: GemmaModel scales inputs_embeds by sqrt({c.width}) = {ratio:.6f} "
                              "(transformers < 5.4): pre-dividing")
        else:
            raise RuntimeError(f"{what}: GemmaModel multiplies inputs_embeds by {ratio}, expected 1 or sqrt(hidden)")
        return scale

    def _check_custom_mask(self, model, c, what):
        """A 4D additive mask must be used as given: keys it hides are hidden, keys it shows (later
        positions included: no causal mask) are seen."""
        x = torch.randn(1, 4, c.width, dtype=self.dtype, device=self.device)
        y = x.clone()
        y[0, 3] += 1.0
        pos = torch.arange(4, device=self.device)[None]
        zero = torch.zeros(1, 1, 4, 4, dtype=self.dtype, device=self.device)
        hide = zero.clone()
        hide[0, 0, 0, 1:] = NEG
        with torch.no_grad():
            run = lambda inp, m: model(inputs_embeds=inp, attention_mask=m, position_ids=pos,  # noqa: E731
                                       use_cache=False).last_hidden_state[0, 0]
            hidden_same = rel_l2(run(x, hide), run(y, hide))
            shown_diff = rel_l2(run(x, zero), run(y, zero))
        if hidden_same > 1e-12 or shown_diff < 1e-6:
            raise RuntimeError(f"{what}: GemmaModel does not use a custom 4D mask as given (hidden key changed the "
                               f"output by {hidden_same:.2e}; a shown later key by {shown_diff:.2e})")

    def vision_tokens(self, images):
        out = self.siglip(pixel_values=images).last_hidden_state
        return linear(out, self.W[PROJECTOR + "weight"], self.W[PROJECTOR + "bias"])

    def prefix_kv(self, prefix_embed, valid):
        zeros = torch.zeros(valid.shape[0], dtype=torch.long, device=valid.device)
        mask = additive(att_2d(valid, zeros), self.dtype)[None, None]
        pos = (torch.cumsum(valid.long(), 0) - 1)[None]
        out = self.llm(inputs_embeds=(prefix_embed / self.llm_in_scale)[None], attention_mask=mask,
                       position_ids=pos, use_cache=True)
        if out.past_key_values is None:
            raise RuntimeError("GemmaModel returned no cache with use_cache=True")
        return _cache_layers(out.past_key_values, self.g.llm.depth)

    def _fresh_cache(self, kvs):
        from transformers.cache_utils import DynamicCache
        try:
            cache = DynamicCache(config=self.expert.config)
        except TypeError:
            cache = DynamicCache()
        for i, (k, v) in enumerate(kvs):
            cache.update(k.clone(), v.clone(), i)
        return cache

    def velocity(self, kvs, valid, state, x_t, t):
        g = self.g
        suffix = suffix_embed(self.W, g, state, x_t, t)
        p = valid.shape[0]
        pad = torch.cat([valid, torch.ones(g.suffix_len, dtype=torch.bool, device=valid.device)])
        ar = torch.cat([torch.zeros(p, dtype=torch.long, device=valid.device), suffix_ar(g, valid.device)])
        mask = additive(att_2d(pad, ar)[p:], self.dtype)[None, None]
        pos = (torch.cumsum(pad.long(), 0) - 1)[p:][None]
        out = self.expert(inputs_embeds=(suffix / self.expert_in_scale)[None], attention_mask=mask, position_ids=pos,
                          past_key_values=self._fresh_cache(kvs), use_cache=True)
        h = out.last_hidden_state[0]  # GemmaModel applies the final norm
        return linear(h[1:], self.W["action_out_proj.weight"], self.W["action_out_proj.bias"])

    def run(self, inp, num_steps):
        tokens = self.vision_tokens(inp.images)
        prefix = inp.prefix_embed(tokens)
        kvs = self.prefix_kv(prefix, inp.prefix_valid)
        times, dt = flow_times(num_steps)
        v1 = self.velocity(kvs, inp.prefix_valid, inp.state, inp.noise, 1.0)
        x = inp.noise.clone()
        for t in times:
            x = x + dt * self.velocity(kvs, inp.prefix_valid, inp.state, x, t)
        # [B, NKV, P, HD] -> [P, NKV, HD], as the explicit reference's.
        return dict(tokens=tokens, kv=[(k[0].transpose(0, 1), v[0].transpose(0, 1)) for k, v in kvs], velocity=v1,
                    chunk=x)


# ---- comparison ----------------------------------------------------------------------------------

def rel_l2(a, b):
    a = torch.as_tensor(np.array(a)) if isinstance(a, np.ndarray) else a.detach()
    b = torch.as_tensor(np.array(b)) if isinstance(b, np.ndarray) else b.detach()
    a, b = a.to("cpu", torch.float64), b.to("cpu", torch.float64)
    if a.shape != b.shape:
        raise RuntimeError(f"shape mismatch: {tuple(a.shape)} vs {tuple(b.shape)}")
    if not torch.isfinite(a).all() or not torch.isfinite(b).all():
        return float("nan")
    nb = float(b.norm())
    return float((a - b).norm()) / (nb if nb > 0 else 1.0)


def compare_dump(g, W, refs, dump_path, tol_arg, dtype, device):
    d, meta = read_safetensors(dump_path)
    need = ["prompt_ids", "prompt_mask", "image_slots", "images", "image_tokens", "prefix_k", "prefix_v", "state",
            "noise", "velocity", "chunk"]
    missing = [n for n in need if n not in d]
    if missing:
        raise UsageError(f"{dump_path}: not a blurr-dump file (missing {missing})")
    if "config" in meta:
        dg = Geometry(json.loads(meta["config"]))
        for field in ("vocab_size", "action_dim", "horizon", "max_token_len"):
            if getattr(dg, field) != getattr(g, field):
                raise UsageError(f"{dump_path}: {field} {getattr(dg, field)} differs from the checkpoint's "
                                 f"{getattr(g, field)}: was the dump made on this checkpoint?")
        for part in ("vision", "llm", "expert"):
            if vars(getattr(dg, part)) != vars(getattr(g, part)):
                raise UsageError(f"{dump_path}: {part} geometry differs from the checkpoint's")
    precision = meta.get("precision", "fp32")
    tol = tol_arg if tol_arg is not None else (1e-4 if precision == "fp32" else 3e-2)
    num_steps = int(meta.get("num_steps", "10"))
    slots = [int(s) for s in d["image_slots"]]
    images = {slot: d["images"][i] for i, slot in enumerate(slots)}
    inp = Inputs(g, W_torch_cache(W, dtype, device), images, d["prompt_ids"], d["prompt_mask"], d["state"], d["noise"],
                 dtype, device)
    valid_idx = torch.nonzero(inp.prefix_valid).flatten().cpu()
    p = d["prefix_k"].shape[1]
    if p != valid_idx.numel():
        raise UsageError(f"{dump_path}: the engine's prefix has {p} rows but the observation has {valid_idx.numel()} "
                         "valid tokens (dumps are made with the exact compaction shortcut on)")
    if "times" in d:
        want, _ = flow_times(num_steps)
        if not np.array_equal(np.asarray(d["times"], dtype=np.float32), np.asarray(want, dtype=np.float32)):
            raise UsageError(f"{dump_path}: the engine's flow times {list(d['times'])} differ from openpi's {want}")
    rows = []  # (quantity, {ref: err})
    outs = {}
    for ref in refs:
        start = time.time()
        with torch.no_grad():
            outs[ref.name] = ref.run(inp, num_steps)
        log(f"  {ref.name} reference: {time.time() - start:.1f} s")
    engine_tokens = d["image_tokens"].reshape(len(slots), g.tokens_per_image, -1)

    def add(name, engine, pick):
        rows.append((name, {r: rel_l2(engine, pick(o)) for r, o in outs.items()}))

    add("vision tokens", engine_tokens, lambda o: o["tokens"].cpu()[slots])
    nkv, hd = g.llm.num_kv_heads, g.llm.head_dim
    for layer in range(g.llm.depth):
        add(f"prefix K layer {layer}", d["prefix_k"][layer],
            lambda o, l=layer: o["kv"][l][0].cpu()[valid_idx].reshape(p, nkv * hd))
        add(f"prefix V layer {layer}", d["prefix_v"][layer],
            lambda o, l=layer: o["kv"][l][1].cpu()[valid_idx].reshape(p, nkv * hd))
    add("velocity (1 step, t=1)", d["velocity"], lambda o: o["velocity"])
    add(f"chunk ({num_steps} steps)", d["chunk"], lambda o: o["chunk"])
    agreement = None
    if "hf" in outs and "explicit" in outs:
        agreement = max(rel_l2(outs["hf"]["chunk"], outs["explicit"]["chunk"]),
                        rel_l2(outs["hf"]["velocity"], outs["explicit"]["velocity"]),
                        rel_l2(outs["hf"]["tokens"], outs["explicit"]["tokens"]))
    return dict(dump=dump_path, precision=precision, device=meta.get("device", "?"), options=meta.get("options", "?"),
                tol=tol, rows=rows, refs_agreement=agreement)


_W_CACHE = {}


def W_torch_cache(W, dtype, device):
    key = (id(W), dtype, str(device))
    if key not in _W_CACHE:
        _W_CACHE[key] = {k: torch.as_tensor(np.asarray(v, dtype=np.float64)).to(device=device, dtype=dtype)
                         for k, v in W.items() if k != EMBEDDING}
        _W_CACHE[key][EMBEDDING] = W[EMBEDDING]  # stays a host numpy table (rows gathered per prompt)
    return _W_CACHE[key]


def print_report(result, ref_names):
    print(f"\n{result['dump']}: {result['device']}, {result['precision']}, {result['options']}; tol {result['tol']:g}")
    header = f"  {'quantity':<26}" + "".join(f" {('vs ' + r):>14}" for r in ref_names) + "  status"
    print(header)
    ok_all = True
    for name, errs in result["rows"]:
        ok = all(e == e and e <= result["tol"] for e in errs.values())  # NaN never passes
        ok_all &= ok
        print(f"  {name:<26}" + "".join(f" {errs[r]:>14.3e}" for r in ref_names) + ("  ok" if ok else "  FAIL"))
    if result["refs_agreement"] is not None:
        print(f"  hf vs explicit references (max rel L2 of tokens, velocity, chunk): {result['refs_agreement']:.3e}")
    return ok_all


# ---- self-test -----------------------------------------------------------------------------------

def self_test(args, dtype, device):
    g = Geometry({"preset": "pi0-tiny"})
    log(f"self-test on random weights: {g.describe()}")
    W_np = random_weights(g, seed=args.seed)
    W = W_torch_cache(W_np, dtype, device)
    rng = np.random.default_rng(args.seed)
    s = g.vision.image_size
    images = {0: rng.uniform(-1, 1, size=(3, s, s))}  # slot 1 absent: black, masked
    n_text = 7
    ids = np.zeros(g.max_token_len, dtype=np.int32)
    ids[:n_text] = rng.integers(3, g.vocab_size, size=n_text)
    ids[0] = 2
    mask = np.zeros(g.max_token_len, dtype=np.uint8)
    mask[:n_text] = 1
    state = rng.normal(size=g.action_dim)
    noise = rng.normal(size=(g.horizon, g.action_dim))
    inp = Inputs(g, W, images, ids, mask, state, noise, dtype, device)
    ex = ExplicitPi0(g, W)
    results = []
    tol = args.tol if args.tol is not None else 1e-6

    def check(name, err, limit=tol, at_least=False):
        results.append((name, err, limit, at_least))

    with torch.no_grad():
        tokens = ex.vision_tokens(inp.images)
        prefix = inp.prefix_embed(tokens)
        kvs = ex.prefix_kv(prefix, inp.prefix_valid)
        for t in (1.0, 0.4):
            check(f"explicit: cached expert step = joint pass (t={t})",
                  rel_l2(ex.velocity_cached(kvs, inp.prefix_valid, inp.state, inp.noise, t),
                         ex.velocity_joint(prefix, inp.prefix_valid, inp.state, inp.noise, t)), 1e-10)
        # Compaction: dropping masked rows (keeping positions) changes nothing.
        keep = torch.nonzero(inp.prefix_valid).flatten()
        compact = ex.velocity_joint(prefix[keep], inp.prefix_valid[keep], inp.state, inp.noise, 1.0)
        full = ex.velocity_joint(prefix, inp.prefix_valid, inp.state, inp.noise, 1.0)
        check("explicit: compacted prefix = full layout", rel_l2(compact, full), 1e-10)
        # Masked tokens have no effect: perturb the padding text rows and the absent camera's image.
        bumped = prefix.clone()
        bumped[~inp.prefix_valid] += 3.0
        check("explicit: masked rows have no effect",
              rel_l2(ex.velocity_joint(bumped, inp.prefix_valid, inp.state, inp.noise, 1.0), full), 1e-12)
        # The suffix sees the prefix at all (a sanity check of the mask's direction).
        moved = prefix.clone()
        moved[keep[-1]] += 1.0
        check("explicit: a valid prefix row does change the velocity",
              rel_l2(ex.velocity_joint(moved, inp.prefix_valid, inp.state, inp.noise, 1.0), full), 1e-6, at_least=True)
        exo = ex.run(inp, 3)
    hf = None
    if args.reference != "explicit":
        hf = make_hf(g, W, dtype, device)
        if hf is None:
            return 3
        with torch.no_grad():
            hfo = hf.run(inp, 3)
            hf_tol = max(tol, 1e-5)  # transformers' GemmaRMSNorm computes in float32 whatever the dtype
            check("hf vs explicit: vision tokens", rel_l2(hfo["tokens"], exo["tokens"]), hf_tol)
            for layer in range(g.llm.depth):
                check(f"hf vs explicit: prefix K layer {layer}",
                      rel_l2(hfo["kv"][layer][0][keep], exo["kv"][layer][0][keep]), hf_tol)
                check(f"hf vs explicit: prefix V layer {layer}",
                      rel_l2(hfo["kv"][layer][1][keep], exo["kv"][layer][1][keep]), hf_tol)
            check("hf cached step vs explicit joint pass (t=1)", rel_l2(hfo["velocity"], exo["velocity"]), hf_tol)
            check("hf vs explicit: chunk (3 steps)", rel_l2(hfo["chunk"], exo["chunk"]), hf_tol)
            hkv = hf.prefix_kv(prefix, inp.prefix_valid)
            bumped_kv = hf.prefix_kv(bumped, inp.prefix_valid)
            check("hf: masked rows have no effect",
                  rel_l2(hf.velocity(bumped_kv, inp.prefix_valid, inp.state, inp.noise, 1.0),
                         hf.velocity(hkv, inp.prefix_valid, inp.state, inp.noise, 1.0)), hf_tol)
        for note in hf.notes:
            log(f"  note: {note}")
    print(f"\nself-test ({'explicit only' if hf is None else 'transformers ' + hf.version}, {dtype}, {device}):")
    ok_all = True
    for name, err, limit, at_least in results:
        ok = err == err and (err >= limit if at_least else err <= limit)
        ok_all &= ok
        print(f"  {name:<62} {err:>11.3e}  ({'>=' if at_least else '<='} {limit:.0e})  {'ok' if ok else 'FAIL'}")
    print("self-test:", "PASS" if ok_all else "FAIL")
    return 0 if ok_all else 1


def make_hf(g, W, dtype, device):
    try:
        import transformers  # noqa: F401
    except ImportError:
        log("transformers is not installed: run with --reference explicit, or install it")
        return None
    start = time.time()
    hf = HFPi0(g, W, dtype, device)
    log(f"  transformers {hf.version} modules built and checked in {time.time() - start:.1f} s "
        f"(input scale: prefix {hf.llm_in_scale:g}, expert {hf.expert_in_scale:g})")
    return hf


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="checkpoint directory the dumps were made from")
    ap.add_argument("--dump", action="append", default=[], help="blurr-dump file (repeatable)")
    ap.add_argument("--self-test", action="store_true", help="check the references on random tiny weights, no dump")
    ap.add_argument("--reference", choices=["both", "hf", "explicit"], default="both")
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64", help="dtype of the references")
    ap.add_argument("--device", default="auto", help="torch device: auto (cuda when available), cpu, cuda, cuda:N")
    ap.add_argument("--tol", type=float, default=None,
                    help="pass threshold on every rel L2 (default: 1e-4 for fp32 dumps, 3e-2 for bf16; self-test 1e-6)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the self-test's random weights and inputs")
    ap.add_argument("--json_out", help="write the results as JSON to this file")
    args = ap.parse_args(argv)
    if torch is None:
        log(f"hf_reference_check needs numpy and torch: {_IMPORT_ERROR}")
        return 3
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    dtype = torch.float64 if args.dtype == "float64" else torch.float32
    # float32 references must not silently run on TF32 tensor cores.
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    try:
        torch.set_float32_matmul_precision("highest")
    except AttributeError:
        pass
    try:
        if args.self_test:
            return self_test(args, dtype, device)
        if not args.checkpoint or not args.dump:
            raise UsageError("give --checkpoint DIR and at least one --dump FILE (or --self-test)")
        start = time.time()
        W, config = read_checkpoint(args.checkpoint)
        if "blurr" not in config:
            raise UsageError(f"{args.checkpoint}/config.json has no \"blurr\" block giving the geometry")
        g = Geometry(config["blurr"])
        check_weights(g, W)
        log(f"checkpoint {args.checkpoint}: {g.describe()} ({time.time() - start:.1f} s); references in {dtype} on {device}")
        Wt = W_torch_cache(W, dtype, device)
        refs = []
        if args.reference in ("both", "hf"):
            hf = make_hf(g, Wt, dtype, device)
            if hf is None:
                return 3
            for note in hf.notes:
                log(f"  note: {note}")
            refs.append(hf)
        if args.reference in ("both", "explicit"):
            refs.append(ExplicitPi0(g, Wt))
        ok_all = True
        report = []
        for path in args.dump:
            result = compare_dump(g, W, refs, path, args.tol, dtype, device)
            ok_all &= print_report(result, [r.name for r in refs])
            report.append(result)
        summary = {
            "pass": ok_all,
            "transformers": getattr(refs[0], "version", None) if refs and refs[0].name == "hf" else None,
            "dtype": args.dtype,
            "device": str(device),
            "dumps": [{"dump": r["dump"], "precision": r["precision"], "device": r["device"], "tol": r["tol"],
                       "max_err": {ref.name: max(e[ref.name] for _, e in r["rows"]) for ref in refs},
                       "velocity_err": dict(r["rows"][-2][1]), "chunk_err": dict(r["rows"][-1][1]),
                       "refs_agreement": r["refs_agreement"],
                       "pass": all(v == v and v <= r["tol"] for _, e in r["rows"] for v in e.values())}
                      for r in report],
        }
        if args.json_out:
            with open(args.json_out, "w") as f:
                json.dump(summary, f, indent=2)
        print("\nreference check:", "PASS" if ok_all else "FAIL")
        return 0 if ok_all else 1
    except UsageError as e:
        log(f"hf_reference_check: {e}")
        return 2


if __name__ == "__main__":
    sys.exit(main())

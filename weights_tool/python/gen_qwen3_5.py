#!/usr/bin/env python3
"""Golden-reference generator for the Qwen3.5 VLM planner trunk (SPEC.md §2).

Builds a tiny, randomly initialised `Qwen3_5ForConditionalGeneration` (transformers 5.27.1) from CLI
arguments, re-randomises EVERY parameter (HF's init sets norms to 0/1, dt_bias to 1, biases to 0,
which would hide bugs), builds random images + the one-turn chat-template token sequence, runs the
base model (`model.model`, no lm_head) in float32 and writes, under kernels_tests/golden/qwen3_5/<case>/:

  config.json, model.safetensors        what `save_pretrained` writes (upstream tensor names); for
                                        --dtype bf16 every tensor is stored bf16 except
                                        `*.linear_attn.A_log` and `*.linear_attn.norm.weight` (f32),
                                        and the golden is computed from those bf16-rounded weights
  preprocessor_config.json              the tiny case's Qwen2VLImageProcessor settings
  golden.safetensors                    inputs, outputs and per-layer debug tensors (docs/golden/qwen3_5.md)

It also re-implements the whole forward independently (plain torch, sequential DeltaNet recurrence,
explicit interpolation / rotary / M-RoPE math as written in docs/golden/qwen3_5.md), run from the
weights read back from the written model.safetensors, and fails if it disagrees with transformers.

    /work/venv/bin/python weights_tool/python/gen_qwen3_5.py --all            # the 3 committed cases
    /work/venv/bin/python weights_tool/python/gen_qwen3_5.py --preset tiny_f32 --text-len 40 --case mine
"""

import argparse
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT_ROOT = REPO / "kernels_tests" / "golden" / "qwen3_5"

# Presets for the committed cases. Every field can be overridden on the CLI.
PRESETS = {
    # both layer types, GQA 2:1 in the full layer, L = 90 > 64 (DeltaNet crosses a chunk boundary),
    # one wide non-square image (4x6 patch grid, pos-embed side 5), head_dim 64 -> rotary dim 16 ->
    # 8 frequencies, mrope [3,3,2], theta 1e7 as in the real model
    "tiny_f32": dict(
        hidden=32, layer_types="linear,linear,linear,full", heads=2, kv_heads=1, head_dim=64,
        lin_k_heads=2, lin_v_heads=2, lin_k_dim=16, lin_v_dim=16, intermediate=48, vocab=128,
        rope_theta=1e7, vision_depth=2, vision_hidden=16, vision_heads=2, vision_intermediate=32,
        vision_patch=16, vision_pos_side=5, images="64x96", text_len=74, seed=1, dtype="f32",
    ),
    # bf16 storage, two images of different non-square sizes (tall 4x2 and wide 2x6 patch grids),
    # two full-attention layers with GQA 4:2 (q head h uses kv head h // 2), head_dim 32,
    # single-head ViT (head_dim 16)
    "tiny_bf16_two_images": dict(
        hidden=32, layer_types="linear,full,linear,full", heads=4, kv_heads=2, head_dim=32,
        lin_k_heads=2, lin_v_heads=2, lin_k_dim=16, lin_v_dim=16, intermediate=48, vocab=128,
        rope_theta=1e7, vision_depth=2, vision_hidden=16, vision_heads=1, vision_intermediate=32,
        vision_patch=16, vision_pos_side=7, images="64x32,32x96", text_len=21, seed=2, dtype="bf16",
    ),
    # linear value heads (4) > key heads (2), d_k != d_v, odd L, GQA 4:1, head_dim 32 (4 rotary
    # frequencies, mrope [2,1,1]), theta 1e4 so the H/W rotary axes are strongly exercised, patch 8
    "tiny_vheads": dict(
        hidden=32, layer_types="linear,linear,linear,full", heads=4, kv_heads=1, head_dim=32,
        lin_k_heads=2, lin_v_heads=4, lin_k_dim=16, lin_v_dim=8, intermediate=48, vocab=128,
        rope_theta=1e4, vision_depth=2, vision_hidden=16, vision_heads=2, vision_intermediate=32,
        vision_patch=8, vision_pos_side=4, images="48x32", text_len=37, seed=3, dtype="f32",
    ),
}


def token_ids(vocab):
    """Ids of the template tokens in a tiny vocab: the 16 highest ids are reserved, text ids are below."""
    base = vocab - 16
    return {
        "endoftext": base + 0,
        "im_start": base + 1,
        "im_end": base + 2,
        "vision_start": base + 3,
        "vision_end": base + 4,
        "image_pad": base + 5,
        "video_pad": base + 6,
        "user": base + 7,       # stands for the ordinary token "user" (846 in the real vocab)
        "assistant": base + 8,  # "assistant" (74455)
        "newline": base + 9,    # "\n" (198)
        "text_id_limit": base,  # random text ids are drawn from [0, text_id_limit)
    }


def mrope_section_for(rotary_dim):
    """Section [nT, nH, nW] that reproduces the real model's interleave over n = rotary_dim/2 freqs:
    frequency j -> T if j%3==0, H if j%3==1, W if j%3==2 (the 2B's n=32 gives [11, 11, 10])."""
    n = rotary_dim // 2
    return [len(range(0, n, 3)), len(range(1, n, 3)), len(range(2, n, 3))]


def parse_images(s):
    out = []
    for part in s.split(","):
        h, w = part.lower().split("x")
        out.append((int(h), int(w)))
    return out


# ----------------------------------------------------------------------------------------------
# model construction


def build_config(a):
    from transformers import Qwen3_5Config

    tids = token_ids(a.vocab)
    layer_types = [{"linear": "linear_attention", "full": "full_attention"}[t.strip()]
                   for t in a.layer_types.split(",")]
    rotary_dim = int(a.head_dim * 0.25)
    text = dict(
        vocab_size=a.vocab, hidden_size=a.hidden, intermediate_size=a.intermediate,
        num_hidden_layers=len(layer_types), layer_types=layer_types,
        num_attention_heads=a.heads, num_key_value_heads=a.kv_heads, head_dim=a.head_dim,
        linear_num_key_heads=a.lin_k_heads, linear_num_value_heads=a.lin_v_heads,
        linear_key_head_dim=a.lin_k_dim, linear_value_head_dim=a.lin_v_dim, linear_conv_kernel_dim=4,
        hidden_act="silu", rms_norm_eps=1e-6, max_position_embeddings=4096, attention_bias=False,
        tie_word_embeddings=True,
        rope_parameters=dict(rope_type="default", rope_theta=a.rope_theta, partial_rotary_factor=0.25,
                             mrope_interleaved=True, mrope_section=mrope_section_for(rotary_dim)),
        eos_token_id=tids["im_end"], pad_token_id=tids["endoftext"], bos_token_id=None,
    )
    vision = dict(
        depth=a.vision_depth, hidden_size=a.vision_hidden, num_heads=a.vision_heads,
        intermediate_size=a.vision_intermediate, hidden_act="gelu_pytorch_tanh", in_channels=3,
        patch_size=a.vision_patch, temporal_patch_size=2, spatial_merge_size=2,
        out_hidden_size=a.hidden, num_position_embeddings=a.vision_pos_side ** 2,
        rope_parameters=dict(rope_type="axial", rope_theta=10000.0),
    )
    cfg = Qwen3_5Config(
        text_config=text, vision_config=vision,
        image_token_id=tids["image_pad"], video_token_id=tids["video_pad"],
        vision_start_token_id=tids["vision_start"], vision_end_token_id=tids["vision_end"],
        tie_word_embeddings=True,
    )
    cfg._attn_implementation = "eager"
    cfg.text_config._attn_implementation = "eager"
    cfg.vision_config._attn_implementation = "eager"
    return cfg


# Parameters kept in float32 by the bf16 checkpoint (as upstream's published checkpoints do).
def keep_f32(name):
    return name.endswith("linear_attn.A_log") or name.endswith("linear_attn.norm.weight")


@torch.no_grad()
def rerandomize(model, seed):
    """Draw every parameter fresh, with scales that keep activations O(1)."""
    from transformers.models.qwen3_5 import modeling_qwen3_5 as M

    g = torch.Generator().manual_seed(seed)

    def normal(t, std, mean=0.0):
        t.copy_(torch.randn(t.shape, generator=g) * std + mean)

    def uniform(t, lo, hi):
        t.copy_(torch.rand(t.shape, generator=g) * (hi - lo) + lo)

    done = set()
    for mname, m in model.named_modules():
        own = {n: p for n, p in m.named_parameters(recurse=False)}
        if not own or all(id(p) in done for p in own.values()):
            continue  # no parameters, or tied to ones already drawn (lm_head == embed_tokens)
        if isinstance(m, torch.nn.Linear):
            gain = 0.5 if mname.endswith("in_proj_a") else 1.0  # keep softplus(a + dt_bias) moderate
            normal(m.weight, gain / math.sqrt(m.in_features))
            if m.bias is not None:
                normal(m.bias, 0.1)
        elif isinstance(m, torch.nn.Conv3d):  # vision patch embed
            fan_in = m.weight[0].numel()
            normal(m.weight, 1.0 / math.sqrt(fan_in))
            normal(m.bias, 0.1)
        elif isinstance(m, torch.nn.Conv1d):  # DeltaNet depthwise causal conv, no bias
            normal(m.weight, 1.0 / math.sqrt(m.kernel_size[0]))
            assert m.bias is None
        elif isinstance(m, torch.nn.Embedding):
            normal(m.weight, 1.0 if "embed_tokens" in mname else 0.5)
        elif isinstance(m, torch.nn.LayerNorm):
            uniform(m.weight, 0.7, 1.3)
            normal(m.bias, 0.1)
        elif isinstance(m, M.Qwen3_5RMSNorm):  # scales by (1 + w)
            uniform(m.weight, -0.4, 0.4)
        elif isinstance(m, M.Qwen3_5RMSNormGated):  # scales by plain w
            uniform(m.weight, 0.5, 1.5)
        elif isinstance(m, M.Qwen3_5GatedDeltaNet):
            # per-step decay exp(g), g = -exp(A_log) * softplus(a + dt_bias): spread over heads from
            # ~0.99 (state survives a whole 64-chunk) to ~0.3
            m.A_log.copy_(torch.empty(m.A_log.shape).uniform_(math.log(0.02), math.log(1.5), generator=g))
            uniform(m.dt_bias, -3.0, 0.5)
        else:
            raise RuntimeError(f"no re-randomisation rule for {mname} ({type(m).__name__})")
        for n, p in own.items():
            done.add(id(p))
    missing = [n for n, p in model.named_parameters() if id(p) not in done]
    assert not missing, missing


# ----------------------------------------------------------------------------------------------
# inputs


def preprocess_numpy(img_u8, patch, temporal=2, merge=2):
    """Qwen2-VL/3.5 preprocessing of an image whose sides are multiples of patch*merge (so smart_resize
    is the identity): rescale as transformers' PIL backend does (f64 multiply by 1/255, cast to f32),
    normalize with mean = std = 0.5 in f32, duplicate in time, patchify merge-block-major.
    Returns (pixel_values [gh*gw, 3*temporal*patch*patch] f32, (1, gh, gw))."""
    h, w, c = img_u8.shape
    x = (img_u8.astype(np.float64) * (1 / 255)).astype(np.float32)
    x = (x - np.float32(0.5)) / np.float32(0.5)
    x = x.transpose(2, 0, 1)  # CHW
    gh, gw = h // patch, w // patch
    x = x.reshape(c, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.transpose(1, 4, 2, 5, 0, 3, 6)  # [bh, bw, mh, mw, c, py, px]
    x = np.broadcast_to(x[:, :, :, :, :, None], x.shape[:5] + (temporal,) + x.shape[5:])
    return np.ascontiguousarray(x.reshape(gh * gw, c * temporal * patch * patch)), (1, gh, gw)


def make_image_processor(patch, min_pixels):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    return Qwen2VLImageProcessorPil(
        patch_size=patch, temporal_patch_size=2, merge_size=2, image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5], size={"shortest_edge": min_pixels, "longest_edge": 16777216},
    )


def build_inputs(a, rng):
    tids = token_ids(a.vocab)
    factor = a.vision_patch * 2
    images = []
    for (h, w) in parse_images(a.images):
        assert h % factor == 0 and w % factor == 0, f"image sides must be multiples of {factor}"
        images.append(rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8))
    pv, grids = [], []
    for img in images:
        p, gthw = preprocess_numpy(img, a.vision_patch)
        pv.append(p)
        grids.append(gthw)
    pixel_values = np.concatenate(pv, 0)
    grid = np.array(grids, dtype=np.int64)

    ids = [tids["im_start"], tids["user"], tids["newline"]]
    for (_, gh, gw) in grids:
        ids += [tids["vision_start"]] + [tids["image_pad"]] * (gh * gw // 4) + [tids["vision_end"]]
    ids += rng.integers(0, tids["text_id_limit"], size=a.text_len).tolist()
    ids += [tids["im_end"], tids["newline"], tids["im_start"], tids["assistant"], tids["newline"]]
    input_ids = np.array([ids], dtype=np.int64)
    mm = (input_ids == tids["image_pad"]).astype(np.int64)
    return images, pixel_values, grid, input_ids, mm


# ----------------------------------------------------------------------------------------------
# independent reference (what docs/golden/qwen3_5.md describes), from a flat {name: f32 tensor} dict


def rms1p(x, w, eps):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * (1.0 + w)


def rot_half(x):
    h = x.shape[-1] // 2
    return torch.cat([-x[..., h:], x[..., :h]], -1)


def ref_vision(W, vc, pixel_values, grid, dbg):
    P = "model.visual."
    D, nh = vc["hidden_size"], vc["num_heads"]
    hd = D // nh
    side = int(math.isqrt(vc["num_position_embeddings"]))
    m = vc["spatial_merge_size"]
    x = pixel_values @ W[P + "patch_embed.proj.weight"].reshape(D, -1).T + W[P + "patch_embed.proj.bias"]
    # per-patch (row, col) in merge-block-major order, bilinear align_corners pos-embed, rotary angles
    pos = W[P + "pos_embed.weight"]
    rows, cols, pe, seg = [], [], [], []
    for t, h, w in grid.tolist():
        r = torch.arange(h).view(h // m, m, 1, 1).expand(h // m, m, w // m, m).permute(0, 2, 1, 3).reshape(-1)
        c = torch.arange(w).view(1, 1, w // m, m).expand(h // m, m, w // m, m).permute(0, 2, 1, 3).reshape(-1)
        r, c = r.repeat(t), c.repeat(t)
        sr = r.float() * (side - 1) / max(h - 1, 1)
        sc = c.float() * (side - 1) / max(w - 1, 1)
        r0, c0 = sr.floor(), sc.floor()
        fr, fc = sr - r0, sc - c0
        r0, c0 = r0.long(), c0.long()
        r1, c1 = (r0 + 1).clamp(max=side - 1), (c0 + 1).clamp(max=side - 1)
        e = (((1 - fr) * (1 - fc))[:, None] * pos[r0 * side + c0] + ((1 - fr) * fc)[:, None] * pos[r0 * side + c1]
             + (fr * (1 - fc))[:, None] * pos[r1 * side + c0] + (fr * fc)[:, None] * pos[r1 * side + c1])
        rows.append(r), cols.append(c), pe.append(e)
        seg += [h * w] * t
    x = x + torch.cat(pe)
    dbg["vision_input"] = x.clone()
    rows, cols = torch.cat(rows).float(), torch.cat(cols).float()
    inv = 1.0 / (10000.0 ** (torch.arange(0, hd // 2, 2, dtype=torch.float32) / (hd // 2)))
    ang = torch.cat([rows[:, None] * inv, cols[:, None] * inv], -1)  # [N, hd/2] = [row*f | col*f]
    cos, sin = torch.cat([ang, ang], -1).cos()[:, None], torch.cat([ang, ang], -1).sin()[:, None]
    N = x.shape[0]
    for i in range(vc["depth"]):
        B = f"{P}blocks.{i}."
        y = F.layer_norm(x, (D,), W[B + "norm1.weight"], W[B + "norm1.bias"], 1e-6)
        qkv = (y @ W[B + "attn.qkv.weight"].T + W[B + "attn.qkv.bias"]).view(N, 3, nh, hd)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        q, k = q * cos + rot_half(q) * sin, k * cos + rot_half(k) * sin
        out, s0 = [], 0
        for n in seg:  # attention within one image (frame) only, non-causal
            qs, ks, vs = (z[s0:s0 + n].transpose(0, 1) for z in (q, k, v))
            a = torch.softmax(qs @ ks.transpose(1, 2) * hd ** -0.5, -1)
            out.append((a @ vs).transpose(0, 1).reshape(n, D))
            s0 += n
        x = x + torch.cat(out) @ W[B + "attn.proj.weight"].T + W[B + "attn.proj.bias"]
        y = F.layer_norm(x, (D,), W[B + "norm2.weight"], W[B + "norm2.bias"], 1e-6)
        y = F.gelu(y @ W[B + "mlp.linear_fc1.weight"].T + W[B + "mlp.linear_fc1.bias"], approximate="tanh")
        x = x + y @ W[B + "mlp.linear_fc2.weight"].T + W[B + "mlp.linear_fc2.bias"]
        dbg[f"vision_hidden.{i}"] = x.clone()
    y = F.layer_norm(x, (D,), W[P + "merger.norm.weight"], W[P + "merger.norm.bias"], 1e-6).reshape(-1, D * m * m)
    y = F.gelu(y @ W[P + "merger.linear_fc1.weight"].T + W[P + "merger.linear_fc1.bias"])
    return y @ W[P + "merger.linear_fc2.weight"].T + W[P + "merger.linear_fc2.bias"]


def ref_position_ids(ids, image_pad, grid, m=2):
    """[3, L]: text runs advance T=H=W together; an image run starting at s gives merged token (r, c)
    T=s, H=s+r, W=s+c; the next position is s + max(gh/m, gw/m)."""
    L = len(ids)
    pos = torch.zeros(3, L, dtype=torch.long)
    i, cur, img = 0, 0, 0
    while i < L:
        if ids[i] == image_pad:
            _, gh, gw = grid[img]
            hh, ww = gh // m, gw // m
            r = torch.arange(hh).repeat_interleave(ww)
            c = torch.arange(ww).repeat(hh)
            pos[0, i:i + hh * ww] = cur
            pos[1, i:i + hh * ww] = cur + r
            pos[2, i:i + hh * ww] = cur + c
            i += hh * ww
            cur += max(hh, ww)
            img += 1
        else:
            pos[:, i] = cur
            i += 1
            cur += 1
    return pos


def ref_text(W, tc, ids, image_pad, image_embeds, pos, dbg):
    P = "model.language_model."
    eps = tc["rms_norm_eps"]
    x = W[P + "embed_tokens.weight"][ids].clone()
    x[ids == image_pad] = image_embeds
    dbg["inputs_embeds"] = x.clone()
    L = x.shape[0]
    # M-RoPE tables
    hd = tc["head_dim"]
    rp = tc["rope_parameters"]
    rd = int(hd * rp["partial_rotary_factor"])
    inv = 1.0 / (rp["rope_theta"] ** (torch.arange(0, rd, 2, dtype=torch.float32) / rd))
    fr = pos.float()[:, :, None] * inv  # [3, L, rd/2]
    sec = rp["mrope_section"]
    f = fr[0].clone()
    f[:, 1:3 * sec[1]:3] = fr[1][:, 1:3 * sec[1]:3]
    f[:, 2:3 * sec[2]:3] = fr[2][:, 2:3 * sec[2]:3]
    cos, sin = torch.cat([f, f], -1).cos(), torch.cat([f, f], -1).sin()  # [L, rd]
    nh, nkv = tc["num_attention_heads"], tc["num_key_value_heads"]
    nk, nv = tc["linear_num_key_heads"], tc["linear_num_value_heads"]
    dk, dv, K = tc["linear_key_head_dim"], tc["linear_value_head_dim"], tc["linear_conv_kernel_dim"]
    causal = torch.full((L, L), float("-inf")).triu(1)
    for li, lt in enumerate(tc["layer_types"]):
        B = f"{P}layers.{li}."
        y = rms1p(x, W[B + "input_layernorm.weight"], eps)
        if lt == "full_attention":
            A = B + "self_attn."
            qg = (y @ W[A + "q_proj.weight"].T).view(L, nh, 2 * hd)
            q, gate = qg[..., :hd], qg[..., hd:].reshape(L, nh * hd)
            q = rms1p(q, W[A + "q_norm.weight"], eps)
            k = rms1p((y @ W[A + "k_proj.weight"].T).view(L, nkv, hd), W[A + "k_norm.weight"], eps)
            v = (y @ W[A + "v_proj.weight"].T).view(L, nkv, hd)
            c, s = cos[:, None], sin[:, None]
            q = torch.cat([q[..., :rd] * c + rot_half(q[..., :rd]) * s, q[..., rd:]], -1)
            k = torch.cat([k[..., :rd] * c + rot_half(k[..., :rd]) * s, k[..., rd:]], -1)
            k, v = k.repeat_interleave(nh // nkv, 1), v.repeat_interleave(nh // nkv, 1)  # q head h uses kv h//(nh/nkv)
            att = torch.softmax(torch.einsum("qhd,khd->hqk", q, k) * hd ** -0.5 + causal, -1)
            o = torch.einsum("hqk,khd->qhd", att, v).reshape(L, nh * hd) * torch.sigmoid(gate)
            y = o @ W[A + "o_proj.weight"].T
        else:
            A = B + "linear_attn."
            qkv = y @ W[A + "in_proj_qkv.weight"].T  # [L, 2*nk*dk + nv*dv] = [q | k | v]
            z = (y @ W[A + "in_proj_z.weight"].T).view(L, nv, dv)
            b = y @ W[A + "in_proj_b.weight"].T
            a_ = y @ W[A + "in_proj_a.weight"].T
            cw = W[A + "conv1d.weight"][:, 0, :]  # [C, K]
            xp = torch.cat([torch.zeros(K - 1, qkv.shape[1]), qkv], 0)
            conv = sum(cw[:, j] * xp[j:j + L] for j in range(K))  # out[t] = sum_j w[j] x[t-K+1+j]
            conv = F.silu(conv)
            q = conv[:, :nk * dk].view(L, nk, dk)
            k = conv[:, nk * dk:2 * nk * dk].view(L, nk, dk)
            v = conv[:, 2 * nk * dk:].view(L, nv, dv)
            beta = torch.sigmoid(b)
            g = -torch.exp(W[A + "A_log"]) * F.softplus(a_ + W[A + "dt_bias"])
            q, k = q.repeat_interleave(nv // nk, 1), k.repeat_interleave(nv // nk, 1)  # v head j uses k head j//(nv/nk)
            q = q * torch.rsqrt((q * q).sum(-1, keepdim=True) + 1e-6) * dk ** -0.5
            k = k * torch.rsqrt((k * k).sum(-1, keepdim=True) + 1e-6)
            S = torch.zeros(nv, dk, dv)
            o = torch.empty(L, nv, dv)
            for t in range(L):
                S = S * torch.exp(g[t])[:, None, None]
                d = beta[t][:, None] * (v[t] - torch.einsum("hkv,hk->hv", S, k[t]))
                S = S + k[t][:, :, None] * d[:, None, :]
                o[t] = torch.einsum("hkv,hk->hv", S, q[t])
            o = o * torch.rsqrt(o.pow(2).mean(-1, keepdim=True) + eps) * W[A + "norm.weight"] * F.silu(z)
            y = o.reshape(L, nv * dv) @ W[A + "out_proj.weight"].T
        x = x + y
        y = rms1p(x, W[B + "post_attention_layernorm.weight"], eps)
        Mp = B + "mlp."
        y = (F.silu(y @ W[Mp + "gate_proj.weight"].T) * (y @ W[Mp + "up_proj.weight"].T)) @ W[Mp + "down_proj.weight"].T
        x = x + y
        dbg[f"hidden_states.{li}"] = x.clone()
    return rms1p(x, W[P + "norm.weight"], eps)


# ----------------------------------------------------------------------------------------------


def run_case(a):
    from safetensors.torch import load_file, save_file
    from transformers import Qwen3_5ForConditionalGeneration

    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    out = Path(a.out_root) / a.case
    out.mkdir(parents=True, exist_ok=True)

    cfg = build_config(a)
    model = Qwen3_5ForConditionalGeneration(cfg).eval().float()
    rerandomize(model, a.seed)
    if a.dtype == "bf16":
        with torch.no_grad():
            for n, p in model.named_parameters():
                if not keep_f32(n):
                    p.copy_(p.to(torch.bfloat16).float())

    # --- checkpoint
    model.save_pretrained(out, safe_serialization=True)
    st_path = out / "model.safetensors"
    assert st_path.exists(), list(out.iterdir())
    sd = load_file(st_path)
    assert not any(k.startswith("lm_head") for k in sd), "embeddings should be tied"
    if a.dtype == "bf16":
        sd = {k: (v if keep_f32(k) else v.to(torch.bfloat16)).contiguous() for k, v in sd.items()}
        save_file(sd, st_path, metadata={"format": "pt"})
        cj = json.loads((out / "config.json").read_text())
        cj["dtype"] = "bfloat16"
        cj["text_config"]["dtype"] = "bfloat16"
        cj["vision_config"]["dtype"] = "bfloat16"
        (out / "config.json").write_text(json.dumps(cj, indent=2, sort_keys=True) + "\n")
    W = {k: v.float() for k, v in load_file(st_path).items()}

    # --- inputs
    images, pixel_values, grid, input_ids, mm = build_inputs(a, rng)
    proc = make_image_processor(a.vision_patch, min_pixels=(2 * a.vision_patch) ** 2)
    hf = proc(images=[im for im in images], return_tensors="np")
    pv_diff = float(np.abs(hf["pixel_values"] - pixel_values).max())
    assert np.array_equal(hf["image_grid_thw"], grid), (hf["image_grid_thw"], grid)
    assert pv_diff <= 1e-6, pv_diff
    pixel_values = hf["pixel_values"].astype(np.float32)  # the upstream processor's own output
    proc.save_pretrained(out)

    # --- upstream forward (float32) with hooks
    base = model.model
    tids = token_ids(a.vocab)
    caps = {}
    hooks = []
    for i, layer in enumerate(base.language_model.layers):
        hooks.append(layer.register_forward_hook(lambda m, i_, o, i=i: caps.__setitem__(f"hidden_states.{i}", o)))
    for i, blk in enumerate(base.visual.blocks):
        hooks.append(blk.register_forward_hook(lambda m, i_, o, i=i: caps.__setitem__(f"vision_hidden.{i}", o)))
    hooks.append(base.language_model.layers[0].register_forward_pre_hook(
        lambda m, args, kw=None: caps.__setitem__("inputs_embeds", args[0])))
    hooks.append(base.visual.blocks[0].register_forward_pre_hook(
        lambda m, args: caps.__setitem__("vision_input", args[0])))
    t_ids, t_pv = torch.from_numpy(input_ids), torch.from_numpy(pixel_values)
    t_grid, t_mm = torch.from_numpy(grid), torch.from_numpy(mm)
    with torch.no_grad():
        position_ids, _ = base.get_rope_index(t_ids, mm_token_type_ids=t_mm, image_grid_thw=t_grid)
        base.rope_deltas = None
        res = base(input_ids=t_ids, pixel_values=t_pv, image_grid_thw=t_grid, mm_token_type_ids=t_mm,
                   use_cache=False, return_dict=True)
    for h in hooks:
        h.remove()
    last = res.last_hidden_state
    image_embeds = torch.cat(list(res.image_outputs.pooler_output), 0)

    # --- independent reference from the written checkpoint
    cj = json.loads((out / "config.json").read_text())
    dbg = {}
    with torch.no_grad():
        ref_img = ref_vision(W, cj["vision_config"], t_pv, t_grid, dbg)
        ref_pos = ref_position_ids(input_ids[0].tolist(), tids["image_pad"], grid.tolist())
        ref_last = ref_text(W, cj["text_config"], t_ids[0], tids["image_pad"], ref_img, ref_pos, dbg)
    assert torch.equal(ref_pos, position_ids[:, 0]), (ref_pos, position_ids)
    report = {"pixel_values_numpy_vs_processor": pv_diff}

    def cmp(name, ours, theirs):
        d = float((ours - theirs.reshape(ours.shape)).abs().max())
        scale = float(theirs.abs().max())
        report[name] = d
        if d > 2e-4 * max(1.0, scale):
            raise SystemExit(f"[{a.case}] independent reference disagrees on {name}: max|diff|={d} (max|x|={scale})")

    # the written checkpoint must load upstream and reproduce the golden
    with torch.no_grad():
        re_model = Qwen3_5ForConditionalGeneration.from_pretrained(out, dtype=torch.float32, attn_implementation="eager").eval()
        re_res = re_model.model(input_ids=t_ids, pixel_values=t_pv, image_grid_thw=t_grid,
                                mm_token_type_ids=t_mm, use_cache=False, return_dict=True)
    cmp("reload_last_hidden_state", re_res.last_hidden_state, last)
    assert report["reload_last_hidden_state"] == 0.0, report
    cmp("image_embeds", ref_img, image_embeds)
    cmp("last_hidden_state", ref_last, last[0])
    for k, v in dbg.items():
        cmp(k, v, caps[k])

    # --- golden file
    g = {
        "input_ids": t_ids, "pixel_values": t_pv, "image_grid_thw": t_grid, "mm_token_type_ids": t_mm,
        "last_hidden_state": last, "image_embeds": image_embeds, "position_ids": position_ids,
        "inputs_embeds": caps["inputs_embeds"], "vision_input": caps["vision_input"],
    }
    for k, v in caps.items():
        if k.startswith(("hidden_states.", "vision_hidden.")):
            g[k] = v
    for j, im in enumerate(images):
        g[f"images.{j}"] = torch.from_numpy(im)
    g = {k: v.detach().contiguous() for k, v in g.items()}
    for k in ("last_hidden_state", "image_embeds", "inputs_embeds", "vision_input"):
        assert g[k].dtype == torch.float32
    meta = {
        "case": a.case,
        "generator": "weights_tool/python/gen_qwen3_5.py",
        "args": json.dumps({k: v for k, v in vars(a).items() if k != "out_root"}, sort_keys=True),
        "token_ids": json.dumps(token_ids(a.vocab), sort_keys=True),
        "storage_dtype": a.dtype,
        "versions": json.dumps({"torch": torch.__version__, "transformers": __import__("transformers").__version__}),
        "self_check_max_abs_diff": json.dumps(report, sort_keys=True),
    }
    save_file(g, out / "golden.safetensors", metadata=meta)
    sizes = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    print(f"[{a.case}] L={input_ids.shape[1]} grids={grid.tolist()} files={sizes} total={sum(sizes.values())}")
    print(f"[{a.case}] ref-vs-transformers max|diff|: " + ", ".join(f"{k}={v:.2e}" for k, v in report.items()))
    return sum(sizes.values())


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--all", action="store_true", help="generate the 3 committed cases with their presets")
    ap.add_argument("--preset", choices=sorted(PRESETS), help="start from a preset (fields below override it)")
    ap.add_argument("--case", help="output case directory name (default: the preset name)")
    ap.add_argument("--out-root", default=str(DEFAULT_OUT_ROOT))
    ap.add_argument("--hidden", type=int)
    ap.add_argument("--layer-types", help="comma list of linear|full, e.g. linear,linear,linear,full")
    ap.add_argument("--heads", type=int, help="full-attention query heads")
    ap.add_argument("--kv-heads", type=int)
    ap.add_argument("--head-dim", type=int)
    ap.add_argument("--lin-k-heads", type=int, help="Gated DeltaNet key heads")
    ap.add_argument("--lin-v-heads", type=int, help="Gated DeltaNet value heads")
    ap.add_argument("--lin-k-dim", type=int)
    ap.add_argument("--lin-v-dim", type=int)
    ap.add_argument("--intermediate", type=int)
    ap.add_argument("--vocab", type=int)
    ap.add_argument("--rope-theta", type=float)
    ap.add_argument("--vision-depth", type=int)
    ap.add_argument("--vision-hidden", type=int)
    ap.add_argument("--vision-heads", type=int)
    ap.add_argument("--vision-intermediate", type=int)
    ap.add_argument("--vision-patch", type=int)
    ap.add_argument("--vision-pos-side", type=int, help="learned pos-embed grid side (num_position_embeddings = side^2)")
    ap.add_argument("--vision-out-hidden", type=int, help="merger output; must equal --hidden")
    ap.add_argument("--images", help="comma list of HxW, sides multiples of 2*patch, e.g. 64x96,32x64")
    ap.add_argument("--text-len", type=int, help="number of random text tokens after the image(s)")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--dtype", choices=["f32", "bf16"], help="checkpoint storage dtype")
    return ap, ap.parse_args(argv)


def resolve(ap, args, preset):
    d = dict(PRESETS[preset]) if preset else {}
    for k, v in vars(args).items():
        if k in ("all", "preset", "case", "out_root"):
            continue
        if v is not None:
            d[k] = v
    d.setdefault("vision_out_hidden", None)
    missing = [k for k in PRESETS["tiny_f32"] if k not in d]
    if missing:
        ap.error(f"missing settings (give them or use --preset): {missing}")
    if d["vision_out_hidden"] is not None and d["vision_out_hidden"] != d["hidden"]:
        ap.error("--vision-out-hidden must equal --hidden (merger output is spliced into the text stream)")
    d["vision_out_hidden"] = d["hidden"]
    d["case"] = preset if args.all else (args.case or preset)
    if not d["case"]:
        ap.error("--case is required without --preset")
    d["out_root"] = args.out_root
    return argparse.Namespace(**d)


def main(argv=None):
    torch.set_num_threads(1)
    ap, args = parse_args(argv if argv is not None else sys.argv[1:])
    if args.all:
        total = sum(run_case(resolve(ap, args, p)) for p in PRESETS)
        print(f"all cases: {total} bytes")
    else:
        run_case(resolve(ap, args, args.preset))


if __name__ == "__main__":
    main()

"""Independent NumPy implementation written from docs/sgwam_heads.md alone (no torch, no
diffusers): reads a golden case's config.json + safetensors by the documented names and
recomputes its outputs. It validates the document, i.e. what the Rust engine implements.

    python weights_tool/python/sgwam_ref/doc_impl.py [kernels_tests/golden/sgwam]
"""

import json
import math
import os
import sys

import numpy as np
from safetensors.numpy import load_file as np_load

f32 = np.float32


def load_weights(path):
    # BF16 is not a numpy dtype: decode raw bytes (bf16 = upper half of f32)
    import struct
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for k, meta in header.items():
        if k == "__metadata__":
            continue
        a, b = meta["data_offsets"]
        raw = data[a:b]
        if meta["dtype"] == "BF16":
            u = np.frombuffer(raw, dtype=np.uint16).astype(np.uint32) << 16
            arr = u.view(np.float32)
        elif meta["dtype"] == "F32":
            arr = np.frombuffer(raw, dtype=np.float32)
        else:
            raise ValueError(meta["dtype"])
        out[k] = arr.reshape(meta["shape"]).astype(f32)
    return out


def lin(W, p, x):
    return x @ W[p + ".weight"].T + W[p + ".bias"]


def ln(x, w=None, b=None, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    y = (x - mu) / np.sqrt(var + f32(eps))
    return y * w + b if w is not None else y


def rms(x, w=None, eps=1e-6):
    y = x / np.sqrt((x * x).mean(-1, keepdims=True) + f32(eps))
    return y * w if w is not None else y


def gelu_tanh(x):
    return f32(0.5) * x * (1 + np.tanh(f32(math.sqrt(2 / math.pi)) * (x + f32(0.044715) * x ** 3)))


def silu(x):
    return x / (1 + np.exp(-x))


def softmax(s):
    s = s - s.max(-1, keepdims=True)
    e = np.exp(s)
    return e / e.sum(-1, keepdims=True)


def mha(q, k, v, h, bias=None):
    Nq, D = q.shape
    hd = D // h
    qh = q.reshape(Nq, h, hd).transpose(1, 0, 2)
    kh = k.reshape(-1, h, hd).transpose(1, 0, 2)
    vh = v.reshape(-1, h, hd).transpose(1, 0, 2)
    s = qh @ kh.transpose(0, 2, 1) / f32(math.sqrt(hd))
    if bias is not None:
        s = s + bias[None, None, :]
    return (softmax(s) @ vh).transpose(1, 0, 2).reshape(Nq, D)


# ----------------------------------------------------------------------------- §4 §5
def resampler(W, pre, cfg, E, Hb, Hm):
    r = cfg["resampler"]
    eps = r["norm_eps"]
    mem = lin(W, pre + "mem_proj", np.concatenate([E, Hb, Hm], 0))
    x = W[pre + "queries"]
    for j in range(r["num_layers"]):
        L = f"{pre}layers.{j}."
        q = lin(W, L + "attn.q_proj", ln(x, W[L + "norm_q.weight"], W[L + "norm_q.bias"], eps))
        c = ln(mem, W[L + "norm_kv.weight"], W[L + "norm_kv.bias"], eps)
        x = x + lin(W, L + "attn.o_proj", mha(q, lin(W, L + "attn.k_proj", c), lin(W, L + "attn.v_proj", c),
                                               r["num_heads"]))
        y = ln(x, W[L + "norm_mlp.weight"], W[L + "norm_mlp.bias"], eps)
        x = x + lin(W, L + "mlp.fc2", gelu_tanh(lin(W, L + "mlp.fc1", y)))
    return lin(W, pre + "proj_out", ln(x, W[pre + "norm_out.weight"], W[pre + "norm_out.bias"], eps))


def pe_table(K, gh, gw, D, theta):
    h = D // 6
    w = np.array([theta ** (-j / h) for j in range(h)])
    rows = []
    for k in range(K):
        for r in range(gh):
            for c in range(gw):
                parts = [np.concatenate([np.sin(x * w), np.cos(x * w)]) for x in (k, r, c)]
                rows.append(np.concatenate(parts + [np.zeros(D - 6 * h)]))
    return np.array(rows, dtype=f32)


def run_resampler_fusion(d):
    cfg = json.load(open(os.path.join(d, "config.json")))
    W = load_weights(os.path.join(d, "model.safetensors"))
    G = np_load(os.path.join(d, "golden.safetensors"))
    p, r = cfg["planner"], cfg["resampler"]
    Q, K = p["num_query_tokens"], p["num_keyframes"]
    D = cfg["transformer"]["num_attention_heads"] * cfg["transformer"]["attention_head_dim"]
    gh, gw = r["grid_size"]
    pe = pe_table(K, gh, gw, D, cfg["fusion"]["pe_theta"])
    E, qs = G["image_states"], G["query_states"]
    V = E.shape[0]
    sig = f32(1 / (1 + math.exp(-float(W["sgwam.fusion.gate"][0]))))
    Z, res = [], {}
    for v in range(V):
        for k in range(K):
            br = {n: qs[v, k, i * Q:(i + 1) * Q] for i, n in enumerate(p["query_order"])}
            ftg = resampler(W, "sgwam.resampler_tg.", cfg, E[v], br["base"], br["tg"])
            fspa = resampler(W, "sgwam.resampler_spa.", cfg, E[v], br["base"], br["spa"])
            res.setdefault("F_tg", []).append(ftg)
            res.setdefault("F_spa", []).append(fspa)
            Z.append(lin(W, "sgwam.fusion.proj_tg", ftg) + sig * lin(W, "sgwam.fusion.proj_spa", fspa)
                     + pe[k * gh * gw:(k + 1) * gh * gw])
    out = {"F_tg": np.stack(res["F_tg"]).reshape(G["F_tg"].shape),
           "F_spa": np.stack(res["F_spa"]).reshape(G["F_spa"].shape),
           "Z": np.concatenate(Z)[None], "fusion_pe": pe}
    return out, G


# ----------------------------------------------------------------------------- §6 §7
def sinus(t):
    f = np.exp(-math.log(10000) * np.arange(128, dtype=f32) / f32(128)).astype(f32)
    a = f32(t) * f
    return np.concatenate([np.cos(a), np.sin(a)]).astype(f32)


def time_embed(W, pre, t):
    e = lin(W, pre + "emb.timestep_embedder.linear_2", silu(lin(W, pre + "emb.timestep_embedder.linear_1", sinus(t))))
    return lin(W, pre + "linear", silu(e)), e


def video_rope(F, H, Wd, D, s):
    n = D // 6
    lin_ = np.linspace(0, 1, n, dtype=f32)
    om = (f32(10000) ** lin_ * f32(math.pi)) / f32(2)
    cos, sin = [], []
    for f in range(F):
        for h in range(H):
            for w in range(Wd):
                g = [f32(f) * f32(s[0]) / f32(20), f32(h) * f32(s[1]) / f32(2048), f32(w) * f32(s[2]) / f32(2048)]
                th = np.stack([om * (f32(2) * g[a] - f32(1)) for a in range(3)], 1).reshape(-1)  # freq-major
                cos.append(np.concatenate([np.ones(D % 6, f32), np.repeat(np.cos(th), 2)]))
                sin.append(np.concatenate([np.zeros(D % 6, f32), np.repeat(np.sin(th), 2)]))
    return np.array(cos, f32), np.array(sin, f32)


def action_rope(T, h, hd, theta):
    c = np.arange(h * hd)
    j = (c % hd) // 2
    inv = (1.0 / (f32(theta) ** (f32(2) * j.astype(f32) / f32(hd)))).astype(f32)
    ang = np.arange(T, dtype=f32)[:, None] * inv[None]
    return np.cos(ang).astype(f32), np.sin(ang).astype(f32)


def apply_rope(x, cs):
    cos, sin = cs
    rot = np.empty_like(x)
    rot[:, 0::2] = -x[:, 1::2]
    rot[:, 1::2] = x[:, 0::2]
    return x * cos + rot * sin


def attn_qkv(W, p, xq, xkv, rope=None):
    q = rms(lin(W, p + "to_q", xq), W[p + "norm_q.weight"], 1e-5)
    k = rms(lin(W, p + "to_k", xkv), W[p + "norm_k.weight"], 1e-5)
    v = lin(W, p + "to_v", xkv)
    if rope is not None:
        q, k = apply_rope(q, rope), apply_rope(k, rope)
    return q, k, v


class DocWAM:
    def __init__(self, cfg, W):
        t, a = cfg["transformer"], cfg["action_expert"]
        self.cfg, self.W = cfg, W
        self.h, self.hd = t["num_attention_heads"], t["attention_head_dim"]
        self.D, self.L, self.eps = self.h * self.hd, t["num_layers"], t["norm_eps"]
        self.aeps = a["norm_eps"]

    def video(self, X, tvec, txt, mask, Z, F, H, Wd, full=True):
        """X [N, C] one view. Returns (sample or None, [(K_i, V_i)])."""
        W, D = self.W, self.D
        rope = video_rope(F, H, Wd, D, self.cfg["rope_interpolation_scale"])
        x = lin(W, "proj_in", X)
        te = [time_embed(W, "time_embed.", t) for t in tvec]
        temb = np.stack([a for a, _ in te])
        e = np.stack([b for _, b in te])
        ctx = lin(W, "caption_projection.linear_2", gelu_tanh(lin(W, "caption_projection.linear_1", txt)))
        bias = (1 - mask) * f32(-10000)
        kv = []
        for i in range(self.L):
            B = f"transformer_blocks.{i}."
            m = W[B + "scale_shift_table"][None] + temb.reshape(len(tvec), 6, D)
            sh1, sc1, g1, sh2, sc2, g2 = (m[:, j] for j in range(6))
            n = rms(x, None, self.eps) * (1 + sc1) + sh1
            q, k, v = attn_qkv(W, B + "attn1.", n, n, rope)
            kv.append((k, v))
            if not full and i == self.L - 1:
                break
            x = x + g1 * lin(W, B + "attn1.to_out.0", mha(q, k, v, self.h))
            q2, k2, v2 = attn_qkv(W, B + "attn2.", x, ctx)
            c = lin(W, B + "attn2.to_out.0", mha(q2, k2, v2, self.h, bias))
            if Z is not None:
                q3, k3, v3 = attn_qkv(W, B + "attn_guid.", x, Z)
                c = c + lin(W, B + "attn_guid.to_out.0", mha(q3, k3, v3, self.h))
            x = x + c
            n2 = rms(x, None, self.eps) * (1 + sc2) + sh2
            x = x + g2 * lin(W, B + "ff.net.2", gelu_tanh(lin(W, B + "ff.net.0.proj", n2)))
        if not full:
            return None, kv
        ss = W["scale_shift_table"]
        y = ln(x, eps=1e-6) * (1 + ss[1] + e) + (ss[0] + e)
        return lin(W, "proj_out", y), kv

    def action(self, kv_views, s, acts, t_a):
        """kv_views: per view list of (K_i, V_i). Returns velocity [H, A]."""
        W, D = self.W, self.D
        P = "action_expert."
        xa = np.concatenate([lin(W, P + "state_in", s[None]), lin(W, P + "action_in", acts)], 0)
        temb, e = time_embed(W, P + "time_embed.", t_a)
        rope = action_rope(xa.shape[0], self.h, self.hd, self.cfg["action_expert"]["rope_theta"])
        Da = xa.shape[1]
        for i in range(self.L):
            B = f"{P}transformer_blocks.{i}."
            m = W[B + "scale_shift_table"] + temb.reshape(6, Da)
            sh1, sc1, g1, sh2, sc2, g2 = m
            n = rms(xa, None, self.aeps) * (1 + sc1) + sh1
            q, k, v = attn_qkv(W, B + "attn1.", n, n, rope)
            Kc = np.concatenate([kvv[i][0] for kvv in kv_views] + [k], 0)
            Vc = np.concatenate([kvv[i][1] for kvv in kv_views] + [v], 0)
            xa = xa + g1 * lin(W, B + "attn1.to_out.0", mha(q, Kc, Vc, self.h))
            n2 = rms(xa, None, self.aeps) * (1 + sc2) + sh2
            xa = xa + g2 * lin(W, B + "ff.net.2", gelu_tanh(lin(W, B + "ff.net.0.proj", n2)))
        ss = W[P + "scale_shift_table"]
        y = ln(xa, eps=1e-6) * (1 + ss[1] + e) + (ss[0] + e)
        return lin(W, P + "action_out", y)[1:]


def run_wam(d):
    cfg = json.load(open(os.path.join(d, "config.json")))
    W = load_weights(os.path.join(d, cfg["golden"]["weights"]))
    G = np_load(os.path.join(d, "golden.safetensors"))
    g = cfg["golden"]
    m = DocWAM(cfg, W)
    out = {}
    for tag, Z in (("guided", G["guidance"][0]), ("unguided", None)):
        samp, kv = m.video(G["video_latents"][0], G["video_timestep"][0], G["text_embeds"][0], G["text_mask"][0],
                           Z, g["num_frames"], g["height"], g["width"])
        out[f"video_sample_{tag}"] = samp[None]
        out[f"action_velocity_{tag}"] = m.action([kv], G["state"][0], G["actions"][0], G["action_timestep"][0])[None]
        for i, (k, v) in enumerate(kv):
            out[f"kv_cache_{tag}.k.{i}"] = k[None]
            out[f"kv_cache_{tag}.v.{i}"] = v[None]
    return out, G


def run_sampler(d):
    cfg = json.load(open(os.path.join(d, "config.json")))
    W = load_weights(os.path.join(d, cfg["golden"]["weights"]))
    G = np_load(os.path.join(d, "golden.safetensors"))
    g, sc = cfg["golden"], cfg["sampler"]
    m = DocWAM(cfg, W)
    V = G["cond_latents"].shape[0]
    N, s, w = sc["num_steps"], sc["action_shift"], sc["guidance_scale"]
    caches = {}
    for tag, Z in (("c", G["guidance"][0]), ("u", None)):
        caches[tag] = [m.video(G["cond_latents"][v], np.zeros(G["cond_latents"].shape[1], f32), G["text_embeds"][0],
                               G["text_mask"][0], Z, 1, g["height"], g["width"], full=False)[1] for v in range(V)]
    base = np.linspace(1.0, 1.0 / N, N)
    tau = np.concatenate([s * base / (1 + (s - 1) * base), [0.0]]).astype(f32)
    a = G["noise"][0]
    traj = [a]
    for i in range(N):
        t = tau[i] * f32(1000)
        vc = m.action(caches["c"], G["state"][0], a, t)
        vu = m.action(caches["u"], G["state"][0], a, t)
        v = vu + f32(w) * (vc - vu) if w != 1 else vc
        a = a + (tau[i + 1] - tau[i]) * v
        traj.append(a)
    return {"actions": a[None], "sigmas": tau, "trajectory": np.stack(traj)[:, None]}, G


def main(root):
    worst = {}
    for case, fn, tol in (("resampler_fusion", run_resampler_fusion, 1e-4), ("wam_tiny", run_wam, 1e-3),
                          ("sampler_tiny", run_sampler, 2e-3)):
        out, G = fn(os.path.join(root, case))
        for k, v in out.items():
            diff = float(np.abs(v.astype(np.float64) - G[k].astype(np.float64)).max())
            assert v.shape == G[k].shape, (case, k, v.shape, G[k].shape)
            assert diff < tol, (case, k, diff)
            worst[case] = max(worst.get(case, 0.0), diff)
        print(f"doc_impl {case}: {len(out)} tensors, max abs diff {worst[case]:.2e}")
    return worst


if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(here, "..", "..", "..", "kernels_tests", "golden", "sgwam"))

"""SG-WAM fusion (SPEC §3) and the `sgwam.*` head bundle (query tokens, resamplers, fusion).

    Z[v, k, p] = proj_tg(F_tg[v,k,p]) + sigmoid(gate) * proj_spa(F_spa[v,k,p]) + PE(k, r, c)
    p = r * grid_w + c (row-major grid index)
    Z = concat over v (view-major), then k, then p  ->  [1, V*K*P, D]

PE (fixed, no parameters), D = video expert width:
    h    = D // 6                 (frequencies per axis)
    n_ax = 2h                     (channels per axis)
    w_j  = theta^(-j/h), j = 0..h-1, theta = fusion.pe_theta (10000)
    axis(pos) = [sin(pos*w_0) .. sin(pos*w_{h-1}) | cos(pos*w_0) .. cos(pos*w_{h-1})]
    PE(k, r, c) = [axis(k) | axis(r) | axis(c) | 0 * (D - 6h)]   (leftover channels are zero, at the end)
k, r, c are raw integer indices (keyframe 0..K-1, grid row 0..gh-1, grid col 0..gw-1).
"""

import math

import torch
import torch.nn as nn

from .resampler import Resampler


def sinusoid_axis(pos, h, theta):
    """pos: float64 tensor [...]; returns [..., 2h] = [sin | cos]."""
    j = torch.arange(h, dtype=torch.float64)
    w = torch.exp(-math.log(theta) * j / h)
    ang = pos[..., None].to(torch.float64) * w
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def fusion_pe(K, gh, gw, D, theta=10000.0):
    """[K*gh*gw, D] float32, rows ordered (k, r, c)."""
    h = D // 6
    k, r, c = torch.meshgrid(torch.arange(K), torch.arange(gh), torch.arange(gw), indexing="ij")
    k, r, c = (t.reshape(-1).to(torch.float64) for t in (k, r, c))
    parts = [sinusoid_axis(k, h, theta), sinusoid_axis(r, h, theta), sinusoid_axis(c, h, theta)]
    pad = torch.zeros(k.shape[0], D - 6 * h, dtype=torch.float64)
    return torch.cat(parts + [pad], dim=-1).to(torch.float32)


class Fusion(nn.Module):
    def __init__(self, d_tg, d_spa, D):
        super().__init__()
        self.proj_tg = nn.Linear(d_tg, D)
        self.proj_spa = nn.Linear(d_spa, D)
        self.gate = nn.Parameter(torch.zeros(1))  # scalar g, stored as shape [1]

    def forward(self, f_tg, f_spa, pe):
        """f_tg [V, K, P, d_tg], f_spa [V, K, P, d_spa], pe [K*P, D] -> Z [1, V*K*P, D]."""
        V, K, P = f_tg.shape[:3]
        z = self.proj_tg(f_tg) + torch.sigmoid(self.gate) * self.proj_spa(f_spa)
        z = z.reshape(V, K * P, -1) + pe[None]
        return z.reshape(1, V * K * P, -1)


class SGWAMHeads(nn.Module):
    """Everything under the `sgwam.` prefix: queries.{base,tg,spa}, resampler_tg,
    resampler_spa, fusion."""

    def __init__(self, cfg):
        super().__init__()
        p, r, t = cfg["planner"], cfg["resampler"], cfg["transformer"]
        self.cfg = cfg
        D = t["num_attention_heads"] * t["attention_head_dim"]
        gh, gw = r["grid_size"]
        Q, hid = p["num_query_tokens"], p["hidden_size"]
        self.queries = nn.ParameterDict({n: nn.Parameter(torch.randn(Q, hid)) for n in ("base", "tg", "spa")})
        common = dict(planner_hidden=hid, num_grid=gh * gw, d_r=r["hidden_size"],
                      num_layers=r["num_layers"], heads=r["num_heads"], ratio=r["mlp_ratio"],
                      eps=r["norm_eps"])
        self.resampler_tg = Resampler(out_dim=r["out_dim_tg"], **common)
        self.resampler_spa = Resampler(out_dim=r["out_dim_spa"], **common)
        self.fusion = Fusion(r["out_dim_tg"], r["out_dim_spa"], D)
        self.D, self.gh, self.gw, self.Q = D, gh, gw, Q
        self.query_order = list(p["query_order"])
        self.pe_theta = cfg["fusion"]["pe_theta"]

    def query_embeddings(self):
        """The 3Q x hidden block appended after the prompt, once per keyframe copy."""
        return torch.cat([self.queries[n] for n in self.query_order], dim=0)

    def resample(self, image_states, query_states):
        """image_states [V, N_img, hidden]; query_states [V, K, 3Q, hidden] (final states,
        per copy in query_order). Returns F_tg [V,K,P,d_tg], F_spa [V,K,P,d_spa]."""
        V, K = query_states.shape[:2]
        Q = self.Q
        q = {n: query_states[:, :, i * Q:(i + 1) * Q].reshape(V * K, Q, -1)
             for i, n in enumerate(self.query_order)}
        E = image_states[:, None].expand(-1, K, -1, -1).reshape(V * K, image_states.shape[1], -1)
        f_tg = self.resampler_tg(E, q["base"], q["tg"])
        f_spa = self.resampler_spa(E, q["base"], q["spa"])
        return f_tg.view(V, K, *f_tg.shape[1:]), f_spa.view(V, K, *f_spa.shape[1:])

    def pe(self, K):
        return fusion_pe(K, self.gh, self.gw, self.D, self.pe_theta)

    def forward(self, image_states, query_states):
        f_tg, f_spa = self.resample(image_states, query_states)
        z = self.fusion(f_tg, f_spa, self.pe(query_states.shape[1]))
        return f_tg, f_spa, z

"""SG-WAM resampler R_m (SPEC §3), m in {tg, spa}.

    mem = mem_proj([E ; H_base^k ; H_m^k])                 # [N_img + 2Q, d_r]
    x   = U_m                                              # [P, d_r], grid row-major
    for each layer:
        x = x + o_proj(MHA(q_proj(LN_q(x)), k_proj(LN_kv(mem)), v_proj(LN_kv(mem))))
        x = x + fc2(gelu_tanh(fc1(LN_mlp(x))))
    F_m = proj_out(LN_out(x))                              # [P, d_m]

Every LayerNorm: affine (weight+bias), eps = resampler.norm_eps (1e-6), over the
last dim, biased variance. Attention: n_r heads of d_r/n_r, scale 1/sqrt(head_dim),
softmax over all memory tokens (no mask, no positional encoding, no qk norm).
All linears carry a bias.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class ResamplerAttention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.o_proj = nn.Linear(dim, dim)

    def forward(self, x, mem):
        # x [B, P, d], mem [B, M, d]
        B, P, d = x.shape
        h = self.heads
        hd = d // h
        q = self.q_proj(x).view(B, P, h, hd).transpose(1, 2)
        k = self.k_proj(mem).view(B, -1, h, hd).transpose(1, 2)
        v = self.v_proj(mem).view(B, -1, h, hd).transpose(1, 2)
        s = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))
        a = torch.softmax(s, dim=-1)
        o = torch.matmul(a, v).transpose(1, 2).reshape(B, P, d)
        return self.o_proj(o)


class ResamplerMLP(nn.Module):
    def __init__(self, dim, ratio):
        super().__init__()
        self.fc1 = nn.Linear(dim, dim * ratio)
        self.fc2 = nn.Linear(dim * ratio, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class ResamplerLayer(nn.Module):
    def __init__(self, dim, heads, ratio, eps):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim, eps=eps)
        self.norm_kv = nn.LayerNorm(dim, eps=eps)
        self.attn = ResamplerAttention(dim, heads)
        self.norm_mlp = nn.LayerNorm(dim, eps=eps)
        self.mlp = ResamplerMLP(dim, ratio)

    def forward(self, x, mem):
        x = x + self.attn(self.norm_q(x), self.norm_kv(mem))
        x = x + self.mlp(self.norm_mlp(x))
        return x


class Resampler(nn.Module):
    """One branch R_m. Parameter names (relative to `sgwam.resampler_{m}.`) are the
    safetensors names, see docs/sgwam_heads.md."""

    def __init__(self, planner_hidden, num_grid, d_r, num_layers, heads, ratio, eps, out_dim):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_grid, d_r))
        self.mem_proj = nn.Linear(planner_hidden, d_r)
        self.layers = nn.ModuleList([ResamplerLayer(d_r, heads, ratio, eps) for _ in range(num_layers)])
        self.norm_out = nn.LayerNorm(d_r, eps=eps)
        self.proj_out = nn.Linear(d_r, out_dim)

    def forward(self, image_states, base_states, branch_states):
        """image_states [B, N_img, hidden] (final-norm states of the image_pad tokens),
        base_states / branch_states [B, Q, hidden] (final states of copy k's base and
        branch-m query tokens). Returns F_m [B, P, out_dim]."""
        mem_in = torch.cat([image_states, base_states, branch_states], dim=1)
        mem = self.mem_proj(mem_in)
        x = self.queries[None].expand(mem.shape[0], -1, -1)
        for layer in self.layers:
            x = layer(x, mem)
        return self.proj_out(self.norm_out(x))

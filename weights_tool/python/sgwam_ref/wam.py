"""SG-WAM world-action model (SPEC §6-§7): diffusers LTX-Video DiT (video expert) with a
guidance cross-attention branch in every block, plus an action expert coupled through
joint attention. See docs/sgwam_heads.md for the exact equations and tensor names.

Shapes (one robot sample, V camera views; the video expert runs the views as its batch):
    video_latents   [V, N, C_in]   packed LTX tokens, (f, h, w) order, N = F'*H'*W'
    video_timestep  [V, N]         per-token t = 1000*sigma (0 for clean conditioning tokens)
    text_embeds     [1, L, C_txt]  T5 states, shared by all views
    text_mask       [1, L]         1 = keep, 0 = pad  -> additive bias (1-m)*-10000
    guidance        [1, Nz, D] or None (None = guidance dropped: attn_guid skipped)
    state           [1, S]
    actions         [1, H, A]      noisy actions a_tau
    action_timestep [1]            t_a = 1000*tau
"""

import math

import torch
import torch.nn as nn

from diffusers.models.attention import FeedForward
from diffusers.models.normalization import AdaLayerNormSingle, RMSNorm
from diffusers.models.transformers.transformer_ltx import (
    LTXAttention,
    LTXVideoTransformer3DModel,
    apply_rotary_emb,
)


def attend(q, k, v, heads, bias=None):
    """Plain multi-head softmax attention on D-wide (head-major) q/k/v.
    q [B, Nq, D], k/v [B, Nk, D], bias broadcastable to [B, heads, Nq, Nk]."""
    B, Nq, D = q.shape
    hd = D // heads
    q = q.unflatten(2, (heads, hd)).transpose(1, 2)
    k = k.unflatten(2, (heads, hd)).transpose(1, 2)
    v = v.unflatten(2, (heads, hd)).transpose(1, 2)
    s = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))
    if bias is not None:
        s = s + bias
    o = torch.matmul(torch.softmax(s, dim=-1), v)
    return o.transpose(1, 2).reshape(B, Nq, D)


def ada_values(table, temb, n):
    """table [n, W]; temb [B, T, n*W] -> n tensors [B, T, W] = table[j] + temb[..., j*W:(j+1)*W]."""
    B = temb.shape[0]
    return (table[None, None] + temb.reshape(B, temb.size(1), n, -1)).unbind(dim=2)


def qkv_self(attn, n, rope):
    """to_q/k/v -> RMSNorm across heads (q, k) -> rotary (q, k). Returns D-wide q, k, v."""
    q = attn.norm_q(attn.to_q(n))
    k = attn.norm_k(attn.to_k(n))
    v = attn.to_v(n)
    q = apply_rotary_emb(q, rope)
    k = apply_rotary_emb(k, rope)
    return q, k, v


def action_rope(num_tokens, heads, head_dim, theta, batch=1):
    """1D RoPE for the action stream in the LTX table format (cos, sin), each [B, T, D]:
    channel c = h*head_dim + 2j + e (e in {0,1}) gets angle pos * theta^(-2j/head_dim),
    pos = token index (state token 0, action tokens 1..H). Applied with LTX's
    interleaved-pair `apply_rotary_emb` on the full D-wide q/k (after qk-norm)."""
    j = torch.arange(head_dim // 2, dtype=torch.float32)
    inv = 1.0 / (theta ** (2.0 * j / head_dim))
    pos = torch.arange(num_tokens, dtype=torch.float32)
    ang = pos[:, None] * inv[None, :]                    # [T, hd/2]
    ang = ang.repeat_interleave(2, dim=-1).repeat(1, heads)  # [T, D]
    cos = ang.cos()[None].expand(batch, -1, -1)
    sin = ang.sin()[None].expand(batch, -1, -1)
    return cos, sin


class ActionBlock(nn.Module):
    """Same structure as LTXVideoTransformerBlock minus attn2: AdaLN-single modulated
    joint self-attention (q/k/v D_a -> D, to_out D -> D_a) and GELU-tanh FFN."""

    def __init__(self, d_a, heads, head_dim, eps, ffn_mult):
        super().__init__()
        self.norm1 = RMSNorm(d_a, eps=eps, elementwise_affine=False)
        self.attn1 = LTXAttention(query_dim=d_a, heads=heads, kv_heads=heads, dim_head=head_dim,
                                  bias=True, cross_attention_dim=None, out_bias=True)
        self.norm2 = RMSNorm(d_a, eps=eps, elementwise_affine=False)
        self.ff = FeedForward(d_a, mult=ffn_mult, activation_fn="gelu-approximate")
        self.scale_shift_table = nn.Parameter(torch.randn(6, d_a) / d_a ** 0.5)


class ActionExpert(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        a, t = cfg["action_expert"], cfg["transformer"]
        d_a = a["hidden_size"]
        self.heads, self.head_dim = t["num_attention_heads"], t["attention_head_dim"]
        self.rope_theta = a["rope_theta"]
        self.state_in = nn.Linear(a["state_dim"], d_a)
        self.action_in = nn.Linear(a["action_dim"], d_a)
        self.time_embed = AdaLayerNormSingle(d_a, use_additional_conditions=False)
        self.transformer_blocks = nn.ModuleList(
            [ActionBlock(d_a, self.heads, self.head_dim, a["norm_eps"], a["ffn_mult"])
             for _ in range(a["num_layers"])])
        self.scale_shift_table = nn.Parameter(torch.randn(2, d_a) / d_a ** 0.5)
        self.norm_out = nn.LayerNorm(d_a, eps=1e-6, elementwise_affine=False)
        self.action_out = nn.Linear(d_a, a["action_dim"])

    def prep(self, state, actions, action_timestep):
        x = torch.cat([self.state_in(state)[:, None], self.action_in(actions)], dim=1)  # [1, 1+H, D_a]
        B = x.shape[0]
        temb, emb = self.time_embed(action_timestep.flatten(), batch_size=B, hidden_dtype=x.dtype)
        temb = temb.view(B, 1, -1)  # [B, 1, 6 D_a] shared by all 1+H tokens
        emb = emb.view(B, 1, -1)    # [B, 1, D_a]
        rope = action_rope(x.shape[1], self.heads, self.head_dim, self.rope_theta, B)
        return x, temb, emb, rope

    def block_pre(self, blk, x, temb, rope):
        sh1, sc1, g1, sh2, sc2, g2 = ada_values(blk.scale_shift_table, temb, 6)
        n = blk.norm1(x) * (1 + sc1) + sh1
        return qkv_self(blk.attn1, n, rope), (g1, sh2, sc2, g2)

    def block_post(self, blk, x, qkv, mods, k_vid, v_vid):
        """k_vid/v_vid [B, V*N, D]: this layer's video keys (post-norm, post-rope) and values."""
        q, k, v = qkv
        g1, sh2, sc2, g2 = mods
        kk = torch.cat([k_vid, k], dim=1)  # keys: [all video keys (view-major) ; state ; actions]
        vv = torch.cat([v_vid, v], dim=1)
        o = blk.attn1.to_out[0](attend(q, kk, vv, self.heads))
        x = x + o * g1
        n2 = blk.norm2(x) * (1 + sc2) + sh2
        return x + blk.ff(n2) * g2

    def head(self, x, emb):
        ss = self.scale_shift_table[None, None] + emb[:, :, None]
        shift, scale = ss[:, :, 0], ss[:, :, 1]
        out = self.action_out(self.norm_out(x) * (1 + scale) + shift)
        return out[:, 1:]  # drop the state token -> [B, H, A]


class SGWAM(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        t = cfg["transformer"]
        self.cfg = cfg
        self.transformer = LTXVideoTransformer3DModel(**t)
        self.D = t["num_attention_heads"] * t["attention_head_dim"]
        self.heads = t["num_attention_heads"]
        if cfg.get("guidance_branch", True):
            for blk in self.transformer.transformer_blocks:
                blk.attn_guid = LTXAttention(query_dim=self.D, heads=self.heads, kv_heads=self.heads,
                                             dim_head=t["attention_head_dim"], bias=t["attention_bias"],
                                             cross_attention_dim=self.D, out_bias=t["attention_out_bias"])
        self.action_expert = ActionExpert(cfg)
        self.rope_interpolation_scale = tuple(cfg["rope_interpolation_scale"])

    # ----------------------------------------------------------------- naming
    def flat_state_dict(self):
        sd = {k: v for k, v in self.transformer.state_dict().items()}
        sd.update({"action_expert." + k: v for k, v in self.action_expert.state_dict().items()})
        return sd

    def load_flat_state_dict(self, sd):
        tr = {k: v for k, v in sd.items() if not k.startswith(("action_expert.", "sgwam."))}
        ae = {k[len("action_expert."):]: v for k, v in sd.items() if k.startswith("action_expert.")}
        self.transformer.load_state_dict(tr, strict=True)
        self.action_expert.load_state_dict(ae, strict=True)

    # ----------------------------------------------------------------- video stream
    def video_prep(self, video_latents, video_timestep, text_embeds, text_mask, guidance,
                   num_frames, height, width):
        tr = self.transformer
        V = video_latents.shape[0]
        rope = tr.rope(video_latents, num_frames, height, width, self.rope_interpolation_scale)
        bias = ((1 - text_mask.to(video_latents.dtype)) * -10000.0).unsqueeze(1)  # [1, 1, L]
        bias = bias.expand(V, -1, -1)
        x = tr.proj_in(video_latents)
        temb, emb = tr.time_embed(video_timestep.flatten(), batch_size=V, hidden_dtype=x.dtype)
        temb = temb.view(V, -1, temb.size(-1))  # [V, N, 6D]
        emb = emb.view(V, -1, emb.size(-1))     # [V, N, D]
        ctx = tr.caption_projection(text_embeds).expand(V, -1, -1)
        z = None if guidance is None else guidance.expand(V, -1, -1)
        return x, temb, emb, rope, ctx, bias, z

    def video_block_pre(self, blk, x, temb, rope):
        sh1, sc1, g1, sh2, sc2, g2 = ada_values(blk.scale_shift_table, temb, 6)
        n = blk.norm1(x) * (1 + sc1) + sh1
        return qkv_self(blk.attn1, n, rope), (g1, sh2, sc2, g2)

    def video_block_post(self, blk, x, qkv, mods, ctx, bias, z):
        q, k, v = qkv
        g1, sh2, sc2, g2 = mods
        x = x + blk.attn1.to_out[0](attend(q, k, v, self.heads)) * g1  # video sees video only
        c = blk.attn2(x, encoder_hidden_states=ctx, attention_mask=bias)
        if z is not None:
            c = c + blk.attn_guid(x, encoder_hidden_states=z)  # parallel branch, same x, no norm/gate
        x = x + c
        n2 = blk.norm2(x) * (1 + sc2) + sh2
        return x + blk.ff(n2) * g2

    def video_head(self, x, emb):
        tr = self.transformer
        ss = tr.scale_shift_table[None, None] + emb[:, :, None]
        shift, scale = ss[:, :, 0], ss[:, :, 1]
        return tr.proj_out(tr.norm_out(x) * (1 + scale) + shift)

    # ----------------------------------------------------------------- joint forward
    def forward(self, video_latents, video_timestep, text_embeds, text_mask, guidance,
                state, actions, action_timestep, num_frames, height, width):
        """Full joint forward: both streams advance layer by layer together."""
        x, temb, emb, rope, ctx, bias, z = self.video_prep(
            video_latents, video_timestep, text_embeds, text_mask, guidance, num_frames, height, width)
        ae = self.action_expert
        xa, temb_a, emb_a, rope_a = ae.prep(state, actions, action_timestep)
        for blk, ablk in zip(self.transformer.transformer_blocks, ae.transformer_blocks):
            qkv, mods = self.video_block_pre(blk, x, temb, rope)
            qkv_a, mods_a = ae.block_pre(ablk, xa, temb_a, rope_a)
            k_vid = qkv[1].reshape(1, -1, self.D)
            v_vid = qkv[2].reshape(1, -1, self.D)
            xa = ae.block_post(ablk, xa, qkv_a, mods_a, k_vid, v_vid)
            x = self.video_block_post(blk, x, qkv, mods, ctx, bias, z)
        return {"sample": self.video_head(x, emb), "action_velocity": ae.head(xa, emb_a)}

    # ----------------------------------------------------------------- fast mode
    def video_kv_cache(self, video_latents, video_timestep, text_embeds, text_mask, guidance,
                       num_frames, height, width):
        """Run the video stream alone; return per-layer (K, V), each [1, V*N, D].
        The last block's post-attention part and the video head are not needed."""
        x, temb, emb, rope, ctx, bias, z = self.video_prep(
            video_latents, video_timestep, text_embeds, text_mask, guidance, num_frames, height, width)
        cache = []
        blocks = self.transformer.transformer_blocks
        for i, blk in enumerate(blocks):
            qkv, mods = self.video_block_pre(blk, x, temb, rope)
            cache.append((qkv[1].reshape(1, -1, self.D), qkv[2].reshape(1, -1, self.D)))
            if i + 1 < len(blocks):
                x = self.video_block_post(blk, x, qkv, mods, ctx, bias, z)
        return cache

    def action_velocity(self, cache, state, actions, action_timestep):
        ae = self.action_expert
        xa, temb_a, emb_a, rope_a = ae.prep(state, actions, action_timestep)
        for ablk, (k_vid, v_vid) in zip(ae.transformer_blocks, cache):
            qkv_a, mods_a = ae.block_pre(ablk, xa, temb_a, rope_a)
            xa = ae.block_post(ablk, xa, qkv_a, mods_a, k_vid, v_vid)
        return ae.head(xa, emb_a)

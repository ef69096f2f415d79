#!/usr/bin/env python3
"""Golden reference for the LTX-Video DiT (diffusers `LTXVideoTransformer3DModel`).

Builds a tiny transformer from CLI config, re-randomizes every parameter
(scale_shift_tables, qk-norm weights, biases, ...), runs it in float32 on
packed latents and writes

  OUT/config.json, OUT/diffusion_pytorch_model.safetensors   (save_pretrained layout)
  OUT/golden.safetensors             scalar timestep [1], rope_interpolation_scale given
  OUT/golden_pertoken.safetensors    per-token timestep [1,N] (frame-0 tokens at 0), scale given
  OUT/golden_noscale.safetensors     scalar timestep, rope_interpolation_scale=None (raw indices)
  OUT/golden_videocoords.safetensors video_coords [1,3,N] as LTXConditionPipeline builds them

See docs/golden/ltx_transformer.md. Example:
  python gen_ltx_transformer.py --out kernels_tests/golden/ltx_transformer/tiny --seed 3
"""
import argparse
import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from safetensors.torch import load_file, save_file
from diffusers import LTXVideoTransformer3DModel


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--in-channels", type=int, default=8)
    p.add_argument("--out-channels", type=int, default=8)
    p.add_argument("--num-heads", type=int, default=4)
    p.add_argument("--head-dim", type=int, default=8)
    p.add_argument("--num-layers", type=int, default=2)
    p.add_argument("--caption-channels", type=int, default=32)
    p.add_argument("--norm-eps", type=float, default=1e-6)
    p.add_argument("--num-frames", type=int, default=2, help="latent frames F'")
    p.add_argument("--height", type=int, default=3, help="latent height H'")
    p.add_argument("--width", type=int, default=5, help="latent width W'")
    p.add_argument("--text-len", type=int, default=8, help="T (caption tokens)")
    p.add_argument("--text-valid", type=int, default=5, help="tokens with mask 1; the rest are 0")
    p.add_argument("--sigma", type=float, default=0.7, help="timestep = sigma * 1000")
    p.add_argument("--frame-rate", type=float, default=25.0)
    p.add_argument("--vae-temporal", type=int, default=8, help="VAE temporal compression (rope scale numerator)")
    p.add_argument("--vae-spatial", type=int, default=32, help="VAE spatial compression (rope scale)")
    p.add_argument("--save-dtype", choices=["float32", "bfloat16", "float16"], default="float32")
    return p.parse_args()


@torch.no_grad()
def rerandomize(model, gen):
    def normal(t, std):
        t.copy_(torch.randn(t.shape, generator=gen) * std)

    for name, p in model.named_parameters():
        if name.endswith("scale_shift_table"):
            normal(p, 0.3)
        elif ".norm_q." in name or ".norm_k." in name:  # torch RMSNorm weight over all heads
            p.copy_(0.5 + torch.rand(p.shape, generator=gen))
        elif name.endswith(".bias"):
            normal(p, 0.1)
        elif name.endswith(".weight") and p.ndim == 2:
            std = p.shape[1] ** -0.5
            if name == "time_embed.linear.weight":
                std *= 0.5  # keep (1 + scale) and gates moderate
            normal(p, std)
        else:
            raise RuntimeError(f"unhandled parameter {name} {tuple(p.shape)}")


def main():
    a = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    D = a.num_heads * a.head_dim
    model = LTXVideoTransformer3DModel(
        in_channels=a.in_channels, out_channels=a.out_channels, patch_size=1, patch_size_t=1,
        num_attention_heads=a.num_heads, attention_head_dim=a.head_dim, cross_attention_dim=D,
        num_layers=a.num_layers, activation_fn="gelu-approximate", qk_norm="rms_norm_across_heads",
        norm_elementwise_affine=False, norm_eps=a.norm_eps, caption_channels=a.caption_channels,
        attention_bias=True, attention_out_bias=True,
    ).eval()
    rerandomize(model, gen)
    sd = getattr(torch, a.save_dtype)
    if sd != torch.float32:
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(p.to(sd).to(torch.float32))

    Fp, Hp, Wp = a.num_frames, a.height, a.width
    N = Fp * Hp * Wp
    T = a.text_len
    # Unpacked latents [1, C, F', H', W'] -> packed [1, N, C] in (f, h, w) order (LTXPipeline._pack_latents, p=1)
    lat = torch.randn(1, a.in_channels, Fp, Hp, Wp, generator=gen)
    hidden = lat.permute(0, 2, 3, 4, 1).reshape(1, N, a.in_channels).contiguous()
    enc = torch.randn(1, T, a.caption_channels, generator=gen)
    emask = torch.zeros(1, T, dtype=torch.int64)
    emask[0, : a.text_valid] = 1
    t = torch.tensor([a.sigma * 1000.0], dtype=torch.float32)
    # LTXImageToVideoPipeline: timestep = t.expand(B).unsqueeze(-1) * (1 - conditioning_mask); frame 0 is clean
    cond = torch.zeros(1, N)
    cond[0, : Hp * Wp] = 1.0
    t_tok = (t.expand(1).unsqueeze(-1) * (1 - cond)).contiguous()
    # pipelines pass a python tuple of floats
    rope_scale = (a.vae_temporal / a.frame_rate, float(a.vae_spatial), float(a.vae_spatial))
    # LTXConditionPipeline video_coords: latent index * (8, 32, 32), frame: clamp(8f + 1 - 8, 0) / frame_rate
    ff, hh, ww = torch.meshgrid(torch.arange(Fp), torch.arange(Hp), torch.arange(Wp), indexing="ij")
    vc = torch.stack([ff, hh, ww], 0).reshape(1, 3, N)
    vc = vc * torch.tensor([a.vae_temporal, a.vae_spatial, a.vae_spatial])[None, :, None]
    vc[:, 0] = (vc[:, 0] + 1 - a.vae_temporal).clamp(min=0)
    vc = vc.float()
    vc[:, 0] = vc[:, 0] * (1.0 / a.frame_rate)

    def run(m, timestep, scale, video_coords=None):
        with torch.no_grad():
            return m(hidden_states=hidden, encoder_hidden_states=enc, timestep=timestep,
                     encoder_attention_mask=emask.bool(), num_frames=Fp, height=Hp, width=Wp,
                     rope_interpolation_scale=scale, video_coords=video_coords, return_dict=False)[0]

    # intermediate: rope tables of the main case
    with torch.no_grad():
        cos, sin = model.rope(hidden, Fp, Hp, Wp, rope_scale, None)
        temb, emb_t = model.time_embed(t.flatten(), batch_size=1, hidden_dtype=torch.float32)

    cases = {
        "golden": (t, rope_scale, None),
        "golden_pertoken": (t_tok, rope_scale, None),
        "golden_noscale": (t, None, None),
        "golden_videocoords": (t_tok, None, vc),
    }
    outs = {k: run(model, *v) for k, v in cases.items()}

    os.makedirs(a.out, exist_ok=True)
    model.save_pretrained(a.out, safe_serialization=True)
    wpath = os.path.join(a.out, "diffusion_pytorch_model.safetensors")
    if sd != torch.float32:
        w = load_file(wpath)
        save_file({k: v.to(sd).contiguous() for k, v in w.items()}, wpath, metadata={"format": "pt"})
    # round trip
    re = LTXVideoTransformer3DModel.from_pretrained(a.out, torch_dtype=torch.float32).eval()
    for k, (tt, sc, v) in cases.items():
        o2 = run(re, tt, sc, v)
        assert torch.allclose(o2, outs[k], atol=1e-6), (k, (o2 - outs[k]).abs().max())

    common = {
        "hidden_states": hidden,
        "encoder_hidden_states": enc.contiguous(),
        "encoder_attention_mask": emask,
        "num_frames": torch.tensor([Fp], dtype=torch.int64),
        "height": torch.tensor([Hp], dtype=torch.int64),
        "width": torch.tensor([Wp], dtype=torch.int64),
    }
    scale_t = torch.tensor(rope_scale, dtype=torch.float32)
    meta = {"generator": "weights_tool/python/gen_ltx_transformer.py", "seed": str(a.seed)}
    for k, (tt, sc, v) in cases.items():
        g = dict(common)
        g["timestep"] = tt.float().contiguous()
        if sc is not None:
            g["rope_interpolation_scale"] = scale_t
        if v is not None:
            g["video_coords"] = v.contiguous()
        if k == "golden":
            g["rope_cos"] = cos.contiguous()
            g["rope_sin"] = sin.contiguous()
            g["embedded_timestep"] = emb_t.contiguous()
            g["temb"] = temb.contiguous()
        g["sample"] = outs[k].contiguous()
        m = dict(meta, case=k, rope_interpolation_scale="none" if sc is None else repr(sc))
        save_file(g, os.path.join(a.out, k + ".safetensors"), metadata={"info": json.dumps(m, sort_keys=True)})
        rms = outs[k].pow(2).mean().sqrt().item()
        print(f"{k}: N={N} D={D} sample rms={rms:.4f}")


if __name__ == "__main__":
    main()

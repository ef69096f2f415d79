#!/usr/bin/env python3
"""Golden reference for the LTX-Video causal VAE (diffusers `AutoencoderKLLTXVideo`).

Builds a tiny VAE in the 0.9.0 / 0.9.1 / 0.9.5 block layout (--layout picks the
structural flags; every size is a CLI argument), re-randomizes every parameter
and buffer (norm affines, per-channel noise scales, scale_shift_tables,
timestep_scale_multiplier, latents_mean/std, ...), runs it in float32 with
tiling/slicing/framewise off and writes

  OUT/config.json, OUT/diffusion_pytorch_model.safetensors   (save_pretrained layout)
  OUT/golden_enc_image.safetensors   F=1 still image  -> posterior mean   (--image-* ; 0 frames = skip)
  OUT/golden_enc_video.safetensors   F=1+k*T frames   -> posterior mean   (--video-* ; 0 frames = skip)
  OUT/golden_dec.safetensors         latents (+timestep) -> decoded video (--dec-*   ; 0 frames = skip)

See docs/golden/ltx_vae.md. Examples:
  python gen_ltx_vae.py --layout 0.9.1 --out kernels_tests/golden/ltx_vae/tiny_091 --seed 5
  python gen_ltx_vae.py --layout 0.9.5 --out kernels_tests/golden/ltx_vae/tiny_095 --seed 6 --image-frames 0
"""
import argparse
import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from safetensors.torch import load_file, save_file
from diffusers import AutoencoderKLLTXVideo
from diffusers.models.autoencoders import autoencoder_kl_ltx as ltx_mod

# Tiny presets that keep the block structure of each released layout.
PRESETS = {
    "0.9.0": dict(
        block_out_channels=[4, 8, 8, 8], down_block_types=["LTXVideoDownBlock3D"] * 4,
        layers_per_block=[1, 1, 1, 1, 1], spatio_temporal_scaling=[1, 1, 0, 0],
        downsample_type=["conv"] * 4,
        decoder_block_out_channels=[4, 8, 8, 8], decoder_layers_per_block=[1, 1, 1, 1, 1],
        decoder_spatio_temporal_scaling=[1, 1, 0, 0], decoder_inject_noise=[0, 0, 0, 0, 0],
        upsample_residual=[0, 0, 0, 0], upsample_factor=[1, 1, 1, 1], timestep_conditioning=0,
        spatial_compression_ratio=None, temporal_compression_ratio=None,
    ),
    "0.9.1": dict(
        block_out_channels=[4, 8, 8, 8], down_block_types=["LTXVideoDownBlock3D"] * 4,
        layers_per_block=[1, 1, 1, 1, 1], spatio_temporal_scaling=[1, 1, 0, 0],
        downsample_type=["conv"] * 4,
        decoder_block_out_channels=[8, 16], decoder_layers_per_block=[1, 1, 1],
        decoder_spatio_temporal_scaling=[1, 1], decoder_inject_noise=[1, 1, 0],
        upsample_residual=[1, 1], upsample_factor=[2, 2], timestep_conditioning=1,
        spatial_compression_ratio=None, temporal_compression_ratio=None,
    ),
    "0.9.5": dict(
        block_out_channels=[4, 8, 8, 8], down_block_types=["LTXVideo095DownBlock3D"] * 3,
        layers_per_block=[1, 1, 1, 1], spatio_temporal_scaling=[1, 1, 1],
        downsample_type=["spatial", "temporal", "spatiotemporal"],
        decoder_block_out_channels=[8, 16], decoder_layers_per_block=[1, 1, 1],
        decoder_spatio_temporal_scaling=[1, 1], decoder_inject_noise=[0, 0, 0],
        upsample_residual=[1, 1], upsample_factor=[2, 2], timestep_conditioning=1,
        spatial_compression_ratio=16, temporal_compression_ratio=4,
    ),
}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", choices=sorted(PRESETS), default="0.9.1",
                   help="structural preset; any field below overrides it")
    ints = lambda s: [int(x) for x in s.split(",")]
    strs = lambda s: s.split(",")
    for name, conv in [("block-out-channels", ints), ("down-block-types", strs), ("layers-per-block", ints),
                       ("spatio-temporal-scaling", ints), ("downsample-type", strs),
                       ("decoder-block-out-channels", ints), ("decoder-layers-per-block", ints),
                       ("decoder-spatio-temporal-scaling", ints), ("decoder-inject-noise", ints),
                       ("upsample-residual", ints), ("upsample-factor", ints)]:
        p.add_argument("--" + name, type=conv, default=None, help="comma list")
    p.add_argument("--timestep-conditioning", type=int, choices=[0, 1], default=None)
    p.add_argument("--spatial-compression-ratio", type=int, default=None)
    p.add_argument("--temporal-compression-ratio", type=int, default=None)
    p.add_argument("--latent-channels", type=int, default=16)
    p.add_argument("--patch-size", type=int, default=4)
    p.add_argument("--patch-size-t", type=int, default=1)
    p.add_argument("--resnet-norm-eps", type=float, default=1e-6)
    # inputs
    p.add_argument("--image-frames", type=int, default=1, help="frames of the 'image' encoder case (0 = skip)")
    p.add_argument("--image-height", type=int, default=64)
    p.add_argument("--image-width", type=int, default=96)
    p.add_argument("--video-frames", type=int, default=9, help="0 = skip")
    p.add_argument("--video-height", type=int, default=16)
    p.add_argument("--video-width", type=int, default=32)
    p.add_argument("--dec-frames", type=int, default=2, help="latent frames of the decoder case (0 = skip)")
    p.add_argument("--dec-height", type=int, default=2)
    p.add_argument("--dec-width", type=int, default=3)
    p.add_argument("--decode-timestep", type=float, default=0.05)
    p.add_argument("--save-dtype", choices=["float32", "bfloat16", "float16"], default="bfloat16",
                   help="dtype of the saved weights; goldens are computed in f32 from the rounded weights")
    return p.parse_args()


def build_config(a):
    c = dict(PRESETS[a.layout])
    for k in list(c):
        v = getattr(a, k, None)
        if v is not None:
            c[k] = v
    boolify = ["spatio_temporal_scaling", "decoder_spatio_temporal_scaling", "decoder_inject_noise",
               "upsample_residual"]
    for k in boolify:
        c[k] = tuple(bool(x) for x in c[k])
    for k in ["block_out_channels", "down_block_types", "layers_per_block", "downsample_type",
              "decoder_block_out_channels", "decoder_layers_per_block", "upsample_factor"]:
        c[k] = tuple(c[k])
    c["timestep_conditioning"] = bool(c["timestep_conditioning"])
    c.update(in_channels=3, out_channels=3, latent_channels=a.latent_channels, patch_size=a.patch_size,
             patch_size_t=a.patch_size_t, resnet_norm_eps=a.resnet_norm_eps, scaling_factor=1.0,
             encoder_causal=True, decoder_causal=False)
    return c


@torch.no_grad()
def rerandomize(model, gen):
    def normal(t, std):
        t.copy_(torch.randn(t.shape, generator=gen) * std)

    for name, p in model.named_parameters():
        if name.endswith("timestep_scale_multiplier"):
            p.copy_(500.0 + 1000.0 * torch.rand(p.shape, generator=gen))  # U(500, 1500), ~1000 in 0.9.1
        elif name.endswith("scale_shift_table"):
            normal(p, 0.3)
        elif "per_channel_scale" in name:
            normal(p, 0.5)
        elif ".norm3." in name and name.endswith(".weight"):  # LayerNorm affine on the shortcut
            p.copy_(0.5 + torch.rand(p.shape, generator=gen))
        elif name.endswith(".bias"):
            normal(p, 0.1)
        elif name.endswith(".weight") and p.ndim in (2, 5):  # Linear / Conv3d
            fan_in = p[0].numel()
            normal(p, fan_in ** -0.5)
        else:
            raise RuntimeError(f"unhandled parameter {name} {tuple(p.shape)}")
    C = model.latents_mean.numel()
    model.latents_mean.copy_(torch.randn(C, generator=gen) * 0.5)
    model.latents_std.copy_(0.5 + 1.5 * torch.rand(C, generator=gen))


class NoiseRecorder:
    """Records (or zeroes) the spatial noise that inject_noise resnets draw with torch.randn."""

    def __init__(self, model, zero=False):
        self.zero = zero
        self.rec = {}
        self.cur = None
        self.count = 0
        self.handles = []
        for name, m in model.named_modules():
            if isinstance(m, ltx_mod.LTXVideoResnetBlock3d) and m.per_channel_scale1 is not None:
                self.handles.append(m.register_forward_pre_hook(self._pre(name)))

    def _pre(self, name):
        def hook(mod, args):
            self.cur = name
            self.count = 0
        return hook

    def __enter__(self):
        self.orig = torch.randn

        def randn(*args, **kw):
            out = self.orig(*args, **kw)
            if self.zero:
                out = torch.zeros_like(out)
            self.count += 1
            self.rec[f"injected_noise.{self.cur}.{self.count}"] = out.detach().clone()
            return out

        torch.randn = randn
        return self

    def __exit__(self, *exc):
        torch.randn = self.orig
        for h in self.handles:
            h.remove()


def main():
    a = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    cfg = build_config(a)
    model = AutoencoderKLLTXVideo(**cfg).eval()
    model.disable_tiling()
    model.disable_slicing()
    model.use_framewise_encoding = False
    model.use_framewise_decoding = False
    rerandomize(model, gen)
    sd = getattr(torch, a.save_dtype)
    if sd != torch.float32:
        with torch.no_grad():
            for t in list(model.parameters()) + list(model.buffers()):
                t.copy_(t.to(sd).to(torch.float32))

    os.makedirs(a.out, exist_ok=True)
    model.save_pretrained(a.out, safe_serialization=True)
    wpath = os.path.join(a.out, "diffusion_pytorch_model.safetensors")
    if sd != torch.float32:
        w = load_file(wpath)
        save_file({k: v.to(sd).contiguous() for k, v in w.items()}, wpath, metadata={"format": "pt"})
    re = AutoencoderKLLTXVideo.from_pretrained(a.out, torch_dtype=torch.float32).eval()
    re.disable_tiling()
    meta = {"generator": "weights_tool/python/gen_ltx_vae.py", "seed": a.seed, "layout": a.layout}
    print(f"spatial x{model.spatial_compression_ratio} temporal x{model.temporal_compression_ratio}, "
          f"params {sum(p.numel() for p in model.parameters())}")

    def enc_case(tag, F, H, W):
        x = (torch.rand(1, 3, F, H, W, generator=gen) * 2 - 1).contiguous()
        with torch.no_grad():
            post = model.encode(x).latent_dist
            post2 = re.encode(x).latent_dist
        assert torch.allclose(post.mean, post2.mean, atol=1e-6)
        mean = post.mean
        norm = (mean - model.latents_mean.view(1, -1, 1, 1, 1)) * model.config.scaling_factor \
            / model.latents_std.view(1, -1, 1, 1, 1)
        g = {
            "sample": x,
            "latent_mean": mean.contiguous(),
            "latent_logvar": post.logvar[:, :1].contiguous(),  # clamped to [-30, 20]; shared by all channels
            "latents_mean": model.latents_mean.detach().clone(),
            "latents_std": model.latents_std.detach().clone(),
            "latent_normalized": norm.contiguous(),
        }
        save_file(g, os.path.join(a.out, f"golden_{tag}.safetensors"), metadata={"info": json.dumps(dict(meta, case=tag), sort_keys=True)})
        print(f"{tag}: sample {tuple(x.shape)} -> mean {tuple(mean.shape)} rms {mean.pow(2).mean().sqrt():.4f}")

    if a.image_frames:
        enc_case("enc_image", a.image_frames, a.image_height, a.image_width)
    if a.video_frames:
        enc_case("enc_video", a.video_frames, a.video_height, a.video_width)
    if a.dec_frames:
        z = torch.randn(1, a.latent_channels, a.dec_frames, a.dec_height, a.dec_width, generator=gen)
        t = torch.tensor([a.decode_timestep], dtype=torch.float32) if cfg["timestep_conditioning"] else None
        torch.manual_seed(a.seed + 1000)
        with torch.no_grad(), NoiseRecorder(model) as nr:
            dec = model.decode(z, t).sample
        g = {"latents": z.contiguous(), "decoded": dec.contiguous()}
        if t is not None:
            g["timestep"] = t
        if nr.rec:
            g.update({k: v.contiguous() for k, v in nr.rec.items()})
            with torch.no_grad(), NoiseRecorder(model, zero=True):
                g["decoded_nonoise"] = model.decode(z, t).sample.contiguous()
            # replay the recorded noise through the reloaded model
            it = iter(nr.rec.values())
            orig = torch.randn
            torch.randn = lambda *aa, **kk: next(it).clone()
            try:
                with torch.no_grad():
                    dec2 = re.decode(z, t).sample
            finally:
                torch.randn = orig
            assert torch.allclose(dec2, dec, atol=1e-5), (dec2 - dec).abs().max()
            print(f"  recorded {len(nr.rec)} injected-noise tensors; |decoded - decoded_nonoise| max "
                  f"{(g['decoded'] - g['decoded_nonoise']).abs().max():.4f}")
        else:
            with torch.no_grad():
                dec2 = re.decode(z, t).sample
            assert torch.allclose(dec2, dec, atol=1e-5)
        save_file(g, os.path.join(a.out, "golden_dec.safetensors"), metadata={"info": json.dumps(dict(meta, case="dec"), sort_keys=True)})
        print(f"dec: latents {tuple(z.shape)} -> {tuple(dec.shape)} rms {dec.pow(2).mean().sqrt():.4f}")


if __name__ == "__main__":
    main()

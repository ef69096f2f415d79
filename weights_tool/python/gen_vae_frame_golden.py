#!/usr/bin/env python3
"""Golden of the VAE camera-frame path (src/policy/camera.rs, src/pil_resize.rs): a 480x640
camera frame prepared as diffusers' LTX-Video pipelines prepare a conditioning image, and
Pillow's Lanczos / bilinear resampling on small cases.

Pinned versions (weights_tool/python/requirements.txt): torch 2.15.0, diffusers 0.43.0,
Pillow 13.0.0, numpy 2.4.6, safetensors 0.8.0; one torch thread.

    target/debug/weights_tool init --preset tiny --seed 3 --out /tmp/vae_frame_bundle
    /work/venv/bin/python weights_tool/python/gen_vae_frame_golden.py --bundle /tmp/vae_frame_bundle

Writes kernels_tests/golden/preprocess/vae_frame.safetensors with
  input_png            u8 [n]           the 480x640 RGB frame as PNG bytes (smooth gradients, hard-edged
                                        blocks, 1-pixel lines, a checkerboard, a patch of seeded noise)
  default.pixel_values f32 [1,3,H,W]    VideoProcessor(vae_scale_factor=32).preprocess(frame, height=H,
                                        width=W) at the default vae_frame (256x256): PIL Lanczos to HxW
                                        (resize_mode "default": stretched), /255 in float32, 2x - 1
  default.latents      f32 [1,C,1,h,w]  AutoencoderKLLTXVideo(bundle vae config + weights).encode of
                                        default.pixel_values[:, :, None]: posterior mode (mean),
                                        normalized (z - latents_mean) * scaling_factor / latents_std
  {crop,fill}.{j}      u8 [h,w,3]       VaeImageProcessor.resize(frame, h, w, resize_mode) (the uint8
                                        frame `preprocess(..., resize_mode=...)` maps to [-1, 1]) for the
                                        targets of metadata `mode_targets` (both aspect cases)
  src.{j}              u8 [h,w,3]       seeded random images
  {lanczos,bilinear}.{j} u8 [h',w',3]   Image.resize((w', h'), LANCZOS / BILINEAR) of src.{j}
and beside it vae_frame.json: the frame settings, targets, bundle (preset, seed, vae weights crc32 and
size, so the Rust test re-creates the bundle and detects an init drift), versions.
"""

import argparse
import io
import json
import os
import zlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

OUT = Path(__file__).resolve().parents[2] / "kernels_tests" / "golden" / "preprocess" / "vae_frame.safetensors"
FRAME_H, FRAME_W = 480, 640
VAE_H, VAE_W = 256, 256
MODE_TARGETS = [(64, 96), (96, 64)]  # wider and taller than the 3:4 frame: both branches of crop/fill
# (src h, src w, dst h, dst w): down, up, mixed, tiny, odd, and both Pillow 13 pass orders
CASES = [
    (37, 53, 32, 48),
    (20, 30, 64, 48),
    (40, 25, 16, 64),
    (9, 70, 32, 16),
    (1, 5, 3, 2),
    (64, 64, 21, 13),
    (19, 22, 6, 16),   # height shrinks > 2x the width's: vertical pass first
    (26, 29, 8, 17),
    (48, 64, 48, 20),  # one axis only
]


def make_frame(seed):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:FRAME_H, 0:FRAME_W].astype(np.float64)
    img = np.stack([
        40 + 180 * xx / FRAME_W,
        60 + 150 * yy / FRAME_H,
        128 + 100 * np.sin((xx + 2 * yy) / 57.0),
    ], -1)
    img[100:180, 90:260] = [220, 30, 35]     # hard-edged blocks
    img[300:420, 400:590] = [25, 60, 200]
    img[240:244, :] = 250                    # thin bright and dark lines: Lanczos rings and clips
    img[:, 333] = 0
    img[:, 334] = 255
    cy, cx = np.mgrid[0:FRAME_H, 0:FRAME_W]
    img[(cy - 120) ** 2 + (cx - 500) ** 2 < 55 ** 2] = [240, 200, 20]
    check = ((cy // 2 + cx // 2) % 2 == 0)[350:430, 60:200]
    img[350:430, 60:200][check] = 255
    img[350:430, 60:200][~check] = 0
    img[20:84, 20:84] = rng.integers(0, 256, (64, 64, 3))
    return np.clip(img, 0, 255).round().astype(np.uint8)


def crc32_file(p):
    return zlib.crc32(Path(p).read_bytes()) & 0xFFFFFFFF


@torch.no_grad()
def vae_latents(bundle, manifest, x):
    from diffusers import AutoencoderKLLTXVideo

    cfg = {k: v for k, v in manifest["components"]["vae"]["config"].items() if not k.startswith("_")}
    vae = AutoencoderKLLTXVideo(**cfg).eval().float()
    sd = {}
    for rel in manifest["components"]["vae"]["weights"]:
        sd.update({k: v.float() for k, v in load_file(str(bundle / rel)).items()})
    vae.load_state_dict(sd, strict=True)
    z = vae.encode(x.unsqueeze(2)).latent_dist.mode()
    mean = vae.latents_mean.view(1, -1, 1, 1, 1)
    std = vae.latents_std.view(1, -1, 1, 1, 1)
    return (z - mean) * vae.config.scaling_factor / std


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, help="a bundle written by `weights_tool init --preset tiny --seed S`")
    ap.add_argument("--frame-seed", type=int, default=21)
    ap.add_argument("--case-seed", type=int, default=22)
    args = ap.parse_args()
    torch.set_num_threads(1)
    import diffusers
    import PIL
    from diffusers.video_processor import VideoProcessor

    bundle = Path(args.bundle)
    manifest = json.loads((bundle / "sgwam.json").read_text())
    src = manifest["components"]["vae"].get("source", "")
    assert src.startswith("random init, seed "), f"not a random-init bundle: {src!r}"
    # The default vae_frame (sgwam-2b's; the tiny preset's own is 64x96): only the VAE weights come from the bundle.
    frame_cfg = {"height": VAE_H, "width": VAE_W, "resample": "lanczos", "resize_mode": "default"}

    frame = make_frame(args.frame_seed)
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", optimize=True)
    png = buf.getvalue()
    pil = Image.open(io.BytesIO(png)).convert("RGB")
    assert (np.asarray(pil) == frame).all()

    vp = VideoProcessor(vae_scale_factor=32)
    assert vp.config.resample == "lanczos" and vp.config.do_resize and vp.config.do_normalize
    assert vp.get_default_height_width(pil, VAE_H, VAE_W) == (VAE_H, VAE_W)
    x = vp.preprocess(pil, height=VAE_H, width=VAE_W)
    assert x.dtype == torch.float32 and tuple(x.shape) == (1, 3, VAE_H, VAE_W), (x.dtype, x.shape)
    # The resize inside preprocess is PIL's Lanczos: the same bytes as calling Pillow directly.
    direct = np.asarray(pil.resize((VAE_W, VAE_H), Image.Resampling.LANCZOS))
    assert torch.equal(x, 2.0 * (torch.from_numpy(direct.astype(np.float32) / 255.0).permute(2, 0, 1)[None]) - 1.0)

    gold = {"input_png": torch.frombuffer(bytearray(png), dtype=torch.uint8), "default.pixel_values": x}
    gold["default.latents"] = vae_latents(bundle, manifest, x)
    for mode in ["crop", "fill"]:
        for j, (h, w) in enumerate(MODE_TARGETS):
            r = vp.resize(pil, h, w, resize_mode=mode)
            assert r.size == (w, h), (mode, r.size)
            u8 = np.asarray(r)
            p = vp.preprocess(pil, height=h, width=w, resize_mode=mode)
            assert torch.equal(p, 2.0 * (torch.from_numpy(u8.astype(np.float32) / 255.0).permute(2, 0, 1)[None]) - 1.0)
            gold[f"{mode}.{j}"] = torch.from_numpy(u8.copy())

    rng = np.random.default_rng(args.case_seed)
    for j, (sh, sw, dh, dw) in enumerate(CASES):
        s = rng.integers(0, 256, (sh, sw, 3), dtype=np.uint8)
        gold[f"src.{j}"] = torch.from_numpy(s)
        for name, f in [("lanczos", Image.Resampling.LANCZOS), ("bilinear", Image.Resampling.BILINEAR)]:
            gold[f"{name}.{j}"] = torch.from_numpy(np.asarray(Image.fromarray(s).resize((dw, dh), f)).copy())

    weights = {rel: {"crc32": crc32_file(bundle / rel), "bytes": (bundle / rel).stat().st_size}
               for rel in manifest["components"]["vae"]["weights"]}
    meta = {
        "generator": "weights_tool/python/gen_vae_frame_golden.py",
        "frame_size": [FRAME_H, FRAME_W],
        "frame_seed": args.frame_seed,
        "vae_frame": frame_cfg,
        "mode_targets": MODE_TARGETS,
        "cases": CASES,
        "bundle": {"preset": manifest.get("preset"), "seed": int(src.split()[-1]), "dtype": "bf16", "vae_weights": weights},
        "versions": {"torch": torch.__version__, "diffusers": diffusers.__version__, "pillow": PIL.__version__,
                     "numpy": np.__version__},
    }
    g = {k: v.contiguous() for k, v in sorted(gold.items())}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file(g, str(OUT), metadata={"format": "pt"})
    OUT.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes; input PNG {len(png)} bytes)")
    print(f"  latents {list(g['default.latents'].shape)}, |z| max {float(g['default.latents'].abs().max()):.3f}")
    print(f"  pixel_values range [{float(x.min()):.4f}, {float(x.max()):.4f}]")


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    main()

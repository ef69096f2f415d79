#!/usr/bin/env python3
"""Fixture for the Rust image preprocessing (src/model/qwen3_5/preprocess.rs).

Writes kernels_tests/golden/preprocess/qwen_resize.safetensors with
  src.{j}        u8 [h, w, 3]   random RGB images (seeded)
  pil.{j}        u8 [h', w', 3] Pillow Image.resize((w', h'), BICUBIC) of src.{j}
                                (up, down, one axis each way, tiny and odd sizes, both pass orders
                                of Pillow 13's ImagingResampleInner)
  proc.src       u8 [h, w, 3]   an image whose sides are not multiples of patch*merge
  proc.pixel_values f32 [N, 3*2*p*p], proc.image_grid_thw i64 [1, 3]
                                transformers 5.27.1 Qwen2VLImageProcessorPil output for
                                proc.src (smart_resize + Pillow bicubic + rescale/normalize + patchify)
Metadata: `targets` (JSON list of [h', w']), `proc_config` (the processor settings, JSON).

    /work/venv/bin/python weights_tool/python/gen_preprocess_fixture.py
"""

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file

OUT = Path(__file__).resolve().parents[2] / "kernels_tests" / "golden" / "preprocess" / "qwen_resize.safetensors"

# (src h, src w, dst h, dst w)
CASES = [
    (37, 53, 32, 48),   # down both, non-integer ratios
    (20, 30, 64, 48),   # up both
    (40, 25, 16, 64),   # down h, up w
    (9, 70, 32, 16),    # up h, strong down w
    (1, 5, 3, 2),       # one-pixel source row
    (64, 64, 21, 13),   # odd targets
    (19, 22, 6, 16),    # both down, height shrinks > 2x the width's: Pillow 13 runs the vertical pass first
    (26, 29, 8, 17),    # both down, just under that rule: horizontal first
    (20, 25, 16, 64),   # down h, up w: vertical first
]
PROC = dict(patch_size=8, merge_size=2, temporal_patch_size=2, image_mean=[0.5, 0.5, 0.5],
            image_std=[0.5, 0.5, 0.5], size={"shortest_edge": 256, "longest_edge": 1024},
            do_resize=True, do_rescale=True, do_normalize=True, resample=3)


def main():
    rng = np.random.default_rng(1234)
    t = {}
    for j, (h, w, th, tw) in enumerate(CASES):
        # Smooth-ish content plus noise, so both flat and sharp regions are exercised.
        yy, xx = np.mgrid[0:h, 0:w]
        base = (127 + 100 * np.sin(yy[..., None] * 0.7 + xx[..., None] * 0.3 + np.arange(3))).astype(np.float64)
        img = np.clip(base + rng.normal(0, 40, (h, w, 3)), 0, 255).astype(np.uint8)
        out = np.asarray(Image.fromarray(img, "RGB").resize((tw, th), Image.BICUBIC))
        t[f"src.{j}"] = torch.from_numpy(img.copy())
        t[f"pil.{j}"] = torch.from_numpy(out.copy())
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    proc = Qwen2VLImageProcessorPil(**PROC)
    src = rng.integers(0, 256, (45, 70, 3), dtype=np.uint8)  # smart_resize: 48 x 64 exceeds max 1024 px -> 16 x 32
    r = proc(images=[Image.fromarray(src, "RGB")], return_tensors="np")
    t["proc.src"] = torch.from_numpy(src)
    t["proc.pixel_values"] = torch.from_numpy(np.ascontiguousarray(r["pixel_values"], dtype=np.float32))
    t["proc.image_grid_thw"] = torch.from_numpy(np.asarray(r["image_grid_thw"], dtype=np.int64))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file(t, str(OUT), metadata={"targets": json.dumps([[c[2], c[3]] for c in CASES]), "proc_config": json.dumps(PROC)})
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes); proc grid {r['image_grid_thw'].tolist()}")


if __name__ == "__main__":
    main()

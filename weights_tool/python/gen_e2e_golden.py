#!/usr/bin/env python3
"""End-to-end golden: one control step (planner -> fusion -> world-action model -> sampler) of a
Rust-written random-init bundle, run entirely in the upstream PyTorch modules. Doc: docs/golden/e2e.md.

    target/debug/weights_tool init --preset tiny --seed 5 --out /tmp/e2e_bundle
    /work/venv/bin/python weights_tool/python/gen_e2e_golden.py --bundle /tmp/e2e_bundle \
        --out kernels_tests/golden/e2e/tiny

The bundle is NOT committed: the Rust test re-creates it with `write_random_bundle` (same preset and
seed) and checks its weight files against the CRC-32s recorded here, so a drift of the Rust init is
reported as such and not as a model mismatch.

Stages and the upstream code that runs them (float32 throughout, weights widened from the bundle's bf16):
  preprocess  transformers Qwen2VLImageProcessorPil built from the bundle's preprocessor config; the
              images are 256x256 = min_pixels and a multiple of patch*merge = 32, so smart_resize
              is the identity, and 256 is also the VAE side (multiple of 32, <= 256): no resampling
              anywhere in the pipeline.
  planner     transformers Qwen3_5ForConditionalGeneration (bundle config, bundle weights): vision
              tower via get_image_features, image embeddings scattered into the <|image_pad|> rows,
              then K x [base|tg|spa] query embeddings (sgwam.queries.*) appended as input embeddings;
              3D positions from get_rope_index for the chat-template ids, the query slots continuing
              the last text position (T = H = W); one causal pass of the language model, final norm.
              Prompt: "<|im_start|>user\\n" + per image "<|vision_start|>" + pad*N + "<|vision_end|>"
              + instruction + "<|im_end|>\\n<|im_start|>assistant\\n", tokenized by `tokenizers` from
              the bundle's planner/tokenizer.json. One sequence per view (shared weights).
  heads       sgwam_ref SGWAMHeads (resamplers, fusion, PE) -> Z [V*K*P, D].
  text        transformers T5EncoderModel, ids = tokenizer(instruction) + </s>, padded with 0 to
              max_length (128, the bundle config's default), run without the mask (diffusers
              LTXPipeline); the mask goes to the DiT cross-attention only.
  vae         diffusers VideoProcessor.preprocess (to [-1, 1]) then AutoencoderKLLTXVideo.encode ->
              posterior mode (mean), normalized (z - latents_mean) * scaling_factor / latents_std as
              LTXImageToVideoPipeline._normalize_latents, packed (f, h, w) -> [V, N, C].
  wam         sgwam_ref SGWAM (diffusers LTXVideoTransformer3DModel + attn_guid + action expert),
              sample_actions_fast: video pass at t = 0 (guided, and unguided when w != 1), N Euler
              steps on the shifted action schedule, CFG v = v_u + w (v_c - v_u).
  stats       state normalized and actions un-normalized (f64) with the statistics stored in the
              golden (the test writes them into the bundle's sgwam.json: random-init bundles ship
              identity statistics, which would not exercise this stage).

--mode joint (-> kernels_tests/golden/e2e/tiny_joint): 64x64 frames (the bundle's Qwen min_pixels
lowered to 64*64 through `manifest_overrides`, so smart_resize stays the identity), and instead of
the fast sampler sgwam_ref `sample_joint` (after diffusers' LTXImageToVideoPipeline: conditioning
mask, per-token timesteps, the bundle's LTX scheduler config, CFG on both streams) over 9 frames
-> 2 latent frames, with video noise [V, C, F', H', W'] drawn after the action noise; then
`decode_video` (the pipeline's unpack, de-normalize, timestep-conditioned decode at t = 0) of the
final latents for the --decode-scales, with the decoder's injected noise zeroed.
"""

import argparse
import json
import os
import sys
import zlib
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

from sgwam_ref.fusion import SGWAMHeads  # noqa: E402
from sgwam_ref.sampler import decode_video, sample_actions_fast, sample_joint, shifted_schedule  # noqa: E402
from sgwam_ref.wam import SGWAM  # noqa: E402

INSTRUCTION = "put the black bowl on the plate"
IMAGE_SIDE = 256  # fast mode; joint mode uses JOINT_IMAGE_SIDE
JOINT_IMAGE_SIDE = 64
JOINT_FRAMES = 9  # SPEC §8: 9 frames -> 2 latent frames with the conditioning frame
# Non-trivial statistics (both modes) for the test to write into the bundle's manifest.
NORMALIZATION = {
    "action": {"mode": "quantile", "q01": [-0.9, -1.1, -0.4, -0.5, -0.25, -0.6, 0.0],
               "q99": [1.2, 0.8, 0.7, 0.5, 0.35, 0.3, 1.0]},
    "state": {"mode": "mean_std", "mean": [0.1, -0.2, 0.3, 0.05, -0.1, 0.2, 0.0, 0.4],
              "std": [0.5, 1.5, 0.8, 0.25, 1.0, 0.6, 2.0, 0.9], "eps": 1e-6},
}


def crc32_file(p):
    return zlib.crc32(Path(p).read_bytes()) & 0xFFFFFFFF


def load_component(bundle, manifest, name):
    sd = {}
    for rel in manifest["components"][name]["weights"]:
        for k, v in load_file(str(bundle / rel)).items():
            sd[k] = v.float()
    return sd


def make_images(seed, cams, side=IMAGE_SIDE):
    """A smooth colour pattern plus seeded noise per view (uint8 HxWx3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:side, 0:side].astype(np.float64)
    out = []
    for v, _ in enumerate(cams):
        base = np.stack([
            128 + 90 * np.sin(xx / (17.0 + 5 * v) + v),
            128 + 90 * np.cos(yy / (23.0 - 3 * v)),
            128 + 60 * np.sin((xx + yy) / 31.0 + 2 * v),
        ], -1)
        img = np.clip(base + rng.normal(0, 25, base.shape), 0, 255).round().astype(np.uint8)
        out.append(img)
    return out


def normalize_state(s, st):
    s = np.asarray(s, np.float64)
    if st["mode"] == "mean_std":
        return ((s - np.asarray(st["mean"])) / (np.asarray(st["std"]) + st.get("eps", 0.0))).astype(np.float32)
    q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
    return (2 * (s - q01) / (q99 - q01 + st.get("eps", 0.0)) - 1).astype(np.float32)


def unnormalize_actions(x, st):
    x = np.asarray(x, np.float64)
    if st["mode"] == "mean_std":
        return (x * (np.asarray(st["std"]) + st.get("eps", 0.0)) + np.asarray(st["mean"])).astype(np.float32)
    q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
    return ((x + 1) / 2 * (q99 - q01 + st.get("eps", 0.0)) + q01).astype(np.float32)


@torch.no_grad()
def planner_and_heads(bundle, manifest, images, instruction):
    from tokenizers import Tokenizer
    from transformers import Qwen3_5Config, Qwen3_5ForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    comp = manifest["components"]["planner"]
    cfg = Qwen3_5Config.from_dict(comp["config"])
    for c in (cfg, cfg.text_config, cfg.vision_config):
        c._attn_implementation = "eager"
    model = Qwen3_5ForConditionalGeneration(cfg).eval().float()
    sd = load_component(bundle, manifest, "planner")
    missing, unexpected = model.load_state_dict(sd, strict=False)
    assert not unexpected, unexpected
    assert set(missing) <= {"lm_head.weight"}, missing  # tied to embed_tokens; never decoded
    base = model.model

    pp = dict(comp["preprocessor"])
    proc = Qwen2VLImageProcessorPil(
        patch_size=pp["patch_size"], temporal_patch_size=pp["temporal_patch_size"], merge_size=pp["merge_size"],
        image_mean=pp["image_mean"], image_std=pp["image_std"], size=pp["size"], resample=pp["resample"],
        rescale_factor=pp["rescale_factor"], do_resize=pp["do_resize"], do_rescale=pp["do_rescale"],
        do_normalize=pp["do_normalize"], do_convert_rgb=pp["do_convert_rgb"])

    tok = Tokenizer.from_file(str(bundle / comp["tokenizer"]))
    wcfg = manifest["components"]["wam"]["config"]
    heads = SGWAMHeads(wcfg).eval()
    hsd = {k[len("sgwam."):]: v for k, v in load_component(bundle, manifest, "wam").items() if k.startswith("sgwam.")}
    heads.load_state_dict(hsd, strict=True)
    K = wcfg["planner"]["num_keyframes"]
    qblock = heads.query_embeddings()  # [3Q, hidden]
    queries = qblock.repeat(K, 1)      # K copies of [base | tg | spa]

    E_all, Q_all, px_all, ids_ref = [], [], [], None
    for img in images:
        px = proc(images=[img], return_tensors="pt")
        pv, grid = px["pixel_values"].float(), px["image_grid_thw"]
        side = img.shape[0]
        assert grid.tolist() == [[1, side // pp["patch_size"], img.shape[1] // pp["patch_size"]]], grid
        px_all.append(pv)
        n_pad = int(grid.prod()) // pp["merge_size"] ** 2
        text = ("<|im_start|>user\n<|vision_start|>" + "<|image_pad|>" * n_pad + "<|vision_end|>"
                + instruction + "<|im_end|>\n<|im_start|>assistant\n")
        ids = tok.encode(text, add_special_tokens=False).ids
        assert ids.count(cfg.image_token_id) == n_pad
        ids_ref = ids if ids_ref is None else ids_ref
        assert ids == ids_ref
        t_ids = torch.tensor([ids])
        mm = (t_ids == cfg.image_token_id).long()
        emb = base.get_input_embeddings()(t_ids)
        img_e = torch.cat(base.get_image_features(pv, grid, return_dict=True).pooler_output, 0)
        emb = emb.masked_scatter((t_ids == cfg.image_token_id)[..., None].expand_as(emb), img_e)
        pos, _ = base.get_rope_index(t_ids, mm_token_type_ids=mm, image_grid_thw=grid)  # [3, 1, L]
        base.rope_deltas = None
        nq = queries.shape[0]
        last = pos[:, :, -1:]
        assert bool((last == last[0]).all()), "the prompt must end in a text run"
        qpos = last + 1 + torch.arange(nq).view(1, 1, nq)
        pos = torch.cat([pos, qpos], -1)
        x = torch.cat([emb, queries[None]], 1)
        h = base.language_model(inputs_embeds=x, position_ids=pos, use_cache=False).last_hidden_state[0]
        L = len(ids)
        E_all.append(h[:L][t_ids[0] == cfg.image_token_id])
        Q_all.append(h[L:].reshape(K, -1, h.shape[-1]))
    E = torch.stack(E_all)   # [V, N_img, hidden]
    Qs = torch.stack(Q_all)  # [V, K, 3Q, hidden]
    f_tg, f_spa, z = heads(E, Qs)
    return {"input_ids": torch.tensor(ids_ref, dtype=torch.int64),
            "image_states": E, "query_states": Qs, "F_tg": f_tg, "F_spa": f_spa, "Z": z[0]}


@torch.no_grad()
def text_encoder(bundle, manifest, instruction):
    from tokenizers import Tokenizer
    from transformers import T5Config, T5EncoderModel

    comp = manifest["components"]["text_encoder"]
    cfg = T5Config.from_dict(comp["config"])
    max_length = comp["config"].get("max_length", 128)
    assert not comp["config"].get("mask_in_encoder", False)
    model = T5EncoderModel(cfg).eval().float()
    missing, unexpected = model.load_state_dict(load_component(bundle, manifest, "text_encoder"), strict=False)
    assert not unexpected and set(missing) <= {"encoder.embed_tokens.weight"}, (missing, unexpected)
    tok = Tokenizer.from_file(str(bundle / comp["tokenizer"]))
    ids = tok.encode(instruction).ids[:max_length]  # the post-processor appends </s>
    assert ids[-1] == cfg.eos_token_id
    mask = [1.0] * len(ids) + [0.0] * (max_length - len(ids))
    ids = ids + [cfg.pad_token_id] * (max_length - len(ids))
    t_ids = torch.tensor([ids])
    states = model(input_ids=t_ids).last_hidden_state  # no mask inside T5 (diffusers LTXPipeline)
    return {"t5_ids": t_ids[0], "text_mask": torch.tensor([mask]), "text_states": states}


@torch.no_grad()
def load_vae(bundle, manifest):
    from diffusers import AutoencoderKLLTXVideo

    cfg = {k: v for k, v in manifest["components"]["vae"]["config"].items() if not k.startswith("_")}
    vae = AutoencoderKLLTXVideo(**cfg).eval().float()
    vae.load_state_dict(load_component(bundle, manifest, "vae"), strict=True)
    return vae


@torch.no_grad()
def vae_encode(vae, images):
    from diffusers.video_processor import VideoProcessor
    from PIL import Image

    vp = VideoProcessor(vae_scale_factor=32)
    lat = []
    for img in images:
        x = vp.preprocess(Image.fromarray(img), height=img.shape[0], width=img.shape[1]).float()  # [1, 3, H, W]
        manual = torch.from_numpy(img.astype(np.float32) / 127.5 - 1.0).permute(2, 0, 1)[None]
        assert float((x - manual).abs().max()) <= 1e-6, "VideoProcessor resampled or normalized differently"
        post = vae.encode(x.unsqueeze(2)).latent_dist
        z = post.mode()  # [1, C, 1, h, w]
        mean = vae.latents_mean.view(1, -1, 1, 1, 1)
        std = vae.latents_std.view(1, -1, 1, 1, 1)
        z = (z - mean) * vae.config.scaling_factor / std
        lat.append(z)
    z = torch.cat(lat)  # [V, C, 1, h, w]
    V, C, F, h, w = z.shape
    packed = z.permute(0, 2, 3, 4, 1).reshape(V, F * h * w, C)
    return {"vae_latents": packed}, (F, h, w)


class ZeroInjectedNoise:
    """Within the block, the spatial noise that the 0.9.1 decoder's `inject_noise` resnets draw with
    the global `torch.randn` is zero (the engine's policy decodes without it: DecodeOptions'
    inject_noise is off; the injection path itself is covered by the VAE golden). Counts the draws."""

    def __init__(self, vae):
        import diffusers.models.autoencoders.autoencoder_kl_ltx as ltx_mod
        self.mod = ltx_mod
        self.expected = 2 * sum(1 for m in vae.decoder.modules()
                                if isinstance(m, ltx_mod.LTXVideoResnetBlock3d) and m.per_channel_scale1 is not None)
        self.count = 0

    def __enter__(self):
        self.orig = torch.randn

        def randn(*args, **kw):
            if kw.get("generator") is not None:  # the pipeline's own seeded draw (decode noise mix)
                return self.orig(*args, **kw)
            self.count += 1
            return torch.zeros_like(self.orig(*args, **kw))

        torch.randn = randn
        return self

    def __exit__(self, *exc):
        torch.randn = self.orig


def apply_overrides(manifest, overrides):
    for dotted, value in overrides.items():
        d = manifest
        keys = dotted.split(".")
        for k in keys[:-1]:
            d = d[k]
        assert keys[-1] in d, dotted
        d[keys[-1]] = value


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, help="a bundle written by `weights_tool init --preset tiny --seed S`")
    ap.add_argument("--mode", choices=["fast", "joint"], default="fast")
    ap.add_argument("--out", default=None, help="default kernels_tests/golden/e2e/tiny (fast), .../tiny_joint (joint)")
    ap.add_argument("--image-seed", type=int, default=11)
    ap.add_argument("--noise-seed", type=int, default=12)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--scales", default="1,2.5", help="CFG guidance scales, comma separated")
    ap.add_argument("--decode-scales", default="2.5", help="joint: the scales whose video is decoded and stored")
    args = ap.parse_args()
    torch.set_num_threads(1)
    joint = args.mode == "joint"
    out = Path(args.out or ("kernels_tests/golden/e2e/tiny_joint" if joint else "kernels_tests/golden/e2e/tiny"))
    bundle = Path(args.bundle)
    manifest = json.loads((bundle / "sgwam.json").read_text())
    preset = manifest.get("preset")
    src = manifest["components"]["wam"].get("source", "")
    assert src.startswith("random init, seed "), f"not a random-init bundle: {src!r}"
    seed = int(src.split()[-1])
    side = JOINT_IMAGE_SIDE if joint else IMAGE_SIDE
    # Joint mode decodes 9 frames per view: 64x64 frames keep the golden small. The Qwen processor's
    # min_pixels is lowered to 64*64 so that smart_resize stays the identity (no resampling anywhere);
    # the test writes the same override into the bundle's manifest.
    overrides = {"components.planner.preprocessor.size.shortest_edge": side * side} if joint else {}
    apply_overrides(manifest, overrides)
    wcfg = manifest["components"]["wam"]["config"]
    ae = wcfg["action_expert"]
    H, A, S = ae["action_horizon"], ae["action_dim"], ae["state_dim"]
    cams = manifest["cameras"]

    images = make_images(args.image_seed, cams, side)
    rng = np.random.default_rng(args.noise_seed)
    state = rng.normal(0, 0.7, S).astype(np.float32)
    noise = rng.standard_normal((H, A)).astype(np.float32)
    scales = [float(s) for s in args.scales.split(",")]

    gold = {}
    gold.update(planner_and_heads(bundle, manifest, images, INSTRUCTION))
    gold.update(text_encoder(bundle, manifest, INSTRUCTION))
    vae = load_vae(bundle, manifest)
    vae_out, (F, h, w) = vae_encode(vae, images)
    gold.update(vae_out)

    model = SGWAM(wcfg).eval()
    model.load_flat_state_dict(load_component(bundle, manifest, "wam"))
    state_n = normalize_state(state, NORMALIZATION["state"])
    shift = manifest["components"]["wam"]["config"]["sampler"]["action_shift"]
    extra = {}
    if not joint:
        for i, w_ in enumerate(scales):
            o = sample_actions_fast(model, gold["vae_latents"], gold["text_states"], gold["text_mask"], gold["Z"][None],
                                    torch.from_numpy(state_n)[None], torch.from_numpy(noise)[None], F, h, w,
                                    args.steps, shift, w_)
            gold[f"actions_normalized.{i}"] = o["actions"][0]
            gold[f"actions.{i}"] = torch.from_numpy(unnormalize_actions(o["actions"][0].numpy(), NORMALIZATION["action"]))
            gold[f"trajectory.{i}"] = o["trajectory"][:, 0]
        gold["sigmas"] = shifted_schedule(args.steps, shift)
    else:
        V, C = len(cams), vae.config.latent_channels
        Fj = (JOINT_FRAMES - 1) // vae.temporal_compression_ratio + 1
        assert F == 1 and Fj == 2, (F, Fj)
        video_noise = rng.standard_normal((V, C, Fj, h, w)).astype(np.float32)
        gold["video_noise"] = torch.from_numpy(video_noise)
        scheduler_cfg = manifest["components"]["wam"]["scheduler"]
        decode_scales = [float(s) for s in args.decode_scales.split(",")]
        assert set(decode_scales) <= set(scales), (decode_scales, scales)
        for i, w_ in enumerate(scales):
            o = sample_joint(model, scheduler_cfg, gold["vae_latents"], gold["text_states"], gold["text_mask"],
                             gold["Z"][None], torch.from_numpy(state_n)[None], torch.from_numpy(video_noise),
                             torch.from_numpy(noise)[None], Fj, h, w, args.steps, shift, w_)
            n0 = h * w
            assert torch.equal(o["video_latents"][:, :n0], gold["vae_latents"]), "the conditioning frame moved"
            gold[f"actions_normalized.{i}"] = o["actions"][0]
            gold[f"actions.{i}"] = torch.from_numpy(unnormalize_actions(o["actions"][0].numpy(), NORMALIZATION["action"]))
            gold[f"action_trajectory.{i}"] = o["action_trajectory"][:, 0]
            gold[f"video_latents.{i}"] = o["video_latents"]
            gold[f"video_trajectory.{i}"] = o["video_trajectory"]
            gold["action_sigmas"] = o["action_sigmas"]
            gold["video_sigmas"] = o["video_sigmas"]
            if w_ in decode_scales:
                with ZeroInjectedNoise(vae) as zn:
                    video = decode_video(vae, o["video_latents"], Fj, h, w, decode_timestep=0.0,
                                         generator=torch.Generator().manual_seed(0))
                assert zn.count == zn.expected > 0, (zn.count, zn.expected)
                assert video.shape == (V, 3, JOINT_FRAMES, side, side), video.shape
                gold[f"decoded.{i}"] = video
        extra = {
            "mode": "joint",
            "manifest_overrides": overrides,
            "frames": JOINT_FRAMES,
            "joint_latent_grid": [Fj, h, w],
            "decode": {"scales": decode_scales, "decode_timestep": 0.0, "decode_noise_scale": 0.0,
                       "injected_noise": "zeroed"},
        }
    for v, img in enumerate(images):
        gold[f"image.{v}"] = torch.from_numpy(img)
    gold["state"] = torch.from_numpy(state)
    gold["state_normalized"] = torch.from_numpy(state_n)
    gold["noise"] = torch.from_numpy(noise)

    weights = {rel: {"crc32": crc32_file(bundle / rel), "bytes": (bundle / rel).stat().st_size}
               for c in sorted(manifest["components"]) for rel in manifest["components"][c]["weights"]}
    import diffusers
    import tokenizers
    import transformers
    meta = {
        "generator": "weights_tool/python/gen_e2e_golden.py" + (" --mode joint" if joint else ""),
        "bundle": {"preset": preset, "seed": seed, "dtype": "bf16", "weights": weights},
        "cameras": cams,
        "instruction": INSTRUCTION,
        "image_size": [side, side],
        "image_seed": args.image_seed,
        "noise_seed": args.noise_seed,
        "num_steps": args.steps,
        "action_shift": shift,
        "guidance_scales": scales,
        "normalization": NORMALIZATION,
        "latent_grid": [F, h, w],
        **extra,
        "versions": {"torch": torch.__version__, "transformers": transformers.__version__,
                     "diffusers": diffusers.__version__, "tokenizers": tokenizers.__version__},
        "tensors": {k: list(v.shape) for k, v in sorted(gold.items())},
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "golden.json").write_text(json.dumps(meta, indent=2) + "\n")
    keep_dtype = (torch.uint8, torch.int64)
    g = {k: (v if v.dtype in keep_dtype else v.float()).contiguous() for k, v in sorted(gold.items())}
    save_file(g, str(out / "golden.safetensors"), metadata={"format": "pt"})
    sizes = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    print(f"wrote {out}: {sizes}")
    for i, w_ in enumerate(scales):
        print(f"  w={w_}: actions[0] = {g[f'actions.{i}'][0].tolist()}")
    d = (g["actions.0"] - g[f"actions.{len(scales) - 1}"]).abs().max()
    print(f"  max |actions(w={scales[0]}) - actions(w={scales[-1]})| = {float(d):.3e}")
    if joint:
        d = (g["video_latents.0"] - g[f"video_latents.{len(scales) - 1}"]).abs().max()
        print(f"  max |video_latents(w={scales[0]}) - video_latents(w={scales[-1]})| = {float(d):.3e}")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""sgwam side by side with the PyTorch reference, per stage.

    /work/venv/bin/python benches/torch_compare.py                      # tiny and small, fast mode
    /work/venv/bin/python benches/torch_compare.py --presets tiny --mode joint --iters 3
    flock /work/bigmem.lock /work/venv/bin/python benches/torch_compare.py --presets none \
        --full-planner --planner-bundle /work/bundles/sgwam-2b         # full-size Qwen3.5-2B forward

For each preset it runs `sgwam bench --json` on the wgpu and on the cpu backend, then one control
step in PyTorch on the SAME bundle (the path the wgpu report names: the bundle `sgwam bench
--preset` caches under ~/.cache/sgwam/, or --bundle), the SAME observation (the built-in test frame
per view, re-made here pixel for pixel from src/policy/builtin.rs; zero state; the instruction
"put the red block in the bowl", as src/policy/bench.rs test_observation) and the SAME noise
(seed 0: src/sampler.rs Noise::stream ported bit for bit), and prints per stage and total
sgwam-wgpu / torch and sgwam-cpu / torch (wall-time ratios of medians: < 1 means sgwam is faster).

Unless --no-check, the torch actions are compared with `sgwam run --backend cpu` on the same
bundle, observation and seed, and the script exits 1 above --check-tol (max |diff| / max |ref|):
that is what says the two sides ran the same computation, not just similar shapes.

The PyTorch reference is the repo's weights_tool/python/sgwam_ref on the upstream modules, as in
weights_tool/python/gen_e2e_golden.py: transformers Qwen3_5ForConditionalGeneration (vision tower,
hybrid decoder; eager attention) + sgwam_ref SGWAMHeads, transformers T5EncoderModel, diffusers
AutoencoderKLLTXVideo, sgwam_ref SGWAM (diffusers LTXVideoTransformer3DModel + guidance branch +
action expert), eager, float32 (weights widened from the bundle's bf16), no autograd,
torch.set_num_threads(os.cpu_count()) unless --threads. Stages, as sgwam's Policy::infer times them:
  planner  image preprocessing (transformers Qwen2VLImageProcessorPil from the bundle's preprocessor
           config) + prompt tokenization + vision tower + language model over all views in one batch
           (prompt + K x [base|tg|spa] query tokens) + SG-WAM heads -> Z
  text     T5 encoder, cached per instruction string like sgwam's TextEncoderCache: after the
           warm-up call both sides serve it from the cache. The uncached T5 forward is timed too
           and printed as `t5 forward (uncached)`; sgwam bench has no such number (its warm-up
           call mixes it with pipeline compilation)
  vae      frames resized to the bundle's vae_frame and mapped to [-1, 1] by diffusers' VideoProcessor
           (as src/policy/camera.rs) + VAE encode of all views in one batch (posterior mean, normalized, packed)
  video    fast mode: the video stream at t = 0 (guided; and unguided when cfg != 1), per-layer K/V
  actions  fast mode: N Euler steps of the action expert on the cached K/V (CFG combine)
  joint    joint mode: N steps of the full joint forward (future video latents + actions; the
           unguided pass when cfg != 1), LTX schedule from the bundle's scheduler config
Each side: one warm-up call, then --iters timed calls; the median per stage, and the median of the
per-call sums as total (sgwam bench's definition).

--full-planner times the full-size Qwen3.5-2B planner forward (vision tower + language model, no
heads) on one image of --planner-image-side (256) and a sequence of --planner-tokens (90) tokens in
all (chat template, 64 image pads for 256 x 256, random text ids to fill), with the config (and, when
present, the random-init bf16 weights) of --planner-bundle (a `weights_tool init --preset sgwam-2b`
bundle); without weights, random init rounded to bf16. Compute in --planner-dtype (f32, or bf16).
About 9 GB of RAM in f32: run it under `flock /work/bigmem.lock`.
--full-vae (slow) times the full-size LTX-Video 0.9.1 VAE encode (diffusers AutoencoderKLLTXVideo,
the published 0.9.1 layout, random weights) of 9 frames of 256 x 256 (about 4.6 GB peak: flock too).
sgwam has no command that times those two exact shapes: see docs/torch_compare.md.

Needs torch 2.15.0, transformers 5.27.1, diffusers 0.43.0 (weights_tool/python/requirements.txt),
in a venv outside the repo; it installs nothing and writes nothing into the repo (--json FILE
writes where it is told).
"""

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "weights_tool" / "python"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

INSTRUCTION = "put the red block in the bowl"  # src/policy/bench.rs test_observation
SEED = 0  # src/policy/bench.rs infer_options: seed Some(0)
JOINT_FRAMES = 9  # src/policy/mod.rs
M64 = (1 << 64) - 1


# --------------------------------------------------------------------------- the observation
def test_image(view):
    """src/policy/builtin.rs test_image: a 96x128 table-top gradient with two coloured blocks."""
    h, w = 96, 128
    y = np.arange(h)[:, None].repeat(w, 1)
    x = np.arange(w)[None, :].repeat(h, 0)
    img = np.stack([90 + (y * 80 // h), 70 + (x * 60 // w), np.full((h, w), 50)], -1)
    red = (y >= 20) & (y < 44) & (x >= 30 + 10 * view) & (x < 54 + 10 * view)
    img[red] = (200, 30, 30)
    blue = (y >= 60) & (y < 84) & (x >= 80) & (x < 110)
    img[blue] = (30, 60, 190)
    return img.astype(np.uint8)


# --------------------------------------------------------------------------- the noise
class Rng:
    """src/tensor.rs Rng (splitmix64)."""

    def __init__(self, seed):
        self.s = (seed ^ 0x9E3779B97F4A7C15) & M64

    def next_u64(self):
        self.s = (self.s + 0x9E3779B97F4A7C15) & M64
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
        return z ^ (z >> 31)


LN2_HI = float.fromhex("0x1.62e42fee00000p-1")
LN2_LO = float.fromhex("0x1.a39ef35793c76p-33")


def portable_ln(x):
    """src/sampler.rs portable_ln (IEEE +, -, *, / only), for finite x > 0."""
    import struct
    bits = struct.unpack("<Q", struct.pack("<d", x))[0]
    e = (bits >> 52) & 0x7FF
    if e == 0:
        y = x * float.fromhex("0x1p54")
        bits = struct.unpack("<Q", struct.pack("<d", y))[0]
        e = ((bits >> 52) & 0x7FF) - 54
    e -= 1023
    m = struct.unpack("<d", struct.pack("<Q", (bits & 0x000FFFFFFFFFFFFF) | 0x3FF0000000000000))[0]
    if m > math.sqrt(2.0):
        m *= 0.5
        e += 1
    t = (m - 1.0) / (m + 1.0)
    t2 = t * t
    s, k = 0.0, 27.0
    while k >= 3.0:
        s = (s + 1.0 / k) * t2
        k -= 2.0
    ln_m = 2.0 * t + 2.0 * t * s
    ef = float(e)
    return ef * LN2_HI + (ln_m + ef * LN2_LO)


def sgwam_noise(seed, stream, n):
    """src/sampler.rs Noise::stream(seed, stream).normal_vec(n): Marsaglia polar, f64 -> f32."""
    mix = Rng((stream * 0xD1B54A32D192ED03) & M64 ^ 0x5851F42D4C957F2D)
    rng = Rng(seed ^ mix.next_u64())
    out, spare = [], None
    scale = 1.0 / float(1 << 52)
    while len(out) < n:
        if spare is not None:
            out.append(spare)
            spare = None
            continue
        while True:
            u = float(rng.next_u64() >> 11) * scale - 1.0
            v = float(rng.next_u64() >> 11) * scale - 1.0
            s = u * u + v * v
            if 0.0 < s < 1.0:
                f = math.sqrt(-2.0 * portable_ln(s) / s)
                spare = v * f
                out.append(u * f)
                break
    return np.asarray(out, np.float64).astype(np.float32)


# --------------------------------------------------------------------------- the reference
def load_component(bundle, manifest, name, widen=True):
    """The component's tensors, widened to f32 (or as stored: load_state_dict converts on copy)."""
    from safetensors import safe_open
    sd = {}
    for rel in manifest["components"][name]["weights"]:
        with safe_open(str(bundle / rel), framework="pt") as f:
            for k in f.keys():
                sd[k] = f.get_tensor(k).float() if widen else f.get_tensor(k)
    return sd


def normalize(x, st, inverse=False):
    x = np.asarray(x, np.float64)
    eps = st.get("eps", 0.0)
    if st["mode"] == "mean_std":
        mean, std = np.asarray(st["mean"]), np.asarray(st["std"]) + eps
        return (x * std + mean if inverse else (x - mean) / std).astype(np.float32)
    q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
    r = q99 - q01 + eps
    return ((x + 1) / 2 * r + q01 if inverse else 2 * (x - q01) / r - 1).astype(np.float32)


def make_processor(pp):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
    return Qwen2VLImageProcessorPil(
        patch_size=pp["patch_size"], temporal_patch_size=pp["temporal_patch_size"], merge_size=pp["merge_size"],
        image_mean=pp["image_mean"], image_std=pp["image_std"], size=pp["size"], resample=pp["resample"],
        rescale_factor=pp["rescale_factor"], do_resize=pp["do_resize"], do_rescale=pp["do_rescale"],
        do_normalize=pp["do_normalize"], do_convert_rgb=pp["do_convert_rgb"])


def qwen_model(cfg_dict):
    from transformers import Qwen3_5Config, Qwen3_5ForConditionalGeneration
    cfg = Qwen3_5Config.from_dict(cfg_dict)
    for c in (cfg, cfg.text_config, cfg.vision_config):
        c._attn_implementation = "eager"
    return cfg, Qwen3_5ForConditionalGeneration(cfg).eval()


class TorchPolicy:
    """One control step of a bundle in the upstream PyTorch modules, stage by stage."""

    def __init__(self, bundle):
        from tokenizers import Tokenizer
        from transformers import T5Config, T5EncoderModel
        from diffusers import AutoencoderKLLTXVideo
        from diffusers.video_processor import VideoProcessor
        from sgwam_ref.fusion import SGWAMHeads
        from sgwam_ref.wam import SGWAM

        self.bundle = Path(bundle)
        m = self.manifest = json.loads((self.bundle / "sgwam.json").read_text())
        comps = m["components"]
        # planner
        pc = comps["planner"]
        self.qcfg, self.qwen = qwen_model(pc["config"])
        self.qwen.float()
        missing, unexpected = self.qwen.load_state_dict(load_component(self.bundle, m, "planner"), strict=False)
        assert not unexpected and set(missing) <= {"lm_head.weight"}, (missing, unexpected)
        self.pp = pc["preprocessor"]
        self.proc = make_processor(self.pp)
        self.qtok = Tokenizer.from_file(str(self.bundle / pc["tokenizer"]))
        # heads + WAM
        self.wcfg = comps["wam"]["config"]
        wsd = load_component(self.bundle, m, "wam")
        self.heads = SGWAMHeads(self.wcfg).eval()
        self.heads.load_state_dict({k[len("sgwam."):]: v for k, v in wsd.items() if k.startswith("sgwam.")}, strict=True)
        self.K = self.wcfg["planner"]["num_keyframes"]
        self.wam = SGWAM(self.wcfg).eval()
        self.wam.load_flat_state_dict(wsd)
        del wsd
        # text
        tc = comps["text_encoder"]
        self.t5cfg = T5Config.from_dict(tc["config"])
        self.t5_max = tc["config"].get("max_length", 128)
        assert not tc["config"].get("mask_in_encoder", False), "this script follows diffusers' LTXPipeline: no mask in T5"
        self.t5 = T5EncoderModel(self.t5cfg).eval().float()
        missing, unexpected = self.t5.load_state_dict(load_component(self.bundle, m, "text_encoder"), strict=False)
        assert not unexpected and set(missing) <= {"encoder.embed_tokens.weight"}, (missing, unexpected)
        self.t5tok = Tokenizer.from_file(str(self.bundle / tc["tokenizer"]))
        self.t5_cache = {}
        # vae
        vcfg = {k: v for k, v in comps["vae"]["config"].items() if not k.startswith("_")}
        self.vae = AutoencoderKLLTXVideo(**vcfg).eval().float()
        self.vae.load_state_dict(load_component(self.bundle, m, "vae"), strict=True)
        # As src/policy/camera.rs: frames go through diffusers' VideoProcessor.preprocess to the
        # bundle's vae_frame (Pillow's resize by its resample and resize_mode, then [-1, 1]).
        self.vae_frame = m["vae_frame"]
        self.vae_proc = VideoProcessor(vae_scale_factor=32, resample=self.vae_frame["resample"])
        self.sched = comps["wam"].get("scheduler")
        self.sampler = self.wcfg["sampler"]
        self.norm = m["normalization"]
        self.cameras = m["cameras"]

    # -- stages ---------------------------------------------------------------------------
    def planner(self, images, instruction):
        cfg, base = self.qcfg, self.qwen.model
        pvs, grids = [], []
        for img in images:
            px = self.proc(images=[img], return_tensors="pt")
            pvs.append(px["pixel_values"].float())
            grids.append(px["image_grid_thw"])
        pv, grid = torch.cat(pvs), torch.cat(grids)
        n_pad = int(grid[0].prod()) // self.pp["merge_size"] ** 2
        text = ("<|im_start|>user\n<|vision_start|>" + "<|image_pad|>" * n_pad + "<|vision_end|>"
                + instruction + "<|im_end|>\n<|im_start|>assistant\n")
        ids = self.qtok.encode(text, add_special_tokens=False).ids
        assert ids.count(cfg.image_token_id) == n_pad
        V, L = len(images), len(ids)
        t_ids = torch.tensor([ids] * V)
        is_img = t_ids == cfg.image_token_id
        emb = base.get_input_embeddings()(t_ids)
        img_e = torch.cat(base.get_image_features(pv, grid, return_dict=True).pooler_output, 0)
        emb = emb.masked_scatter(is_img[..., None].expand_as(emb), img_e)
        pos, _ = base.get_rope_index(t_ids, mm_token_type_ids=is_img.long(), image_grid_thw=grid)  # [3, V, L]
        base.rope_deltas = None
        queries = self.heads.query_embeddings().repeat(self.K, 1)  # K x [base | tg | spa]
        nq = queries.shape[0]
        qpos = pos[:, :, -1:] + 1 + torch.arange(nq).view(1, 1, nq)
        x = torch.cat([emb, queries[None].expand(V, -1, -1)], 1)
        h = base.language_model(inputs_embeds=x, position_ids=torch.cat([pos, qpos], -1), use_cache=False).last_hidden_state
        E = h[:, :L][is_img].reshape(V, n_pad, -1)
        Qs = h[:, L:].reshape(V, self.K, -1, h.shape[-1])
        _, _, z = self.heads(E, Qs)
        return z  # [1, V*K*P, D]

    def t5_forward(self, instruction):
        ids = self.t5tok.encode(instruction).ids[: self.t5_max]  # the post-processor appends </s>
        mask = [1.0] * len(ids) + [0.0] * (self.t5_max - len(ids))
        ids = ids + [self.t5cfg.pad_token_id] * (self.t5_max - len(ids))
        return self.t5(input_ids=torch.tensor([ids])).last_hidden_state, torch.tensor([mask])

    def text(self, instruction):
        if instruction not in self.t5_cache:
            self.t5_cache[instruction] = self.t5_forward(instruction)
        return self.t5_cache[instruction]

    def vae_encode(self, images):
        from PIL import Image
        vf = self.vae_frame
        x = torch.cat([self.vae_proc.preprocess(Image.fromarray(im), height=vf["height"], width=vf["width"],
                                                resize_mode=vf["resize_mode"]) for im in images])[:, :, None]
        z = self.vae.encode(x).latent_dist.mode()  # [V, C, 1, h, w]
        z = (z - self.vae.latents_mean.view(1, -1, 1, 1, 1)) * self.vae.config.scaling_factor / self.vae.latents_std.view(1, -1, 1, 1, 1)
        V, C, F, hh, ww = z.shape
        return z.permute(0, 2, 3, 4, 1).reshape(V, F * hh * ww, C), (F, hh, ww)

    def settings(self, steps, cfg):
        return (steps or self.sampler["num_steps"], self.sampler["guidance_scale"] if cfg is None else cfg)

    def fast(self, cond, grid, text, mask, z, state, steps, w, timings):
        from sgwam_ref.sampler import shifted_schedule
        F, h, ww = grid
        ae = self.wcfg["action_expert"]
        t = time.perf_counter()
        t0 = torch.zeros(cond.shape[:2])
        cache_c = self.wam.video_kv_cache(cond, t0, text, mask, z, F, h, ww)
        cache_u = self.wam.video_kv_cache(cond, t0, text, mask, None, F, h, ww) if w != 1.0 else None
        timings["video"] = ms(t)
        t = time.perf_counter()
        taus = shifted_schedule(steps, self.sampler["action_shift"])
        a = torch.from_numpy(sgwam_noise(SEED, 0, ae["action_horizon"] * ae["action_dim"])).view(1, ae["action_horizon"], ae["action_dim"])
        for i in range(steps):
            tt = (taus[i] * 1000.0).reshape(1)
            v = self.wam.action_velocity(cache_c, state, a, tt)
            if cache_u is not None:
                vu = self.wam.action_velocity(cache_u, state, a, tt)
                v = vu + w * (v - vu)
            a = a + (taus[i + 1] - taus[i]) * v
        timings["actions"] = ms(t)
        return a[0]

    def joint(self, cond, grid, text, mask, z, state, steps, w, timings):
        from ltx_schedule import ltx_sigmas
        from sgwam_ref.sampler import shifted_schedule
        t = time.perf_counter()
        _, h, ww = grid
        V, n0, C = cond.shape
        fl = 1 + (JOINT_FRAMES - 1) // self.vae.temporal_compression_ratio  # latent frames (cond + future)
        nf = (fl - 1) * h * ww
        ae = self.wcfg["action_expert"]
        vs = torch.from_numpy(ltx_sigmas(self.sched, steps, fl * h * ww)[0])
        taus = shifted_schedule(steps, self.sampler["action_shift"])
        a = torch.from_numpy(sgwam_noise(SEED, 0, ae["action_horizon"] * ae["action_dim"])).view(1, ae["action_horizon"], ae["action_dim"])
        xv = torch.from_numpy(sgwam_noise(SEED, 1, V * nf * C)).view(V, nf, C)
        for i in range(steps):
            lat = torch.cat([cond, xv], 1)
            ts = torch.cat([torch.zeros(V, n0), torch.full((V, nf), float(vs[i]) * 1000.0)], 1)
            ta = (taus[i] * 1000.0).reshape(1)
            o = self.wam(lat, ts, text, mask, z, state, a, ta, fl, h, ww)
            vv, va = o["sample"][:, n0:], o["action_velocity"]
            if w != 1.0:
                u = self.wam(lat, ts, text, mask, None, state, a, ta, fl, h, ww)
                vv = u["sample"][:, n0:] + w * (vv - u["sample"][:, n0:])
                va = u["action_velocity"] + w * (va - u["action_velocity"])
            xv = xv + (vs[i + 1] - vs[i]) * vv
            a = a + (taus[i + 1] - taus[i]) * va
        timings["joint"] = ms(t)
        return a[0]

    @torch.no_grad()
    def infer(self, images, state, instruction, mode, steps, w):
        timings = {}
        t = time.perf_counter()
        z = self.planner(images, instruction)
        timings["planner"] = ms(t)
        t = time.perf_counter()
        text, mask = self.text(instruction)
        timings["text"] = ms(t)
        t = time.perf_counter()
        cond, grid = self.vae_encode(images)
        timings["vae"] = ms(t)
        s = torch.from_numpy(normalize(state, self.norm["state"]))[None]
        run = self.fast if mode == "fast" else self.joint
        a = run(cond, grid, text, mask, z, s, steps, w, timings)
        return normalize(a.numpy(), self.norm["action"], inverse=True), timings


def ms(t):
    return (time.perf_counter() - t) * 1e3


# --------------------------------------------------------------------------- the sgwam side
def sgwam_bench(exe, backend, preset, bundle, args):
    cmd = [exe, "bench", "--backend", backend, "--iters", str(args.iters), "--json", "--mode", args.mode]
    cmd += ["--bundle", bundle] if bundle else ["--preset", preset]
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    if args.cfg is not None:
        cmd += ["--cfg", str(args.cfg)]
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, timeout=args.timeout)
    if p.returncode != 0:
        raise SystemExit(f"sgwam bench failed (exit {p.returncode}): {' '.join(cmd)}")
    return json.loads(p.stdout)


def sgwam_actions(exe, bundle, args, steps, w):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "chunk.json"
        cmd = [exe, "run", "--bundle", bundle, "--backend", "cpu", "--seed", str(SEED), "--mode", args.mode,
               "--steps", str(steps), "--cfg", str(w), "--out", str(out)]
        print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
        p = subprocess.run(cmd, stdout=subprocess.DEVNULL, timeout=args.timeout)
        if p.returncode != 0:
            raise SystemExit(f"sgwam run failed (exit {p.returncode})")
        return np.asarray(json.loads(out.read_text())["actions"], np.float32)


# --------------------------------------------------------------------------- full-size parts
def full_planner(args):
    """Qwen3.5-2B forward (vision + language model), one image, --planner-tokens in all."""
    b = Path(args.planner_bundle)
    man = b / "sgwam.json"
    if not man.is_file():
        raise SystemExit(f"--full-planner: {man} not found (make it: weights_tool init --preset sgwam-2b --out {b})")
    m = json.loads(man.read_text())
    pc = m["components"]["planner"]
    cfg, model = qwen_model(pc["config"])
    have = all((b / rel).is_file() for rel in pc["weights"])
    t = time.perf_counter()
    if have and not args.planner_random:
        missing, unexpected = model.load_state_dict(load_component(b, m, "planner", widen=False), strict=False)
        assert not unexpected and set(missing) <= {"lm_head.weight"}, (missing, unexpected)
        src = f"the bundle's random-init bf16 weights ({pc['weights'][0]} ...)"
    else:
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(p.to(torch.bfloat16).float())
        src = "transformers' random init, rounded to bf16"
    dt = torch.float32 if args.planner_dtype == "f32" else torch.bfloat16
    model = model.to(dt)
    load_s = time.perf_counter() - t
    base = model.model
    pp = pc["preprocessor"]
    side = args.planner_image_side
    img = np.random.default_rng(0).integers(0, 256, (side, side, 3), dtype=np.uint8)
    px = make_processor(pp)(images=[img], return_tensors="pt")
    pv, grid = px["pixel_values"].to(dt), px["image_grid_thw"]
    n_pad = int(grid.prod()) // pp["merge_size"] ** 2
    tc = cfg.text_config
    from tokenizers import Tokenizer
    tok = Tokenizer.from_file(str(b / pc["tokenizer"]))
    head = tok.encode("<|im_start|>user\n<|vision_start|>" + "<|image_pad|>" * n_pad + "<|vision_end|>",
                      add_special_tokens=False).ids
    tail = tok.encode("<|im_end|>\n<|im_start|>assistant\n", add_special_tokens=False).ids
    assert head.count(cfg.image_token_id) == n_pad
    n_text = args.planner_tokens - len(head) - len(tail)
    if n_text < 0:
        raise SystemExit(f"--planner-tokens {args.planner_tokens} is shorter than the template with {n_pad} image pads")
    # The instruction: random ordinary token ids (below every special token).
    specials = min(cfg.image_token_id, cfg.vision_start_token_id, tc.vocab_size)
    ids = head + np.random.default_rng(1).integers(0, specials - 64, n_text).tolist() + tail
    t_ids = torch.tensor([ids])
    is_img = t_ids == cfg.image_token_id

    @torch.no_grad()
    def fwd():
        emb = base.get_input_embeddings()(t_ids)
        img_e = torch.cat(base.get_image_features(pv, grid, return_dict=True).pooler_output, 0)
        emb = emb.masked_scatter(is_img[..., None].expand_as(emb), img_e.to(emb.dtype))
        pos, _ = base.get_rope_index(t_ids, mm_token_type_ids=is_img.long(), image_grid_thw=grid)
        base.rope_deltas = None
        h = base.language_model(inputs_embeds=emb, position_ids=pos, use_cache=False).last_hidden_state
        assert torch.isfinite(h).all()
        return h

    fwd()
    times = []
    for _ in range(args.planner_iters):
        t = time.perf_counter()
        fwd()
        times.append(ms(t))
    n_params = sum(p.numel() for p in model.parameters())
    return {"what": f"Qwen3.5 planner forward (vision + LM), {len(ids)} tokens, one {side}x{side} image "
                    f"({n_pad} image tokens), {args.planner_dtype}", "weights": src,
            "params": n_params, "load_s": load_s, "times_ms": times, "median_ms": statistics.median(times),
            "layers": tc.num_hidden_layers, "hidden": tc.hidden_size}


# LTX-Video 0.9.1 vae/config.json (diffusers layout, as the published checkpoint ships it).
LTX_091_VAE = dict(
    in_channels=3, out_channels=3, latent_channels=128, block_out_channels=(128, 256, 512, 512),
    down_block_types=("LTXVideoDownBlock3D",) * 4, decoder_block_out_channels=(256, 512, 1024),
    layers_per_block=(4, 3, 3, 3, 4), decoder_layers_per_block=(5, 6, 7, 8),
    spatio_temporal_scaling=(True, True, True, False), decoder_spatio_temporal_scaling=(True, True, True),
    decoder_inject_noise=(True, True, True, False), downsample_type=("conv",) * 4, upsample_residual=(True, True, True),
    upsample_factor=(2, 2, 2), timestep_conditioning=True, patch_size=4, patch_size_t=1, resnet_norm_eps=1e-6,
    scaling_factor=1.0, encoder_causal=True, decoder_causal=False)


def full_vae(args):
    from diffusers import AutoencoderKLLTXVideo
    t = time.perf_counter()
    vae = AutoencoderKLLTXVideo(**LTX_091_VAE).eval().float()
    load_s = time.perf_counter() - t
    x = torch.rand(1, 3, 9, 256, 256) * 2 - 1

    @torch.no_grad()
    def enc():
        z = vae.encode(x).latent_dist.mode()
        assert z.shape == (1, 128, 2, 8, 8), z.shape
        return z

    enc()
    times = []
    for _ in range(args.vae_iters):
        t = time.perf_counter()
        enc()
        times.append(ms(t))
    return {"what": "LTX-Video 0.9.1 VAE encode, 9 frames of 256x256 -> [128, 2, 8, 8], f32",
            "weights": "diffusers' random init", "params": sum(p.numel() for p in vae.encoder.parameters()),
            "load_s": load_s, "times_ms": times, "median_ms": statistics.median(times)}


# --------------------------------------------------------------------------- main
ORDER = ["planner", "text", "vae", "video", "actions", "joint", "total"]


def medians(samples):
    out = {k: statistics.median(v) for k, v in samples.items()}
    out["total"] = statistics.median([sum(c.values()) for c in zip_calls(samples)])
    return out


def zip_calls(samples):
    n = len(next(iter(samples.values())))
    return [{k: v[i] for k, v in samples.items()} for i in range(n)]


def compare_preset(preset, exe, args):
    reports = {}
    bundle = args.bundle
    for be in args.backends:
        reports[be] = sgwam_bench(exe, be, preset, bundle, args)
        bundle = bundle or reports[be]["bundle"]
    if not reports:
        raise SystemExit("--backends is empty")
    print(f"[{preset}] bundle {bundle}; torch {torch.__version__}, {torch.get_num_threads()} threads", file=sys.stderr, flush=True)
    t = time.perf_counter()
    pol = TorchPolicy(bundle)
    load_ms = ms(t)
    images = [test_image(i) for i in range(len(pol.cameras))]
    state = np.zeros(pol.wcfg["action_expert"]["state_dim"], np.float32)
    steps, w = pol.settings(args.steps, args.cfg)
    for r in reports.values():
        assert (r["steps"], float(r["cfg"]), r["mode"]) == (steps, float(w), args.mode), (r["steps"], r["cfg"], r["mode"])
    t = time.perf_counter()
    actions, _ = pol.infer(images, state, INSTRUCTION, args.mode, steps, w)  # warm-up (fills the T5 cache)
    warm_ms = ms(t)
    samples = {}
    for _ in range(args.iters):
        a, tm = pol.infer(images, state, INSTRUCTION, args.mode, steps, w)
        assert np.array_equal(a, actions), "torch is not deterministic across calls"
        for k, v in tm.items():
            samples.setdefault(k, []).append(v)
    torch_med = medians(samples)
    with torch.no_grad():
        t5 = []
        for _ in range(args.iters):
            t = time.perf_counter()
            pol.t5_forward(INSTRUCTION)
            t5.append(ms(t))
    check = None
    if not args.no_check:
        ref = sgwam_actions(exe, bundle, args, steps, w)
        err = float(np.abs(actions - ref).max() / max(np.abs(ref).max(), 1e-12))
        check = {"max_rel_err_vs_sgwam_cpu": err, "tol": args.check_tol, "ok": err <= args.check_tol}
    return {"preset": preset, "bundle": bundle, "mode": args.mode, "steps": steps, "cfg": w, "iters": args.iters,
            "torch": {"version": torch.__version__, "threads": torch.get_num_threads(), "load_ms": load_ms,
                      "warm_up_ms": warm_ms, "stages_median_ms": torch_med, "t5_forward_uncached_ms": statistics.median(t5)},
            "sgwam": {be: {"device": r["device"], "stages_median_ms": {k: v["median_ms"] for k, v in r["stages"].items()},
                           "load_ms": r["load_ms"], "warm_up_ms": r["warm_up_ms"]} for be, r in reports.items()},
            "check": check}


def print_table(res):
    print(f"\n== {res['preset']} ({res['mode']} mode, {res['steps']} steps, cfg {res['cfg']}, median of {res['iters']} calls) ==")
    print(f"bundle: {res['bundle']}")
    for be, r in res["sgwam"].items():
        print(f"sgwam {be}: {r['device']}")
    print(f"torch {res['torch']['version']}: eager f32, {res['torch']['threads']} threads")
    be = list(res["sgwam"])
    hdr = f"{'stage':<9} {'torch ms':>10}" + "".join(f" {'sgwam-' + b + ' ms':>16}" for b in be) + "".join(f" {'sgwam-' + b + '/torch':>18}" for b in be)
    print(hdr)
    tm = res["torch"]["stages_median_ms"]
    for k in [k for k in ORDER if k in tm]:
        row = f"{k:<9} {tm[k]:>10.2f}"
        vals = [res["sgwam"][b]["stages_median_ms"].get(k) for b in be]
        row += "".join(f" {v:>16.2f}" if v is not None else f" {'-':>16}" for v in vals)
        for v in vals:
            row += f" {v / tm[k]:>17.2f}x" if v is not None and tm[k] > 0.05 else f" {'(cached)' if k == 'text' else '-':>18}"
        print(row)
    print(f"t5 forward (uncached): torch {res['torch']['t5_forward_uncached_ms']:.2f} ms; sgwam bench times only its cache hit")
    c = res["check"]
    if c:
        print(f"check: torch actions vs `sgwam run --backend cpu`, max|diff|/max|ref| = {c['max_rel_err_vs_sgwam_cpu']:.2e} "
              f"({'ok' if c['ok'] else 'FAIL'}, tol {c['tol']:g})")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="tiny,small", help="comma-separated presets, or 'none'")
    ap.add_argument("--bundle", help="a bundle directory instead of the preset's cached one (one preset only)")
    ap.add_argument("--sgwam", default=os.environ.get("SGWAM_BIN", str(REPO / "target" / "release" / "sgwam")),
                    help="the sgwam binary (default: $SGWAM_BIN or target/release/sgwam)")
    ap.add_argument("--backends", default="wgpu,cpu")
    ap.add_argument("--mode", default="fast", choices=["fast", "joint"])
    ap.add_argument("--steps", type=int)
    ap.add_argument("--cfg", type=float)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--no-check", action="store_true", help="skip the action cross-check against sgwam run --backend cpu")
    ap.add_argument("--check-tol", type=float, default=1e-2)
    ap.add_argument("--timeout", type=float, default=3600, help="seconds for each sgwam command")
    ap.add_argument("--full-planner", action="store_true")
    ap.add_argument("--planner-bundle", default="/work/bundles/sgwam-2b")
    ap.add_argument("--planner-random", action="store_true", help="random init even if the bundle has weights")
    ap.add_argument("--planner-dtype", default="f32", choices=["f32", "bf16"])
    ap.add_argument("--planner-tokens", type=int, default=90)
    ap.add_argument("--planner-image-side", type=int, default=256)
    ap.add_argument("--planner-iters", type=int, default=3)
    ap.add_argument("--full-vae", action="store_true", help="slow: the full-size LTX-Video 0.9.1 VAE encode")
    ap.add_argument("--vae-iters", type=int, default=1)
    ap.add_argument("--json", help="also write every number here")
    args = ap.parse_args()
    args.backends = [b for b in args.backends.split(",") if b]
    presets = [] if args.presets == "none" else [p for p in args.presets.split(",") if p]
    if args.bundle and len(presets) != 1:
        raise SystemExit("--bundle goes with exactly one preset name (used as its label)")
    if args.iters < 1:
        raise SystemExit("--iters must be at least 1")
    torch.set_num_threads(args.threads)
    exe = args.sgwam
    if presets and not os.access(exe, os.X_OK):
        raise SystemExit(f"no sgwam binary at {exe} (cargo build --release, or --sgwam PATH / SGWAM_BIN)")
    out = {"presets": [], "full": {}}
    failed = False
    for p in presets:
        res = compare_preset(p, exe, args)
        out["presets"].append(res)
        print_table(res)
        failed |= bool(res["check"] and not res["check"]["ok"])
        sys.stdout.flush()
    if args.full_planner:
        r = out["full"]["planner"] = full_planner(args)
        print(f"\n== full-size planner (torch {torch.__version__}, {torch.get_num_threads()} threads) ==\n{r['what']}; "
              f"{r['params'] / 1e9:.2f} B parameters, {r['weights']}\nmedian {r['median_ms']:.0f} ms "
              f"(calls: {', '.join(f'{t:.0f}' for t in r['times_ms'])} ms; load {r['load_s']:.0f} s)", flush=True)
    if args.full_vae:
        r = out["full"]["vae"] = full_vae(args)
        print(f"\n== full-size VAE encode (torch) ==\n{r['what']}; encoder {r['params'] / 1e6:.0f} M parameters\n"
              f"median {r['median_ms']:.0f} ms (calls: {', '.join(f'{t:.0f}' for t in r['times_ms'])} ms)", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    if failed:
        print("torch_compare: the torch actions disagree with sgwam's: the two sides did not run the same step", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()

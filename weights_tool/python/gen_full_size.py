#!/usr/bin/env python3
"""Full-size random-init goldens with the upstream classes (not run in CI).

Three subcommands, one component each; weights are random (seeded), rounded to bf16 and
saved as a bf16 checkpoint sgwam loads; every golden is computed in float32 from exactly
those bf16 values. Outputs are large: write them outside the repo.

  ltx  OUT   LTX-Video 2B DiT (diffusers `LTXVideoTransformer3DModel`, 28 x 2048) on the
             joint-mode grid of 2 views: batch = views, latent grid F'=2 x 8 x 8 per view
             (256 x 256 frames, 9 frames), per-token timestep (the conditioning frame's tokens
             at t = 0), T5 text of length 128 shared by the views, RoPE scale (8/25, 32, 32).
             Writes OUT/{config.json, diffusion_pytorch_model.safetensors (bf16),
             golden_joint.safetensors}. Peak ~4.5 GB: parameters are kept in bf16 and each
             transformer block is upcast to f32 only while it runs (forward hooks), so the
             forward is diffusers' own in f32.
  t5   OUT   T5 v1.1 XXL encoder (transformers `T5Block`/`T5LayerNorm`, 24 layers, d_model 4096,
             d_ff 10240, 64 heads, vocab 32128), 128 tokens, no mask inside T5 (diffusers
             LTXPipeline). The whole model in f32 needs ~19 GB, so it is streamed: one T5Block
             at a time is built (meta device, no default init), filled with random bf16
             values, run in f32 on the running hidden state, written as its own shard and
             freed. Writes OUT/{config.json, model-*.safetensors + model.safetensors.index.json
             (bf16), golden.safetensors}. Peak < 3 GB. `--check` additionally loads the written
             checkpoint with `T5EncoderModel.from_pretrained` and compares (use it only with a
             small config: it needs the whole model in f32).
  vae  OUT   LTX-Video 0.9.1 VAE (diffusers `AutoencoderKLLTXVideo`, published 0.9.1 layout:
             encoder 128,256,512,512 / layers 4,3,3,3,4; decoder 256,512,1024 / layers
             5,6,7,8, noise injection, timestep conditioning, 128 latent channels): encode of
             9 frames at 256 x 256 and decode of 2 latent frames 8 x 8 (t = 0.05). Writes
             OUT/{config.json, diffusion_pytorch_model.safetensors (bf16),
             golden_enc_video.safetensors, golden_dec.safetensors (decoded_nonoise only: one
             decoder run in `sgwam verify`), golden_dec_noise.safetensors (recorded injected
             noise + decoded: two decoder runs)}.

Random scales are those of gen_ltx_transformer.py / gen_ltx_vae.py (imported) and
gen_t5.py (mirrored below). See docs/golden/full_size.md for commands, times and memory.
"""
import argparse
import gc
import json
import os
import resource
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch
from safetensors import safe_open
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

BF16 = torch.bfloat16
T0 = time.time()


def log(msg):
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"[{time.time() - T0:7.1f} s, peak RSS {rss:5.2f} GiB] {msg}", flush=True)


def check_saved(path, tensors, prefix=""):
    """Every tensor in the safetensors file equals (bit for bit, as bf16) the in-memory value."""
    n = 0
    with safe_open(path, framework="pt") as f:
        for k in f.keys():
            want = tensors[k[len(prefix):] if prefix else k]
            got = f.get_tensor(k)
            assert got.dtype == BF16, (k, got.dtype)
            assert torch.equal(got, want.detach().to(BF16)), k
            n += 1
    return n


# ----------------------------------------------------------------------------------------- ltx
LTX_2B = dict(
    in_channels=128, out_channels=128, patch_size=1, patch_size_t=1, num_attention_heads=32,
    attention_head_dim=64, cross_attention_dim=2048, num_layers=28, activation_fn="gelu-approximate",
    qk_norm="rms_norm_across_heads", norm_elementwise_affine=False, norm_eps=1e-6,
    caption_channels=4096, attention_bias=True, attention_out_bias=True,
)


@torch.no_grad()
def gen_ltx(a):
    from diffusers import LTXVideoTransformer3DModel
    from gen_ltx_transformer import rerandomize

    cfg = dict(LTX_2B, num_layers=a.num_layers)
    with torch.device("meta"):
        model = LTXVideoTransformer3DModel(**cfg)
    model = model.to(BF16).to_empty(device="cpu").eval()
    gen = torch.Generator().manual_seed(a.seed)
    rerandomize(model, gen)  # f32 draws, rounded to bf16 by copy_
    n_params = sum(p.numel() for p in model.parameters())
    log(f"ltx: {n_params / 1e9:.3f} B parameters randomized (bf16)")
    os.makedirs(a.out, exist_ok=True)
    model.save_pretrained(a.out, safe_serialization=True, max_shard_size="100GB")
    wpath = os.path.join(a.out, "diffusion_pytorch_model.safetensors")
    n = check_saved(wpath, dict(model.named_parameters()))
    log(f"ltx: saved {n} tensors (bf16) to {wpath}")

    # f32 compute: the small non-block modules permanently, each block only while it runs
    for name, m in model.named_children():
        if name != "transformer_blocks":
            m.float()
    model.scale_shift_table.data = model.scale_shift_table.data.float()
    def up(m, args):  # a hook's return value would replace the inputs/outputs: return None
        m.float()

    def down(m, args, out):
        m.to(BF16)

    for blk in model.transformer_blocks:
        blk.register_forward_pre_hook(up)
        blk.register_forward_hook(down)

    V, Fp, Hp, Wp, T = a.views, a.num_frames, a.height, a.width, a.text_len
    N = Fp * Hp * Wp
    lat = torch.randn(V, 128, Fp, Hp, Wp, generator=gen)
    hidden = lat.permute(0, 2, 3, 4, 1).reshape(V, N, 128).contiguous()
    text = torch.randn(1, T, 4096, generator=gen).expand(V, T, 4096).contiguous()  # shared by the views
    mask = torch.zeros(V, T, dtype=torch.int64)
    mask[:, : a.text_valid] = 1
    t = torch.full((V,), a.sigma * 1000.0)
    cond = torch.zeros(V, N)
    cond[:, : Hp * Wp] = 1.0  # conditioning frame (latent frame 0 of each view) is clean
    t_tok = (t.unsqueeze(-1) * (1 - cond)).contiguous()
    rope_scale = (8 / a.frame_rate, 32.0, 32.0)

    cos, sin = model.rope(hidden[:1], Fp, Hp, Wp, rope_scale, None)
    temb, emb_t = model.time_embed(t_tok.flatten(), batch_size=V, hidden_dtype=torch.float32)
    temb = temb.view(V, -1, temb.size(-1))
    emb_t = emb_t.view(V, -1, emb_t.size(-1))
    log(f"ltx: forward, {V} views x {N} tokens, text {T} ({a.text_valid} valid), f32")
    sample = model(hidden_states=hidden, encoder_hidden_states=text, timestep=t_tok,
                   encoder_attention_mask=mask.bool(), num_frames=Fp, height=Hp, width=Wp,
                   rope_interpolation_scale=rope_scale, return_dict=False)[0]
    assert all(p.dtype == BF16 for p in model.transformer_blocks.parameters())
    assert torch.isfinite(sample).all()
    g = {
        "hidden_states": hidden,
        "encoder_hidden_states": text,
        "encoder_attention_mask": mask,
        "num_frames": torch.tensor([Fp], dtype=torch.int64),
        "height": torch.tensor([Hp], dtype=torch.int64),
        "width": torch.tensor([Wp], dtype=torch.int64),
        "timestep": t_tok,
        "rope_interpolation_scale": torch.tensor(rope_scale, dtype=torch.float32),
        "rope_cos": cos.contiguous(),
        "rope_sin": sin.contiguous(),
        "embedded_timestep": emb_t.contiguous(),
        "temb": temb.contiguous(),
        "sample": sample.contiguous(),
    }
    meta = {"generator": "weights_tool/python/gen_full_size.py ltx", "seed": a.seed, "views": V,
            "case": "joint", "weights": "bf16", "compute": "f32", "sigma": a.sigma,
            "rope_interpolation_scale": repr(rope_scale)}
    save_file(g, os.path.join(a.out, "golden_joint.safetensors"), metadata={"info": json.dumps(meta, sort_keys=True)})
    log(f"ltx: sample {tuple(sample.shape)} rms {sample.pow(2).mean().sqrt():.4f} max|.| {sample.abs().max():.3f}")

    if a.check:  # the bf16-kept/f32-per-block forward equals the plain f32 model loaded from disk
        re = LTXVideoTransformer3DModel.from_pretrained(a.out, torch_dtype=torch.float32).eval()
        s2 = re(hidden_states=hidden, encoder_hidden_states=text, timestep=t_tok,
                encoder_attention_mask=mask.bool(), num_frames=Fp, height=Hp, width=Wp,
                rope_interpolation_scale=rope_scale, return_dict=False)[0]
        err = (s2 - sample).abs().max().item()
        log(f"ltx --check: from_pretrained f32 vs golden: max |diff| {err:.3e}")
        assert torch.allclose(s2, sample, atol=1e-5, rtol=1e-5), err


# ------------------------------------------------------------------------------------------ t5
def t5_config(a):
    from transformers import T5Config

    cfg = T5Config(
        vocab_size=a.vocab_size, d_model=a.d_model, d_kv=a.d_kv, d_ff=a.d_ff, num_layers=a.num_layers,
        num_decoder_layers=a.num_layers, num_heads=a.num_heads, relative_attention_num_buckets=32,
        relative_attention_max_distance=128, dropout_rate=0.0, layer_norm_epsilon=1e-6,
        feed_forward_proj="gated-gelu", tie_word_embeddings=False, is_encoder_decoder=False,
        use_cache=False, pad_token_id=0, eos_token_id=1, decoder_start_token_id=0,
    )
    cfg._attn_implementation = "eager"
    return cfg


def t5_init(name, shape, a, gen):
    """gen_t5.py's init rule (norms U(0.5, 1.5), embedding and rel. bias N(0, 1),
    q N(0, (d·d_kv)^-1/2), k/v/wi N(0, d^-1/2), o/wo N(0, fan_in^-1/2)): f32 draw, bf16 value."""
    from gen_t5 import init_param

    return init_param(name, shape, a.d_model, a.d_kv, gen).to(BF16)


@torch.no_grad()
def gen_t5(a):
    from transformers.models.t5.modeling_t5 import T5Block, T5LayerNorm

    from gen_t5 import bias_f64, block_f64, max_rel_nmse, rms_f64

    cfg = t5_config(a)
    gen = torch.Generator().manual_seed(a.seed)
    os.makedirs(a.out, exist_ok=True)
    cfg.save_pretrained(a.out)
    nshard = a.num_layers + 1
    shard = lambda i: f"model-{i + 1:05d}-of-{nshard:05d}.safetensors"
    weight_map, total = {}, 0

    from gen_t5 import prompt_ids

    L = a.seq_len
    ids, mask = prompt_ids(gen, L, a.num_real, a.vocab_size)

    # shard 0: embedding + final norm
    emb = t5_init("shared.weight", (a.vocab_size, a.d_model), a, gen)
    fin = t5_init("encoder.final_layer_norm.weight", (a.d_model,), a, gen)
    first = {"shared.weight": emb, "encoder.final_layer_norm.weight": fin}
    save_file(first, os.path.join(a.out, shard(0)), metadata={"format": "pt"})
    check_saved(os.path.join(a.out, shard(0)), first)
    for k, v in first.items():
        weight_map[k] = shard(0)
        total += v.numel() * 2
    x = emb[ids].float()  # [1, L, d]; no sqrt(d) scaling
    x64 = emb[ids[0]].to(torch.float64) if a.f64_reference else None  # [L, d]
    del emb, first
    log(f"t5: embedding {a.vocab_size} x {a.d_model} written")

    pb = None
    for i in range(a.num_layers):
        with torch.device("meta"):
            blk = T5Block(cfg, has_relative_attention_bias=(i == 0), layer_idx=i)
        blk = blk.to_empty(device="cpu").eval()
        sd = {}
        for name, p in blk.named_parameters():
            full = f"encoder.block.{i}.{name}"
            v = t5_init(full, tuple(p.shape), a, gen)
            p.copy_(v.float())
            sd[full] = v
        save_file(sd, os.path.join(a.out, shard(i + 1)), metadata={"format": "pt"})
        check_saved(os.path.join(a.out, shard(i + 1)), sd)
        for k, v in sd.items():
            weight_map[k] = shard(i + 1)
            total += v.numel() * 2
        x, pb_i, _ = blk(x, attention_mask=None, position_bias=pb)
        if i == 0:
            pb = pb_i  # computed by layer 0, shared by every layer (as T5Stack)
            buckets = blk.layer[0].SelfAttention._relative_position_bucket(
                torch.arange(L)[None, :] - torch.arange(L)[:, None], bidirectional=True,
                num_buckets=32, max_distance=128)
            bias64 = bias_f64(blk, buckets) if a.f64_reference else None
        if x64 is not None:  # the same block in float64 on its own running state
            x64 = block_f64(x64, blk, bias64, a.num_heads, a.d_kv, 1e-6)
        del blk, sd
        gc.collect()
        log(f"t5: block {i} done, hidden rms {x.pow(2).mean().sqrt():.4f}")
    norm = T5LayerNorm(a.d_model, eps=1e-6)
    norm.weight.copy_(fin.float())
    out = norm(x)
    assert torch.isfinite(out).all()
    with open(os.path.join(a.out, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}, f, indent=2)
    golden = {
        "input_ids": ids,
        "attention_mask": mask,
        "used_mask": torch.tensor([0], dtype=torch.int64),
        "relative_position_bucket": buckets.to(torch.int64).contiguous(),
        "last_hidden_state": out.float().contiguous(),
    }
    info = {"generator": "weights_tool/python/gen_full_size.py t5", "seed": a.seed, "used_mask": 0,
            "weights": "bf16", "compute": "f32, streamed one T5Block at a time",
            "note": "attention_mask is always saved; it was not passed to T5 (used_mask=0)"}
    if x64 is not None:
        ref64 = rms_f64(x64, fin, 1e-6)[None].contiguous()
        mr, nm = max_rel_nmse(out, ref64)
        log(f"t5: pytorch f32 vs float64: max_rel {mr:.3e} nmse {nm:.3e}")
        assert mr < 1e-3, "the float64 forward disagrees with transformers' f32 one: not the same model"
        golden["last_hidden_state_f64"] = ref64
        info["f64_reference"] = "last_hidden_state_f64: gen_t5.block_f64 per streamed block (torch float64, weights widened exactly)"
    save_file(golden, os.path.join(a.out, "golden.safetensors"), metadata={"info": json.dumps(info, sort_keys=True)})
    log(f"t5: last_hidden_state {tuple(out.shape)} rms {out.pow(2).mean().sqrt():.4f}; {total / 1e9:.2f} GB of bf16 weights")

    if a.check:  # the streamed result equals the whole upstream model loaded from what was written
        from transformers import T5EncoderModel

        re = T5EncoderModel.from_pretrained(a.out, dtype=torch.float32).eval()
        re.config._attn_implementation = "eager"
        out2 = re(input_ids=ids).last_hidden_state
        err = (out2 - out).abs().max().item()
        log(f"t5 --check: T5EncoderModel.from_pretrained vs streamed: max |diff| {err:.3e}")
        assert torch.allclose(out2, out, atol=1e-5, rtol=1e-5), err
        if x64 is not None:  # and the streamed float64 reference equals gen_t5.py's whole-model one
            from gen_t5 import forward_f64

            r64 = forward_f64(re, re.config, ids, mask, False, buckets)
            err64 = (r64 - ref64).abs().max().item()
            log(f"t5 --check: gen_t5.forward_f64 of the loaded model vs streamed float64: max |diff| {err64:.3e}")
            assert err64 < 1e-12, err64


# ----------------------------------------------------------------------------------------- vae
VAE_091 = dict(
    in_channels=3, out_channels=3, latent_channels=128, block_out_channels=(128, 256, 512, 512),
    down_block_types=("LTXVideoDownBlock3D",) * 4, decoder_block_out_channels=(256, 512, 1024),
    layers_per_block=(4, 3, 3, 3, 4), decoder_layers_per_block=(5, 6, 7, 8),
    spatio_temporal_scaling=(True, True, True, False), decoder_spatio_temporal_scaling=(True, True, True),
    decoder_inject_noise=(True, True, True, False), downsample_type=("conv",) * 4,
    upsample_residual=(True, True, True), upsample_factor=(2, 2, 2), timestep_conditioning=True,
    patch_size=4, patch_size_t=1, resnet_norm_eps=1e-6, scaling_factor=1.0, encoder_causal=True,
    decoder_causal=False, spatial_compression_ratio=None, temporal_compression_ratio=None,
)


@torch.no_grad()
def gen_vae(a):
    from diffusers import AutoencoderKLLTXVideo
    from gen_ltx_vae import NoiseRecorder, rerandomize

    cfg = dict(VAE_091)
    if a.widths:  # reduced channel widths, same depths (only if the full widths cannot run)
        enc, dec = a.widths.split("/")
        cfg["block_out_channels"] = tuple(int(x) for x in enc.split(","))
        cfg["decoder_block_out_channels"] = tuple(int(x) for x in dec.split(","))
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    with torch.device("meta"):
        model = AutoencoderKLLTXVideo(**cfg)
    model = model.to_empty(device="cpu").eval()
    model.disable_tiling()
    model.disable_slicing()
    model.use_framewise_encoding = False
    model.use_framewise_decoding = False
    rerandomize(model, gen)
    for t in list(model.parameters()) + list(model.buffers()):
        t.copy_(t.to(BF16).float())
    log(f"vae: {sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters randomized")
    os.makedirs(a.out, exist_ok=True)
    model.to(BF16)
    model.save_pretrained(a.out, safe_serialization=True, max_shard_size="100GB")
    wpath = os.path.join(a.out, "diffusion_pytorch_model.safetensors")
    n = check_saved(wpath, dict(list(model.named_parameters()) + list(model.named_buffers())))
    model.float()
    log(f"vae: saved {n} tensors (bf16) to {wpath}")
    meta = {"generator": "weights_tool/python/gen_full_size.py vae", "seed": a.seed, "layout": "0.9.1",
            "weights": "bf16", "compute": "f32",
            "widths": f"{cfg['block_out_channels']}/{cfg['decoder_block_out_channels']}"}

    if a.enc_frames:
        x = (torch.rand(1, 3, a.enc_frames, a.size, a.size, generator=gen) * 2 - 1).contiguous()
        post = model.encode(x).latent_dist
        mean = post.mean
        norm = (mean - model.latents_mean.view(1, -1, 1, 1, 1)) / model.latents_std.view(1, -1, 1, 1, 1)
        g = {"sample": x, "latent_mean": mean.contiguous(), "latent_logvar": post.logvar[:, :1].contiguous(),
             "latents_mean": model.latents_mean.clone(), "latents_std": model.latents_std.clone(),
             "latent_normalized": norm.contiguous()}
        save_file(g, os.path.join(a.out, "golden_enc_video.safetensors"),
                  metadata={"info": json.dumps(dict(meta, case="enc_video"), sort_keys=True)})
        log(f"vae enc: {tuple(x.shape)} -> mean {tuple(mean.shape)} rms {mean.pow(2).mean().sqrt():.4f}")
    if a.dec_frames:
        lh = a.size // 32
        z = torch.randn(1, cfg["latent_channels"], a.dec_frames, lh, lh, generator=gen)
        t = torch.tensor([a.decode_timestep], dtype=torch.float32)
        with NoiseRecorder(model, zero=True):
            plain = model.decode(z, t).sample.contiguous()
        g = {"latents": z.contiguous(), "timestep": t, "decoded_nonoise": plain}
        save_file(g, os.path.join(a.out, "golden_dec.safetensors"),
                  metadata={"info": json.dumps(dict(meta, case="dec"), sort_keys=True)})
        log(f"vae dec: latents {tuple(z.shape)} -> {tuple(plain.shape)} rms {plain.pow(2).mean().sqrt():.4f}")
        torch.manual_seed(a.seed + 1000)
        with NoiseRecorder(model) as nr:
            noisy = model.decode(z, t).sample.contiguous()
        g = {"latents": z.contiguous(), "timestep": t, "decoded": noisy, "decoded_nonoise": plain}
        g.update({k: v.contiguous() for k, v in nr.rec.items()})
        save_file(g, os.path.join(a.out, "golden_dec_noise.safetensors"),
                  metadata={"info": json.dumps(dict(meta, case="dec_noise"), sort_keys=True)})
        log(f"vae dec (recorded noise, {len(nr.rec)} tensors): max |decoded - decoded_nonoise| "
            f"{(noisy - plain).abs().max():.4f}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("ltx")
    s.add_argument("out")
    s.add_argument("--seed", type=int, default=11)
    s.add_argument("--num-layers", type=int, default=28)
    s.add_argument("--views", type=int, default=2)
    s.add_argument("--num-frames", type=int, default=2)
    s.add_argument("--height", type=int, default=8)
    s.add_argument("--width", type=int, default=8)
    s.add_argument("--text-len", type=int, default=128)
    s.add_argument("--text-valid", type=int, default=24)
    s.add_argument("--sigma", type=float, default=0.7)
    s.add_argument("--frame-rate", type=float, default=25.0)
    s.add_argument("--check", action="store_true", help="compare with from_pretrained in f32 (needs ~4 B/param more)")
    s = sub.add_parser("t5")
    s.add_argument("out")
    s.add_argument("--seed", type=int, default=12)
    s.add_argument("--vocab-size", type=int, default=32128)
    s.add_argument("--d-model", type=int, default=4096)
    s.add_argument("--d-kv", type=int, default=64)
    s.add_argument("--num-heads", type=int, default=64)
    s.add_argument("--d-ff", type=int, default=10240)
    s.add_argument("--num-layers", type=int, default=24)
    s.add_argument("--seq-len", type=int, default=128)
    s.add_argument("--num-real", type=int, default=40, help="real tokens, then EOS, then pads")
    s.add_argument("--check", action="store_true", help="compare with T5EncoderModel.from_pretrained (small configs)")
    s.add_argument("--f64-reference", action="store_true",
                   help="also save last_hidden_state_f64: every streamed block run again in float64")
    s = sub.add_parser("vae")
    s.add_argument("out")
    s.add_argument("--seed", type=int, default=13)
    s.add_argument("--size", type=int, default=256, help="frame height = width")
    s.add_argument("--enc-frames", type=int, default=9, help="0 = skip the encoder case")
    s.add_argument("--dec-frames", type=int, default=2, help="latent frames; 0 = skip the decoder case")
    s.add_argument("--decode-timestep", type=float, default=0.05)
    s.add_argument("--widths", default=None, help="e.g. 32,64,128,128/32,64,128 (reduced widths)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    log(f"{a.cmd}: torch {torch.__version__}, {torch.get_num_threads()} threads")
    {"ltx": gen_ltx, "t5": gen_t5, "vae": gen_vae}[a.cmd](a)
    log("done")


if __name__ == "__main__":
    main()

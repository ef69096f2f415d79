#!/usr/bin/env python3
"""Golden reference for the T5 v1.1 encoder (transformers `T5EncoderModel`).

Builds a tiny T5 v1.1 encoder from CLI config (gated-gelu = gelu_new, RMS layer
norm, no 1/sqrt(d) scaling, bidirectional relative attention bias in layer 0),
re-randomizes every parameter, runs it in float32 and writes

  OUT/config.json, OUT/model.safetensors   (save_pretrained layout)
  OUT/golden.safetensors                   (inputs + expected output)

With --f64-reference the golden also carries `last_hidden_state_f64`: the
same forward in float64 (an explicit re-implementation, layer by layer, from
the saved weights), so a reader can state every backend's error and PyTorch's
own f32 error against one reference. See docs/golden/t5.md. Examples:
  python gen_t5.py --out kernels_tests/golden/t5/tiny_nomask --no-use-mask --seed 1
  python gen_t5.py --out /work/goldens-big/t5_xxl_l4 --xxl-widths --num-layers 4 \
      --save-dtype bfloat16 --no-use-mask --f64-reference --seed 15
"""
import argparse
import gc
import json
import math
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch
from safetensors.torch import save_file
from transformers import T5Config, T5EncoderModel


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vocab-size", type=int, default=64)
    p.add_argument("--d-model", type=int, default=32)
    p.add_argument("--d-kv", type=int, default=8)
    p.add_argument("--num-heads", type=int, default=4)
    p.add_argument("--d-ff", type=int, default=48)
    p.add_argument("--num-layers", type=int, default=2)
    p.add_argument("--num-buckets", type=int, default=32)
    p.add_argument("--max-distance", type=int, default=128)
    p.add_argument("--eps", type=float, default=1e-6)
    p.add_argument("--seq-len", type=int, default=40, help="L (padded length)")
    p.add_argument("--num-real", type=int, default=29,
                   help="real tokens before EOS; then 1 EOS (id 1), then pad (id 0) up to L")
    p.add_argument("--use-mask", action=argparse.BooleanOptionalAction, default=True,
                   help="pass attention_mask into T5 (Lightricks) or not (diffusers LTXPipeline)")
    p.add_argument("--save-dtype", choices=["float32", "bfloat16", "float16"], default="float32",
                   help="dtype of the saved weights; the golden is computed in f32 from the saved (rounded) weights")
    p.add_argument("--xxl-widths", action="store_true",
                   help="T5-XXL widths: d_model 4096, d_kv 64, 64 heads, d_ff 10240, vocab 32128, L 128, "
                        "24 real tokens (overrides those flags; --num-layers stays yours)")
    p.add_argument("--f64-reference", action="store_true",
                   help="also save last_hidden_state_f64, the forward in float64 (weights widened exactly)")
    p.add_argument("--f64-threads", type=int, default=1, help="torch threads for the float64 forward only")
    p.add_argument("--golden-name", default="golden.safetensors", help="file name of the golden in OUT")
    a = p.parse_args()
    if a.xxl_widths:
        a.d_model, a.d_kv, a.num_heads, a.d_ff, a.vocab_size, a.seq_len, a.num_real = 4096, 64, 64, 10240, 32128, 128, 24
    return a


def init_param(name, shape, d_model, d_kv, gen):
    """A fresh f32 draw for T5 parameter `name` (also gen_full_size.py's streamed T5-XXL)."""
    def normal(std):
        return torch.randn(shape, generator=gen) * std

    if "layer_norm" in name:  # T5LayerNorm weight (RMS scale)
        return 0.5 + torch.rand(shape, generator=gen)  # U(0.5, 1.5)
    if name in ("shared.weight", "encoder.embed_tokens.weight") or "relative_attention_bias" in name:
        return normal(1.0)
    if name.endswith(".q.weight"):
        return normal((d_model * d_kv) ** -0.5)  # logits O(1) without 1/sqrt(d_kv)
    if name.endswith((".k.weight", ".v.weight", ".wi_0.weight", ".wi_1.weight")):
        return normal(d_model ** -0.5)
    if name.endswith((".o.weight", ".wo.weight")):
        return normal(shape[1] ** -0.5)  # fan in
    raise RuntimeError(f"unhandled parameter {name}")


@torch.no_grad()
def rerandomize(model, d_model, d_kv, gen):
    for name, p in model.named_parameters():
        p.copy_(init_param(name, p.shape, d_model, d_kv, gen))


def prompt_ids(gen, seq_len, num_real, vocab_size):
    """[1, L] ids: num_real random tokens, EOS, pads; and the mask of the real ones plus EOS."""
    ids = torch.zeros(1, seq_len, dtype=torch.int64)
    ids[0, :num_real] = torch.randint(2, vocab_size, (num_real,), generator=gen)
    ids[0, num_real] = 1  # EOS
    mask = torch.zeros(1, seq_len, dtype=torch.int64)
    mask[0, : num_real + 1] = 1
    return ids, mask


def rms_f64(x, w, eps):
    """T5LayerNorm in float64: w * x / sqrt(mean(x^2) + eps), no mean subtraction."""
    return w.detach().to(torch.float64) * (x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps))


def bias_f64(blk0, buckets, mask=None):
    """Layer 0's relative attention bias as [H, L, L] float64 (shared by every layer);
    with `mask`, keys that are pads get -inf."""
    w = blk0.layer[0].SelfAttention.relative_attention_bias.weight.detach().to(torch.float64)
    bias = w[buckets].permute(2, 0, 1)
    if mask is not None:
        bias = bias.masked_fill((mask[0] == 0)[None, None, :], float("-inf"))
    return bias


@torch.no_grad()
def block_f64(x, blk, bias, num_heads, d_kv, eps):
    """One transformers `T5Block` (self-attention + gated-GELU FF) applied to x [L, d] in
    float64, its weights widened exactly (also gen_full_size.py's streamed T5-XXL)."""
    f64 = lambda t: t.detach().to(torch.float64)
    L = x.shape[0]
    heads = lambda t: t.view(L, num_heads, d_kv).transpose(0, 1)  # [H, L, dk]
    att, ff = blk.layer[0].SelfAttention, blk.layer[1].DenseReluDense
    h = rms_f64(x, blk.layer[0].layer_norm.weight, eps)
    q, k, v = (heads(h @ f64(m.weight).T) for m in (att.q, att.k, att.v))
    p = torch.softmax(q @ k.transpose(1, 2) + bias, dim=-1)  # no 1/sqrt(d_kv)
    x = x + (p @ v).transpose(0, 1).reshape(L, num_heads * d_kv) @ f64(att.o.weight).T
    h = rms_f64(x, blk.layer[1].layer_norm.weight, eps)
    u = h @ f64(ff.wi_0.weight).T
    g = 0.5 * u * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (u + 0.044715 * u.pow(3))))
    return x + (g * (h @ f64(ff.wi_1.weight).T)) @ f64(ff.wo.weight).T


@torch.no_grad()
def forward_f64(model, cfg, ids, mask, use_mask, buckets):
    """The encoder in float64, following docs/golden/t5.md's walkthrough: every
    weight widened (exactly) one layer at a time, every op in f64 (transformers'
    own modules cast the norm variance and the softmax to f32, so running the
    model in double would not give an f64 reference)."""
    enc = model.encoder
    x = enc.embed_tokens.weight[ids[0]].detach().to(torch.float64)  # [L, d]
    bias = bias_f64(enc.block[0], buckets, mask if use_mask else None)
    for blk in enc.block:
        x = block_f64(x, blk, bias, cfg.num_heads, cfg.d_kv, cfg.layer_norm_epsilon)
    return rms_f64(x, enc.final_layer_norm.weight, cfg.layer_norm_epsilon)[None].contiguous()


def max_rel_nmse(got, want):
    d = got.to(torch.float64) - want
    return (d.abs().max() / want.abs().max()).item(), (d.pow(2).sum() / want.pow(2).sum()).item()


def main():
    a = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    assert a.num_real + 1 <= a.seq_len

    cfg = T5Config(
        vocab_size=a.vocab_size, d_model=a.d_model, d_kv=a.d_kv, d_ff=a.d_ff, num_layers=a.num_layers,
        num_decoder_layers=a.num_layers, num_heads=a.num_heads,
        relative_attention_num_buckets=a.num_buckets, relative_attention_max_distance=a.max_distance,
        dropout_rate=0.0, layer_norm_epsilon=a.eps, feed_forward_proj="gated-gelu",
        tie_word_embeddings=False,  # as google/t5-v1_1-*; irrelevant for the encoder
        is_encoder_decoder=False, use_cache=False, pad_token_id=0, eos_token_id=1,
        decoder_start_token_id=0,
    )
    model = T5EncoderModel(cfg).eval()
    model.config._attn_implementation = "eager"  # reference math (sdpa gives the same numbers)
    rerandomize(model, a.d_model, a.d_kv, gen)
    sd = getattr(torch, a.save_dtype)
    if sd != torch.float32:  # round weights to the saved dtype, compute in f32
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(p.to(sd).to(torch.float32))

    L = a.seq_len
    ids, mask = prompt_ids(gen, L, a.num_real, a.vocab_size)

    with torch.no_grad():
        out = model(input_ids=ids, attention_mask=mask if a.use_mask else None).last_hidden_state
        # cross-check against sdpa
        model.config._attn_implementation = "sdpa"
        out2 = model(input_ids=ids, attention_mask=mask if a.use_mask else None).last_hidden_state
        model.config._attn_implementation = "eager"
        # (absolute 1e-5 at tiny widths; at XXL widths both are f32 forwards ~2e-5 apart relative)
        sdpa_rel = ((out - out2).abs().max() / out.abs().max()).item()
        assert torch.allclose(out, out2, atol=1e-5, rtol=1e-5) or sdpa_rel < 1e-4, (out - out2).abs().max()
        att = model.encoder.block[0].layer[0].SelfAttention
        ctx = torch.arange(L)[:, None]
        mem = torch.arange(L)[None, :]
        buckets = att._relative_position_bucket(mem - ctx, bidirectional=True,
                                                num_buckets=a.num_buckets, max_distance=a.max_distance)
    ref64 = None
    if a.f64_reference:
        torch.set_num_threads(a.f64_threads)
        ref64 = forward_f64(model, cfg, ids, mask, a.use_mask, buckets)
        torch.set_num_threads(1)
        mr, nm = max_rel_nmse(out, ref64)
        print(f"pytorch f32 vs float64: max_rel {mr:.3e} nmse {nm:.3e}")
        assert mr < 1e-3, "the float64 forward disagrees with transformers' f32 one: not the same model"

    os.makedirs(a.out, exist_ok=True)
    if sd == torch.float32:
        model.save_pretrained(a.out, safe_serialization=True)
    else:
        # save_pretrained's layout (the tied encoder.embed_tokens.weight left out) in the saved
        # dtype, written directly: no f32 copy on disk, and the model converted in place so no
        # second copy in memory either (XXL widths are GBs).
        model.config.architectures = [type(model).__name__]  # as save_pretrained records it
        model.config.save_pretrained(a.out)
        model.to(sd)
        w = {k: v.contiguous() for k, v in model.state_dict().items() if k != "encoder.embed_tokens.weight"}
        save_file(w, os.path.join(a.out, "model.safetensors"), metadata={"format": "pt"})
        del w
    # round trip: the saved checkpoint must reproduce the golden (the original model freed
    # first, so that two f32 copies of a wide model never coexist)
    del model
    gc.collect()
    re = T5EncoderModel.from_pretrained(a.out, dtype=torch.float32).eval()
    with torch.no_grad():
        out3 = re(input_ids=ids, attention_mask=mask if a.use_mask else None).last_hidden_state
    # (bitwise or 1e-6 absolute at tiny widths; at XXL widths MKL's f32 GEMM differs by ~1e-6 relative
    # between two loads of the same weights, a memory-layout effect)
    rt_rel = ((out3 - out).abs().max() / out.abs().max()).item()
    assert torch.equal(out3, out) or torch.allclose(out3, out, atol=1e-6) or rt_rel < 1e-5, (out3 - out).abs().max()
    golden = {
        "input_ids": ids,
        "attention_mask": mask,
        "used_mask": torch.tensor([1 if a.use_mask else 0], dtype=torch.int64),
        "relative_position_bucket": buckets.to(torch.int64).contiguous(),
        "last_hidden_state": out.float().contiguous(),
    }
    info = {"generator": "weights_tool/python/gen_t5.py", "seed": a.seed, "used_mask": int(a.use_mask),
            "note": "attention_mask is always saved; it was passed to T5 only if used_mask=1"}
    if ref64 is not None:
        golden["last_hidden_state_f64"] = ref64
        info["f64_reference"] = "last_hidden_state_f64: forward_f64 in gen_t5.py (torch float64, weights widened exactly)"
    # one metadata key: safetensors writes the metadata map in hash order
    save_file(golden, os.path.join(a.out, a.golden_name), metadata={"info": json.dumps(info, sort_keys=True)})
    rms = out.pow(2).mean().sqrt().item()
    print(f"wrote {a.out}: L={L} used_mask={int(a.use_mask)} out rms={rms:.4f} "
          f"max bucket={int(buckets.max())} min bucket={int(buckets.min())}")


if __name__ == "__main__":
    main()

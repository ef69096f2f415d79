#!/usr/bin/env python3
"""Golden reference for the T5 v1.1 encoder (transformers `T5EncoderModel`).

Builds a tiny T5 v1.1 encoder from CLI config (gated-gelu = gelu_new, RMS layer
norm, no 1/sqrt(d) scaling, bidirectional relative attention bias in layer 0),
re-randomizes every parameter, runs it in float32 and writes

  OUT/config.json, OUT/model.safetensors   (save_pretrained layout)
  OUT/golden.safetensors                   (inputs + expected output)

See docs/golden/t5.md. Example:
  python gen_t5.py --out kernels_tests/golden/t5/tiny_nomask --no-use-mask --seed 1
"""
import argparse
import json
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
    return p.parse_args()


@torch.no_grad()
def rerandomize(model, d_model, d_kv, d_ff, gen):
    def normal(t, std):
        t.copy_(torch.randn(t.shape, generator=gen) * std)

    for name, p in model.named_parameters():
        if "layer_norm" in name:  # T5LayerNorm weight (RMS scale)
            p.copy_(0.5 + torch.rand(p.shape, generator=gen))  # U(0.5, 1.5)
        elif name in ("shared.weight", "encoder.embed_tokens.weight"):
            normal(p, 1.0)
        elif "relative_attention_bias" in name:
            normal(p, 1.0)
        elif name.endswith(".q.weight"):
            normal(p, (d_model * d_kv) ** -0.5)  # logits O(1) without 1/sqrt(d_kv)
        elif name.endswith((".k.weight", ".v.weight")):
            normal(p, d_model ** -0.5)
        elif name.endswith(".o.weight"):
            normal(p, p.shape[1] ** -0.5)
        elif name.endswith((".wi_0.weight", ".wi_1.weight")):
            normal(p, d_model ** -0.5)
        elif name.endswith(".wo.weight"):
            normal(p, d_ff ** -0.5)
        else:
            raise RuntimeError(f"unhandled parameter {name}")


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
    rerandomize(model, a.d_model, a.d_kv, a.d_ff, gen)
    sd = getattr(torch, a.save_dtype)
    if sd != torch.float32:  # round weights to the saved dtype, compute in f32
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(p.to(sd).to(torch.float32))

    L = a.seq_len
    ids = torch.zeros(1, L, dtype=torch.int64)
    ids[0, : a.num_real] = torch.randint(2, a.vocab_size, (a.num_real,), generator=gen)
    ids[0, a.num_real] = 1  # EOS
    mask = torch.zeros(1, L, dtype=torch.int64)
    mask[0, : a.num_real + 1] = 1

    with torch.no_grad():
        out = model(input_ids=ids, attention_mask=mask if a.use_mask else None).last_hidden_state
        # cross-check against sdpa
        model.config._attn_implementation = "sdpa"
        out2 = model(input_ids=ids, attention_mask=mask if a.use_mask else None).last_hidden_state
        model.config._attn_implementation = "eager"
        assert torch.allclose(out, out2, atol=1e-5, rtol=1e-5), (out - out2).abs().max()
        att = model.encoder.block[0].layer[0].SelfAttention
        ctx = torch.arange(L)[:, None]
        mem = torch.arange(L)[None, :]
        buckets = att._relative_position_bucket(mem - ctx, bidirectional=True,
                                                num_buckets=a.num_buckets, max_distance=a.max_distance)

    os.makedirs(a.out, exist_ok=True)
    model.save_pretrained(a.out, safe_serialization=True)
    if sd != torch.float32:
        from safetensors.torch import load_file
        w = load_file(os.path.join(a.out, "model.safetensors"))
        save_file({k: v.to(sd).contiguous() for k, v in w.items()}, os.path.join(a.out, "model.safetensors"),
                  metadata={"format": "pt"})
    # round trip: the saved checkpoint must reproduce the golden
    re = T5EncoderModel.from_pretrained(a.out, dtype=torch.float32).eval()
    with torch.no_grad():
        out3 = re(input_ids=ids, attention_mask=mask if a.use_mask else None).last_hidden_state
    assert torch.equal(out3, out) or torch.allclose(out3, out, atol=1e-6), (out3 - out).abs().max()
    golden = {
        "input_ids": ids,
        "attention_mask": mask,
        "used_mask": torch.tensor([1 if a.use_mask else 0], dtype=torch.int64),
        "relative_position_bucket": buckets.to(torch.int64).contiguous(),
        "last_hidden_state": out.float().contiguous(),
    }
    info = {"generator": "weights_tool/python/gen_t5.py", "seed": a.seed, "used_mask": int(a.use_mask),
            "note": "attention_mask is always saved; it was passed to T5 only if used_mask=1"}
    # one metadata key: safetensors writes the metadata map in hash order
    save_file(golden, os.path.join(a.out, "golden.safetensors"), metadata={"info": json.dumps(info, sort_keys=True)})
    rms = out.pow(2).mean().sqrt().item()
    print(f"wrote {a.out}: L={L} used_mask={int(a.use_mask)} out rms={rms:.4f} "
          f"max bucket={int(buckets.max())} min bucket={int(buckets.min())}")


if __name__ == "__main__":
    main()

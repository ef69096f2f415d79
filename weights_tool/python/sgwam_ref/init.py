"""Deterministic re-randomization of EVERY parameter with O(1)-preserving scales, so that
no golden can pass with a mis-wired norm weight, table, gate or query token."""

import torch


@torch.no_grad()
def randomize_(module, seed, round_bf16=True):
    g = torch.Generator().manual_seed(seed)
    for name, p in module.named_parameters():
        leaf = name.split(".")[-1]
        shape = p.shape
        if leaf == "scale_shift_table":
            val = 0.3 * torch.randn(shape, generator=g)
        elif leaf == "gate":
            val = torch.rand(shape, generator=g) * 3.0 - 1.5           # sigmoid in (0.18, 0.82)
        elif "queries" in name:
            val = torch.randn(shape, generator=g)
        elif p.ndim == 2:
            val = torch.randn(shape, generator=g) / (shape[1] ** 0.5)  # Linear: std 1/sqrt(fan_in)
        elif leaf == "bias":
            val = 0.1 * torch.randn(shape, generator=g)
        elif leaf == "weight":                                          # RMSNorm / LayerNorm weight
            val = 0.5 + torch.rand(shape, generator=g)
        else:
            raise ValueError(f"no init rule for {name} {tuple(shape)}")
        if round_bf16:
            val = val.to(torch.bfloat16).to(torch.float32)
        p.copy_(val)
    return module

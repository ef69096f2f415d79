"""SG-WAM config: presets and JSON (de)serialization.

The JSON layout is the contract documented in docs/sgwam_heads.md (section "Config").
`transformer` holds the diffusers `LTXVideoTransformer3DModel` kwargs verbatim, so
that a stock LTX-Video `transformer/config.json` can be dropped in.
"""

import copy
import json

_LTX_COMMON = {
    "patch_size": 1,
    "patch_size_t": 1,
    "activation_fn": "gelu-approximate",
    "qk_norm": "rms_norm_across_heads",
    "norm_elementwise_affine": False,
    "norm_eps": 1e-6,
    "attention_bias": True,
    "attention_out_bias": True,
}


def _preset(name, planner_hidden, q_tokens, K, grid, d_r, L_r, r_heads, d_tg, d_spa,
            in_ch, heads, head_dim, layers, caption, d_a, S, H, A):
    D = heads * head_dim
    t = dict(_LTX_COMMON)
    t.update({
        "in_channels": in_ch, "out_channels": in_ch,
        "num_attention_heads": heads, "attention_head_dim": head_dim,
        "cross_attention_dim": D, "num_layers": layers, "caption_channels": caption,
    })
    return {
        "model_type": "sgwam",
        "preset": name,
        "planner": {
            "hidden_size": planner_hidden,
            "num_query_tokens": q_tokens,
            "num_keyframes": K,
            "query_order": ["base", "tg", "spa"],
        },
        "resampler": {
            "grid_size": list(grid),
            "hidden_size": d_r,
            "num_layers": L_r,
            "num_heads": r_heads,
            "mlp_ratio": 4,
            "norm_eps": 1e-6,
            "out_dim_tg": d_tg,
            "out_dim_spa": d_spa,
        },
        "fusion": {"pe_type": "sinusoidal", "pe_theta": 10000.0},
        "transformer": t,
        "guidance_branch": True,
        "rope_interpolation_scale": [8.0 / 25.0, 32.0, 32.0],
        "action_expert": {
            "hidden_size": d_a,
            "num_layers": layers,
            "state_dim": S,
            "action_dim": A,
            "action_horizon": H,
            "rope_theta": 10000.0,
            "ffn_mult": 4,
            "norm_eps": 1e-6,
        },
        "sampler": {
            "mode": "fast",
            "num_steps": 10,
            "action_shift": 5.0,
            "guidance_scale": 1.0,
        },
    }


PRESETS = {
    "sgwam-2b": _preset("sgwam-2b", 2048, 32, 4, (16, 16), 1024, 2, 16, 1024, 2048,
                        128, 32, 64, 28, 4096, 1024, 8, 36, 7),
    "small": _preset("small", 512, 32, 2, (8, 8), 256, 2, 4, 256, 512,
                     128, 8, 64, 4, 512, 256, 8, 36, 7),
    "tiny": _preset("tiny", 64, 32, 2, (4, 4), 32, 2, 4, 32, 48,
                    16, 4, 16, 2, 32, 32, 8, 8, 7),
}


def get_preset(name):
    return copy.deepcopy(PRESETS[name])


def set_path(cfg, dotted, value):
    """`--set a.b.c=value` override; value parsed as JSON when possible."""
    try:
        v = json.loads(value)
    except json.JSONDecodeError:
        v = value
    keys = dotted.split(".")
    d = cfg
    for k in keys[:-1]:
        d = d[k]
    if keys[-1] not in d:
        raise KeyError(f"unknown config key {dotted}")
    d[keys[-1]] = v


def validate(cfg):
    t = cfg["transformer"]
    D = t["num_attention_heads"] * t["attention_head_dim"]
    assert t["cross_attention_dim"] == D, "cross_attention_dim must equal D (caption_projection emits D)"
    assert t["patch_size"] == 1 and t["patch_size_t"] == 1
    assert cfg["action_expert"]["num_layers"] == t["num_layers"], "one action block per video block"
    r = cfg["resampler"]
    assert r["hidden_size"] % r["num_heads"] == 0
    assert t["attention_head_dim"] % 2 == 0
    return cfg


def model_dim(cfg):
    t = cfg["transformer"]
    return t["num_attention_heads"] * t["attention_head_dim"]


def num_grid(cfg):
    gh, gw = cfg["resampler"]["grid_size"]
    return gh * gw

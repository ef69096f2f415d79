#!/usr/bin/env python
"""Generate SG-WAM head / world-action-model goldens from randomly initialized reference
modules (weights_tool/python/sgwam_ref). Contract: docs/sgwam_heads.md.

    /work/venv/bin/python weights_tool/python/gen_sgwam_heads.py \
        --out kernels_tests/golden/sgwam --preset tiny

Writes <out>/<case>/{config.json, model.safetensors, golden.safetensors} for the cases
resampler_fusion, wam_tiny, sampler_tiny (sampler_tiny has no model.safetensors: it uses
the identical wam_tiny weights, path in config.json "golden"."weights", relative to the
case directory). Every parameter is re-randomized (seeded),
weights are stored in --weights-dtype (bf16 default; the values are bf16-exact, and the
golden was computed in float32 from exactly those values). Goldens are float32.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

from sgwam_ref.config import get_preset, set_path, validate  # noqa: E402
from sgwam_ref.fusion import SGWAMHeads  # noqa: E402
from sgwam_ref.init import randomize_  # noqa: E402
from sgwam_ref.sampler import sample_actions_fast  # noqa: E402
from sgwam_ref.wam import SGWAM  # noqa: E402

CASES = ("resampler_fusion", "wam_tiny", "sampler_tiny")


def save_case(out, case, cfg, weights, golden, wdtype, info):
    """weights=None: the case reuses another case's weights, named by info["weights"]."""
    d = os.path.join(out, case)
    os.makedirs(d, exist_ok=True)
    cfg = json.loads(json.dumps(cfg))
    info = {"weights": "model.safetensors"} | info if weights is not None else info
    cfg["golden"] = info
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2, sort_keys=False)
        f.write("\n")
    mpath = os.path.join(d, "model.safetensors")
    if weights is not None:
        w = {k: v.detach().to(wdtype).contiguous() for k, v in sorted(weights.items())}
        save_file(w, mpath, metadata={"format": "pt"})
    elif os.path.exists(mpath):
        os.remove(mpath)
    g = {k: v.detach().to(torch.float32).contiguous() for k, v in sorted(golden.items())}
    save_file(g, os.path.join(d, "golden.safetensors"), metadata={"format": "pt"})
    sizes = {f: os.path.getsize(os.path.join(d, f)) for f in sorted(os.listdir(d))}
    print(case, sizes)


def rnd(gen, *shape, scale=1.0):
    return torch.randn(*shape, generator=gen) * scale


@torch.no_grad()
def case_resampler_fusion(cfg, seed, out, wdtype, V=2, n_img=12):
    heads = SGWAMHeads(cfg).eval()
    randomize_(heads, seed + 11, round_bf16=(wdtype == torch.bfloat16))
    p = cfg["planner"]
    K, Q, hid = p["num_keyframes"], p["num_query_tokens"], p["hidden_size"]
    g = torch.Generator().manual_seed(seed + 12)
    E = rnd(g, V, n_img, hid)
    qs = rnd(g, V, K, 3 * Q, hid)
    f_tg, f_spa, z = heads(E, qs)
    gold = {"image_states": E, "query_states": qs, "F_tg": f_tg, "F_spa": f_spa, "Z": z,
            "fusion_pe": heads.pe(K)}
    # per-layer resampler states (debug aids), [V, K, P, d_r]
    for m, r in (("tg", heads.resampler_tg), ("spa", heads.resampler_spa)):
        Qd = {n: qs[:, :, i * Q:(i + 1) * Q].reshape(V * K, Q, -1) for i, n in enumerate(p["query_order"])}
        Ek = E[:, None].expand(-1, K, -1, -1).reshape(V * K, n_img, -1)
        mem = r.mem_proj(torch.cat([Ek, Qd["base"], Qd[m]], dim=1))
        x = r.queries[None].expand(V * K, -1, -1)
        for i, layer in enumerate(r.layers):
            x = layer(x, mem)
            gold[f"resampler_{m}.layer{i}"] = x.reshape(V, K, *x.shape[1:])
    weights = {"sgwam." + k: v for k, v in heads.state_dict().items()}
    info = {"case": "resampler_fusion", "views": V, "num_image_tokens": n_img,
            "inputs": ["image_states", "query_states"],
            "outputs": ["F_tg", "F_spa", "Z", "fusion_pe", "resampler_{tg,spa}.layer{i}"]}
    save_case(out, "resampler_fusion", cfg, weights, gold, wdtype, info)


def wam_model(cfg, seed, wdtype):
    m = SGWAM(cfg).eval()
    randomize_(m, seed + 21, round_bf16=(wdtype == torch.bfloat16))
    return m


def video_inputs(cfg, g, V, F, Hh, Ww, L, n_pad, nz):
    t = cfg["transformer"]
    D = t["num_attention_heads"] * t["attention_head_dim"]
    a = cfg["action_expert"]
    mask = torch.ones(1, L)
    mask[0, L - n_pad:] = 0.0
    return {
        "video_latents": rnd(g, V, F * Hh * Ww, t["in_channels"]),
        "text_embeds": rnd(g, 1, L, t["caption_channels"]),
        "text_mask": mask,
        "guidance": rnd(g, 1, nz, D),
        "state": rnd(g, 1, a["state_dim"]),
    }


@torch.no_grad()
def case_wam(cfg, seed, out, wdtype, F=2, Hh=3, Ww=4, L=8, n_pad=3):
    m = wam_model(cfg, seed, wdtype)
    a, p = cfg["action_expert"], cfg["planner"]
    P = cfg["resampler"]["grid_size"][0] * cfg["resampler"]["grid_size"][1]
    g = torch.Generator().manual_seed(seed + 22)
    x = video_inputs(cfg, g, 1, F, Hh, Ww, L, n_pad, p["num_keyframes"] * P)
    x["actions"] = rnd(g, 1, a["action_horizon"], a["action_dim"])
    # frame 0 = clean conditioning (t=0), later frames noisy at sigma=0.6; action tau=0.35
    sig = torch.tensor([0.0] + [0.6] * (F - 1)).repeat_interleave(Hh * Ww)
    x["video_timestep"] = (sig * 1000.0)[None]
    x["action_timestep"] = torch.tensor([0.35 * 1000.0])
    gold = dict(x)
    kw = dict(num_frames=F, height=Hh, width=Ww)
    for tag, guid in (("guided", x["guidance"]), ("unguided", None)):
        o = m(**(x | {"guidance": guid}), **kw)
        gold[f"video_sample_{tag}"] = o["sample"]
        gold[f"action_velocity_{tag}"] = o["action_velocity"]
        cache = m.video_kv_cache(x["video_latents"], x["video_timestep"], x["text_embeds"], x["text_mask"],
                                 guid, **kw)
        for i, (k, v) in enumerate(cache):
            gold[f"kv_cache_{tag}.k.{i}"] = k
            gold[f"kv_cache_{tag}.v.{i}"] = v
        fast = m.action_velocity(cache, x["state"], x["actions"], x["action_timestep"])
        assert (fast - o["action_velocity"]).abs().max() < 1e-5
    info = {"case": "wam_tiny", "views": 1, "num_frames": F, "height": Hh, "width": Ww,
            "text_len": L, "timestep_scale": "timesteps are stored multiplied by 1000",
            "inputs": ["video_latents", "video_timestep", "text_embeds", "text_mask", "guidance",
                       "state", "actions", "action_timestep"],
            "outputs": ["video_sample_{guided,unguided}", "action_velocity_{guided,unguided}",
                        "kv_cache_{guided,unguided}.{k,v}.{i}"]}
    save_case(out, "wam_tiny", cfg, m.flat_state_dict(), gold, wdtype, info)


@torch.no_grad()
def case_sampler(cfg, seed, out, wdtype, V=2, Hh=3, Ww=4, L=8, n_pad=2, steps=4, w=2.0):
    cfg = json.loads(json.dumps(cfg))
    cfg["sampler"]["num_steps"] = steps
    cfg["sampler"]["guidance_scale"] = w
    m = wam_model(cfg, seed, wdtype)
    a, p = cfg["action_expert"], cfg["planner"]
    P = cfg["resampler"]["grid_size"][0] * cfg["resampler"]["grid_size"][1]
    g = torch.Generator().manual_seed(seed + 32)
    x = video_inputs(cfg, g, V, 1, Hh, Ww, L, n_pad, V * p["num_keyframes"] * P)
    noise = rnd(g, 1, a["action_horizon"], a["action_dim"])
    o = sample_actions_fast(m, x["video_latents"], x["text_embeds"], x["text_mask"], x["guidance"],
                            x["state"], noise, 1, Hh, Ww, steps, cfg["sampler"]["action_shift"], w)
    gold = {"cond_latents": x["video_latents"], "text_embeds": x["text_embeds"], "text_mask": x["text_mask"],
            "guidance": x["guidance"], "state": x["state"], "noise": noise}
    gold.update(o)
    # same config (minus the sampler section) and seed as wam_tiny -> identical weights: reuse its file
    info = {"weights": "../wam_tiny/model.safetensors", "case": "sampler_tiny", "mode": "fast", "views": V, "num_frames": 1, "height": Hh, "width": Ww,
            "text_len": L, "num_steps": steps, "action_shift": cfg["sampler"]["action_shift"],
            "guidance_scale": w,
            "inputs": ["cond_latents", "text_embeds", "text_mask", "guidance", "state", "noise"],
            "outputs": ["actions", "sigmas", "trajectory", "velocity", "velocity_guided",
                        "velocity_unguided"]}
    wpath = os.path.join(out, "wam_tiny", "model.safetensors")
    ref = load_file(wpath) if os.path.exists(wpath) else {}
    mine = m.flat_state_dict()
    ok = set(ref) == set(mine) and all(torch.equal(ref[k].float(), mine[k].to(wdtype).float()) for k in mine)
    if not ok:
        raise SystemExit(f"sampler_tiny reuses {wpath}: generate wam_tiny with the same config/seed first")
    save_case(out, "sampler_tiny", cfg, None, gold, wdtype, info)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="kernels_tests/golden/sgwam")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "sgwam-2b"])
    ap.add_argument("--config", help="JSON config file (replaces --preset)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field, dotted path, e.g. resampler.hidden_size=32")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights-dtype", default="bf16", choices=["bf16", "f32"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.config:
        with open(args.config) as f:
            cfg = json.load(f)
        cfg.pop("golden", None)
    else:
        cfg = get_preset(args.preset)
    for s in args.set:
        k, v = s.split("=", 1)
        set_path(cfg, k, v)
    validate(cfg)
    wdtype = torch.bfloat16 if args.weights_dtype == "bf16" else torch.float32
    for c in args.cases.split(","):
        {"resampler_fusion": case_resampler_fusion, "wam_tiny": case_wam,
         "sampler_tiny": case_sampler}[c](cfg, args.seed, args.out, wdtype)


if __name__ == "__main__":
    main()

"""Self-tests of the SG-WAM reference. Run:  python weights_tool/python/sgwam_ref/test_ref.py"""

import copy
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

torch.set_num_threads(1)

from sgwam_ref.config import get_preset, validate  # noqa: E402
from sgwam_ref.fusion import SGWAMHeads, fusion_pe  # noqa: E402
from sgwam_ref.init import randomize_  # noqa: E402
from sgwam_ref.sampler import pack_latents, sample_actions_fast, sample_joint, shifted_schedule, unpack_latents  # noqa: E402
from sgwam_ref.wam import SGWAM, action_rope, attend  # noqa: E402


def maxdiff(a, b):
    return (a - b).abs().max().item()


def make_inputs(cfg, V=1, F=2, Hh=3, Ww=4, seed=0, video_t=(0.0, 0.6), action_t=0.4):
    g = torch.Generator().manual_seed(seed)
    t = cfg["transformer"]
    a = cfg["action_expert"]
    D = t["num_attention_heads"] * t["attention_head_dim"]
    N = F * Hh * Ww
    L = 6
    vt = torch.tensor([video_t[min(f, len(video_t) - 1)] for f in range(F) for _ in range(Hh * Ww)])
    return dict(
        video_latents=torch.randn(V, N, t["in_channels"], generator=g),
        video_timestep=(vt * 1000.0)[None].expand(V, -1).contiguous(),
        text_embeds=torch.randn(1, L, t["caption_channels"], generator=g),
        text_mask=torch.tensor([[1.0, 1, 1, 1, 0, 0]]),
        guidance=torch.randn(1, 2 * 16, D, generator=g),
        state=torch.randn(1, a["state_dim"], generator=g),
        actions=torch.randn(1, a["action_horizon"], a["action_dim"], generator=g),
        action_timestep=torch.tensor([action_t * 1000.0]),
        num_frames=F, height=Hh, width=Ww,
    )


def tiny_model(seed=1):
    cfg = validate(get_preset("tiny"))
    m = SGWAM(cfg).eval()
    randomize_(m, seed)
    return cfg, m


@torch.no_grad()
def test_video_equals_upstream_ltx():
    """Guidance dropped, the video stream must be exactly diffusers' LTXVideoTransformer3DModel."""
    cfg, m = tiny_model()
    x = make_inputs(cfg)
    out = m(**x | {"guidance": None})["sample"]
    ref = m.transformer(hidden_states=x["video_latents"], encoder_hidden_states=x["text_embeds"],
                        timestep=x["video_timestep"], encoder_attention_mask=x["text_mask"],
                        num_frames=x["num_frames"], height=x["height"], width=x["width"],
                        rope_interpolation_scale=m.rope_interpolation_scale).sample
    d = maxdiff(out, ref)
    assert d < 1e-5, d


@torch.no_grad()
def test_fast_cache_equals_joint():
    cfg, m = tiny_model()
    for V, F, vt in ((1, 2, (0.0, 0.6)), (2, 1, (0.0,)), (1, 1, (0.0,))):
        x = make_inputs(cfg, V=V, F=F, video_t=vt)
        for guid in (x["guidance"], None):
            full = m(**x | {"guidance": guid})["action_velocity"]
            cache = m.video_kv_cache(x["video_latents"], x["video_timestep"], x["text_embeds"],
                                     x["text_mask"], guid, x["num_frames"], x["height"], x["width"])
            fast = m.action_velocity(cache, x["state"], x["actions"], x["action_timestep"])
            d = maxdiff(full, fast)
            assert d < 1e-5, (V, F, d)
            assert full.abs().max() > 1e-2


@torch.no_grad()
def test_video_independent_of_actions():
    cfg, m = tiny_model()
    x = make_inputs(cfg)
    y = dict(x)
    y["state"] = x["state"] * 3 + 1
    y["actions"] = -x["actions"]
    y["action_timestep"] = torch.tensor([900.0])
    o1, o2 = m(**x), m(**y)
    assert torch.equal(o1["sample"], o2["sample"])
    assert maxdiff(o1["action_velocity"], o2["action_velocity"]) > 1e-3


@torch.no_grad()
def test_guidance_dropped_equals_zeroed_branch():
    cfg, m = tiny_model()
    x = make_inputs(cfg)
    dropped = m(**x | {"guidance": None})
    guided = m(**x)
    m0 = copy.deepcopy(m)
    for blk in m0.transformer.transformer_blocks:
        blk.attn_guid.to_out[0].weight.zero_()
        blk.attn_guid.to_out[0].bias.zero_()
    zeroed = m0(**x)
    for k in ("sample", "action_velocity"):
        assert maxdiff(dropped[k], zeroed[k]) < 1e-6, k
        assert maxdiff(dropped[k], guided[k]) > 1e-3, k  # the branch does something


@torch.no_grad()
def test_action_depends_on_video():
    cfg, m = tiny_model()
    x = make_inputs(cfg)
    y = dict(x)
    y["video_latents"] = x["video_latents"] + 0.5
    assert maxdiff(m(**x)["action_velocity"], m(**y)["action_velocity"]) > 1e-3


def test_action_rope_is_standard_per_head_rope():
    heads, hd, T = 2, 8, 5
    cos, sin = action_rope(T, heads, hd, 10000.0)
    q = torch.randn(1, T, heads * hd)
    from diffusers.models.transformers.transformer_ltx import apply_rotary_emb
    r = apply_rotary_emb(q, (cos, sin)).view(1, T, heads, hd)
    qh = q.view(1, T, heads, hd)
    for p in range(T):
        for j in range(hd // 2):
            a = p * 10000.0 ** (-2 * j / hd)
            x0, x1 = qh[0, p, :, 2 * j], qh[0, p, :, 2 * j + 1]
            assert torch.allclose(r[0, p, :, 2 * j], x0 * math.cos(a) - x1 * math.sin(a), atol=1e-5)
            assert torch.allclose(r[0, p, :, 2 * j + 1], x1 * math.cos(a) + x0 * math.sin(a), atol=1e-5)


@torch.no_grad()
def test_resampler_matches_torch_mha():
    cfg = validate(get_preset("tiny"))
    h = SGWAMHeads(cfg).eval()
    randomize_(h, 3)
    r = h.resampler_tg
    d = cfg["resampler"]["hidden_size"]
    nh = cfg["resampler"]["num_heads"]
    mem = torch.randn(2, 11, d)
    x = torch.randn(2, 16, d)
    mha = torch.nn.MultiheadAttention(d, nh, batch_first=True)
    a = r.layers[0].attn
    mha.in_proj_weight.copy_(torch.cat([a.q_proj.weight, a.k_proj.weight, a.v_proj.weight]))
    mha.in_proj_bias.copy_(torch.cat([a.q_proj.bias, a.k_proj.bias, a.v_proj.bias]))
    mha.out_proj.weight.copy_(a.o_proj.weight)
    mha.out_proj.bias.copy_(a.o_proj.bias)
    assert maxdiff(a(x, mem), mha(x, mem, mem, need_weights=False)[0]) < 1e-5
    # memory order is irrelevant (no positional encoding in the resampler)
    E = torch.randn(1, 12, cfg["planner"]["hidden_size"])
    qb = torch.randn(1, 32, cfg["planner"]["hidden_size"])
    qm = torch.randn(1, 32, cfg["planner"]["hidden_size"])
    f1 = r(E, qb, qm)
    f2 = r(E.flip(1), qm, qb)
    assert maxdiff(f1, f2) < 1e-5


@torch.no_grad()
def test_fusion_layout():
    cfg = validate(get_preset("tiny"))
    h = SGWAMHeads(cfg).eval()
    randomize_(h, 4)
    V, K, Q, hid = 2, 2, 32, cfg["planner"]["hidden_size"]
    E = torch.randn(V, 12, hid)
    qs = torch.randn(V, K, 3 * Q, hid)
    f_tg, f_spa, z = h(E, qs)
    P = 16
    assert z.shape == (1, V * K * P, 64)
    pe = fusion_pe(K, 4, 4, 64)
    # token (v=1, k=1, r=2, c=3)
    v, k, r_, c = 1, 1, 2, 3
    p = r_ * 4 + c
    zi = z[0, (v * K + k) * P + p]
    exp = (h.fusion.proj_tg(f_tg[v, k, p]) + torch.sigmoid(h.fusion.gate) * h.fusion.proj_spa(f_spa[v, k, p])
           + pe[k * P + p])
    assert maxdiff(zi, exp) < 1e-5
    # PE channel layout: h = 10 freqs per axis, [sin|cos] per axis, 4 zero channels at the end
    row = pe[k * P + p]
    assert abs(row[0].item() - math.sin(1.0)) < 1e-6 and abs(row[10].item() - math.cos(1.0)) < 1e-6
    assert abs(row[20].item() - math.sin(2.0)) < 1e-6 and abs(row[40].item() - math.sin(3.0)) < 1e-6
    assert abs(row[41].item() - math.sin(3.0 * 10000 ** (-0.1))) < 1e-6
    assert torch.equal(row[60:], torch.zeros(4))
    # branch m reads [E ; base ; m] of its own keyframe copy
    k1 = h.resampler_spa(E[1:2], qs[1:2, 0, :Q], qs[1:2, 0, 2 * Q:])
    assert maxdiff(k1[0], f_spa[1, 0]) < 1e-5


@torch.no_grad()
def test_sampler():
    s = shifted_schedule(4, 5.0)
    assert s[0] == 1.0 and s[-1] == 0.0 and torch.all(s[1:] < s[:-1])
    assert abs(s[1].item() - 5 * 0.75 / (1 + 4 * 0.75)) < 1e-7
    cfg, m = tiny_model()
    x = make_inputs(cfg, F=1, video_t=(0.0,))
    noise = x["actions"]
    args = (m, x["video_latents"], x["text_embeds"], x["text_mask"], x["guidance"], x["state"], noise,
            1, x["height"], x["width"], 4, 5.0)
    o1 = sample_actions_fast(*args, 1.0)
    o2 = sample_actions_fast(*args, 2.0)
    assert "velocity_unguided" not in o1
    assert torch.equal(o1["velocity_guided"][0], o2["velocity_guided"][0])
    v = o2["velocity_unguided"][0] + 2.0 * (o2["velocity_guided"][0] - o2["velocity_unguided"][0])
    assert maxdiff(v, o2["velocity"][0]) < 1e-6
    # manual Euler step 0 against the full joint forward at t=0 video tokens
    t0 = torch.zeros_like(x["video_timestep"])
    vc = m(**x | {"video_timestep": t0, "action_timestep": torch.tensor([1000.0]), "actions": noise})
    assert maxdiff(vc["action_velocity"], o2["velocity_guided"][0]) < 1e-5
    a1 = noise + (s[1] - s[0]) * o2["velocity"][0]
    assert maxdiff(a1, o2["trajectory"][1]) < 1e-6


LTX_SCHEDULER = {
    "_class_name": "FlowMatchEulerDiscreteScheduler", "num_train_timesteps": 1000, "shift": 1.0,
    "use_dynamic_shifting": True, "base_shift": 0.95, "max_shift": 2.05, "base_image_seq_len": 1024,
    "max_image_seq_len": 4096, "shift_terminal": 0.1, "invert_sigmas": False, "use_karras_sigmas": False,
    "use_exponential_sigmas": False, "use_beta_sigmas": False, "time_shift_type": "exponential",
}


@torch.no_grad()
def test_joint_sampler():
    cfg, m = tiny_model()
    V, F, Hh, Ww, steps = 2, 2, 3, 4, 3
    x = make_inputs(cfg, V=V, F=1, Hh=Hh, Ww=Ww, video_t=(0.0,))
    g = torch.Generator().manual_seed(3)
    C = cfg["transformer"]["in_channels"]
    cond = x["video_latents"]
    vnoise = torch.randn(V, C, F, Hh, Ww, generator=g)
    z = pack_latents(vnoise)
    assert torch.equal(unpack_latents(z, F, Hh, Ww), vnoise)
    assert torch.equal(z[0, Hh * Ww + 5], vnoise[0, :, 1, 5 // Ww, 5 % Ww])  # (f, h, w) order, channels last

    def run(w, anoise):
        return sample_joint(m, LTX_SCHEDULER, cond, x["text_embeds"], x["text_mask"], x["guidance"], x["state"],
                            vnoise, anoise, F, Hh, Ww, steps, 5.0, w)

    o1, o2 = run(1.0, x["actions"]), run(2.0, x["actions"])
    n0 = Hh * Ww
    for o in (o1, o2):
        assert torch.equal(o["video_latents"][:, :n0], cond)  # the conditioning frame stays clean
        assert o["video_sigmas"][0] == 1.0 and o["video_sigmas"][-1] == 0.0
        assert abs(o["video_sigmas"][-2].item() - 0.1) < 1e-6  # terminal stretch
    assert maxdiff(o1["actions"], o2["actions"]) > 1e-3 and maxdiff(o1["video_latents"], o2["video_latents"]) > 1e-3
    # the video never depends on the actions
    o3 = run(2.0, -x["actions"] * 2)
    assert torch.equal(o3["video_latents"], o2["video_latents"])
    assert maxdiff(o3["actions"], o2["actions"]) > 1e-3
    # step 0 by hand: per-token timesteps (0 on frame 0), the joint forward, CFG, Euler on each schedule
    lat0 = o2["video_trajectory"][0]
    assert torch.equal(lat0[:, n0:], z[:, n0:])
    sv, sa = o2["video_sigmas"], o2["action_sigmas"]
    ts = torch.cat([torch.zeros(n0), torch.full((lat0.shape[1] - n0,), sv[0].item() * 1000.0)])[None].expand(V, -1)
    args = dict(video_latents=lat0, video_timestep=ts, text_embeds=x["text_embeds"], text_mask=x["text_mask"],
                state=x["state"], actions=x["actions"], action_timestep=(sa[0] * 1000.0).reshape(1),
                num_frames=F, height=Hh, width=Ww)
    c, u = m(**args, guidance=x["guidance"]), m(**args, guidance=None)
    vv = u["sample"] + 2.0 * (c["sample"] - u["sample"])
    va = u["action_velocity"] + 2.0 * (c["action_velocity"] - u["action_velocity"])
    assert maxdiff(lat0[:, n0:] + (sv[1] - sv[0]) * vv[:, n0:], o2["video_trajectory"][1][:, n0:]) < 1e-5
    assert maxdiff(x["actions"] + (sa[1] - sa[0]) * va, o2["action_trajectory"][1]) < 1e-5


GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "kernels_tests", "golden", "sgwam")


@torch.no_grad()
def test_goldens_strict_reload():
    """The committed weight files load strictly (no missing / extra names) and reproduce the goldens."""
    import json
    from safetensors.torch import load_file
    if not os.path.isdir(GOLDEN):
        print("  (no goldens, skipped)")
        return
    d = os.path.join(GOLDEN, "wam_tiny")
    cfg = json.load(open(os.path.join(d, "config.json")))
    m = SGWAM(cfg).eval()
    m.load_flat_state_dict({k: v.float() for k, v in load_file(os.path.join(d, "model.safetensors")).items()})
    G = load_file(os.path.join(d, "golden.safetensors"))
    gi = cfg["golden"]
    x = {k: G[k] for k in ("video_latents", "video_timestep", "text_embeds", "text_mask", "guidance", "state",
                           "actions", "action_timestep")}
    o = m(**x, num_frames=gi["num_frames"], height=gi["height"], width=gi["width"])
    assert maxdiff(o["sample"], G["video_sample_guided"]) < 1e-5
    assert maxdiff(o["action_velocity"], G["action_velocity_guided"]) < 1e-5
    d = os.path.join(GOLDEN, "resampler_fusion")
    cfg = json.load(open(os.path.join(d, "config.json")))
    h = SGWAMHeads(cfg).eval()
    sd = load_file(os.path.join(d, "model.safetensors"))
    assert all(k.startswith("sgwam.") for k in sd)
    h.load_state_dict({k[len("sgwam."):]: v.float() for k, v in sd.items()}, strict=True)
    G = load_file(os.path.join(d, "golden.safetensors"))
    _, _, z = h(G["image_states"], G["query_states"])
    assert maxdiff(z, G["Z"]) < 1e-5


def test_doc_impl_matches_goldens():
    """docs/sgwam_heads.md, implemented independently in NumPy, reproduces every golden."""
    if not os.path.isdir(GOLDEN):
        print("  (no goldens, skipped)")
        return
    from sgwam_ref import doc_impl
    doc_impl.main(GOLDEN)


if __name__ == "__main__":
    tests = [v for k, v in sorted(globals().items()) if k.startswith("test_") and callable(v)]
    for t in tests:
        t()
        print("ok", t.__name__)
    print(f"all {len(tests)} tests passed")

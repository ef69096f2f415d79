#!/usr/bin/env python3
"""LTX-Video flow-match schedule, computed two ways and cross-checked:

1. the actual diffusers `FlowMatchEulerDiscreteScheduler` built from a
   scheduler_config dict (default: LTX-Video 0.9.0/0.9.1 `scheduler_config.json`),
   with `set_timesteps(sigmas=linspace(1, 1/N, N), mu=calculate_shift(N_tok, ...))`
   exactly as `LTXPipeline` / `LTXImageToVideoPipeline` call it;
2. `ltx_sigmas()` below, a plain float32 numpy restatement (the formula in
   docs/golden/schedule.md).

Writes a JSON golden (default kernels_tests/golden/schedule/ltx_sigmas.json).
Examples:
  python ltx_schedule.py
  python ltx_schedule.py --steps 10,20 --num-tokens 512,704 --out /tmp/s.json
  python ltx_schedule.py --scheduler-config path/to/scheduler_config.json --print 10 704
"""
import argparse
import json
import math
import os

import numpy as np

# LTX-Video scheduler/scheduler_config.json (0.9.0 / 0.9.1; scripts/convert_ltx_to_diffusers.py)
LTX_SCHEDULER_CONFIG = {
    "num_train_timesteps": 1000,
    "shift": 1.0,
    "use_dynamic_shifting": True,
    "base_shift": 0.95,
    "max_shift": 2.05,
    "base_image_seq_len": 1024,
    "max_image_seq_len": 4096,
    "shift_terminal": 0.1,
    "invert_sigmas": False,
    "use_karras_sigmas": False,
    "use_exponential_sigmas": False,
    "use_beta_sigmas": False,
    "time_shift_type": "exponential",
}


def calculate_shift(n_tok, base_seq_len=256, max_seq_len=4096, base_shift=0.5, max_shift=1.15):
    """diffusers.pipelines.ltx.pipeline_ltx.calculate_shift (python float64, no clamping)."""
    m = (max_shift - base_shift) / (max_seq_len - base_seq_len)
    b = base_shift - m * base_seq_len
    return n_tok * m + b


def pipeline_mu(cfg, n_tok):
    # LTXPipeline reads these with the *diffusers defaults* as fallbacks
    return calculate_shift(n_tok, cfg.get("base_image_seq_len", 256), cfg.get("max_image_seq_len", 4096),
                           cfg.get("base_shift", 0.5), cfg.get("max_shift", 1.15))


def ltx_sigmas(cfg, num_steps, n_tok):
    """Plain restatement. Returns (sigmas[N+1] f32 incl. trailing 0, timesteps[N] f32, mu)."""
    f32 = np.float32
    s = np.linspace(1.0, 1.0 / num_steps, num_steps).astype(f32)  # float64 linspace, then f32
    mu = None
    if cfg.get("use_dynamic_shifting", False):
        mu = pipeline_mu(cfg, n_tok)
        if cfg.get("time_shift_type", "exponential") == "exponential":
            e = math.exp(mu)  # python float64 scalar, applied to an f32 array -> f32 math
            s = (f32(e) / (f32(e) + (f32(1) / s - f32(1)))).astype(f32)
        else:
            s = (f32(mu) / (f32(mu) + (f32(1) / s - f32(1)))).astype(f32)
    else:
        sh = f32(cfg.get("shift", 1.0))
        s = (sh * s / (f32(1) + (sh - f32(1)) * s)).astype(f32)
    term = cfg.get("shift_terminal")
    if term:
        one_minus = (f32(1) - s).astype(f32)
        scale = one_minus[-1] / f32(1 - term)
        s = (f32(1) - one_minus / scale).astype(f32)
    n_train = cfg.get("num_train_timesteps", 1000)
    timesteps = (s * f32(n_train)).astype(f32)
    return np.concatenate([s, np.zeros(1, f32)]), timesteps, mu


def diffusers_sigmas(cfg, num_steps, n_tok):
    import torch
    from diffusers import FlowMatchEulerDiscreteScheduler

    sch = FlowMatchEulerDiscreteScheduler.from_config(cfg)
    mu = pipeline_mu(cfg, n_tok) if sch.config.use_dynamic_shifting else None
    sigmas = np.linspace(1.0, 1 / num_steps, num_steps)  # exactly LTXPipeline.__call__
    sch.set_timesteps(num_steps, device="cpu", sigmas=sigmas, mu=mu)
    return sch.sigmas.to(torch.float32).numpy(), sch.timesteps.to(torch.float32).numpy(), mu


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    here = os.path.dirname(os.path.abspath(__file__))
    p.add_argument("--out", default=os.path.join(here, "..", "..", "kernels_tests", "golden", "schedule",
                                                 "ltx_sigmas.json"))
    p.add_argument("--scheduler-config", default=None, help="scheduler_config.json (default: LTX 0.9.1)")
    p.add_argument("--steps", default="2,3,10,20,40",
                   help="N=1 is degenerate: diffusers returns NaN (0/0 in the terminal stretch)")
    p.add_argument("--num-tokens", default="30,512,704,1024,4096,8192",
                   help="N_tok = F' * H' * W' (after patchify); pairs = all combinations")
    p.add_argument("--static-shift", default="5.0", help="also emit static-shift schedules (actions), comma list")
    p.add_argument("--print", nargs=2, type=int, metavar=("N", "N_TOK"), default=None,
                   help="just print one schedule and exit")
    return p.parse_args()


def main():
    a = parse_args()
    cfg = dict(LTX_SCHEDULER_CONFIG)
    if a.scheduler_config:
        with open(a.scheduler_config) as f:
            cfg = {k: v for k, v in json.load(f).items() if not k.startswith("_")}
    if a.print:
        s, t, mu = diffusers_sigmas(cfg, *a.print)
        print(json.dumps({"mu": mu, "sigmas": s.tolist(), "timesteps": t.tolist()}, indent=1))
        return
    cases = []
    for n in [int(x) for x in a.steps.split(",")]:
        for ntok in [int(x) for x in a.num_tokens.split(",")]:
            s, t, mu = diffusers_sigmas(cfg, n, ntok)
            s2, t2, mu2 = ltx_sigmas(cfg, n, ntok)
            finite = bool(np.isfinite(s).all())
            if finite:
                assert np.allclose(s, s2, rtol=0, atol=2e-7), (n, ntok, s, s2)
                assert np.allclose(t, t2, rtol=0, atol=2e-4), (n, ntok, t, t2)
            cases.append({
                "num_steps": n, "num_tokens": ntok, "mu": mu,
                "sigmas": [float(x) for x in s], "timesteps": [float(x) for x in t],
                "finite": finite,
            })
    static = []
    for sh in [float(x) for x in a.static_shift.split(",") if x]:
        scfg = {"num_train_timesteps": 1000, "shift": sh, "use_dynamic_shifting": False}
        for n in [int(x) for x in a.steps.split(",")]:
            s, t, _ = diffusers_sigmas(scfg, n, 0)
            s2, t2, _ = ltx_sigmas(scfg, n, 0)
            assert np.allclose(s, s2, rtol=0, atol=2e-7), (sh, n, s, s2)
            static.append({"shift": sh, "num_steps": n, "sigmas": [float(x) for x in s],
                           "timesteps": [float(x) for x in t]})
    out = {
        "generator": "weights_tool/python/ltx_schedule.py",
        "scheduler_config": cfg,
        "formula": (
            "s = f32(linspace(1, 1/N, N)); mu = base_shift + (N_tok - base_seq)*(max_shift - base_shift)/"
            "(max_seq - base_seq); s = e^mu / (e^mu + (1/s - 1)); "
            "s = 1 - (1 - s) * (1 - shift_terminal) / (1 - s[-1]); sigmas = [s..., 0]; "
            "timesteps = s * 1000; Euler: x <- x + (sigmas[i+1] - sigmas[i]) * v(x, timesteps[i])"
        ),
        "cases": cases,
        "static_shift_formula": "s = f32(linspace(1, 1/N, N)); s = shift*s/(1 + (shift-1)*s); sigmas = [s..., 0]",
        "static_shift_cases": static,
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {a.out}: {len(cases)} LTX cases, {len(static)} static-shift cases")


if __name__ == "__main__":
    main()

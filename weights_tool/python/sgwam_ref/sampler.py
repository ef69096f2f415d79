"""Flow-matching Euler sampler for the action chunk (SPEC §8), `fast` mode.

    x_tau = (1 - tau) y + tau eps,  model predicts v ~ eps - y
    base_i = linspace(1, 1/N, N)[i]            (float64)
    tau_i  = s*base_i / (1 + (s-1)*base_i),  tau_N = 0   -> cast to float32
    a_0    = noise
    for i in 0..N-1:
        t   = tau_i * 1000                    (float32)
        v_c = action_velocity(cache_guided,   state, a_i, t)
        v_u = action_velocity(cache_unguided, state, a_i, t)   (only if w != 1)
        v   = v_u + w*(v_c - v_u)             (v = v_c when w == 1)
        a_{i+1} = a_i + (tau_{i+1} - tau_i) * v            (float32)

fast mode: both caches come from one video-stream pass each over the clean
conditioning latents at t = 0 for every token; the unguided cache is computed with the
guidance branch dropped (Z absent). Text is the same in both passes.
"""

import torch


def shifted_schedule(num_steps, shift):
    base = torch.linspace(1.0, 1.0 / num_steps, num_steps, dtype=torch.float64)
    tau = shift * base / (1.0 + (shift - 1.0) * base)
    return torch.cat([tau, torch.zeros(1, dtype=torch.float64)]).to(torch.float32)


@torch.no_grad()
def sample_actions_fast(model, cond_latents, text_embeds, text_mask, guidance, state, noise,
                        num_frames, height, width, num_steps, shift, guidance_scale):
    V, N = cond_latents.shape[:2]
    t0 = torch.zeros(V, N, dtype=torch.float32)
    cache_c = model.video_kv_cache(cond_latents, t0, text_embeds, text_mask, guidance,
                                   num_frames, height, width)
    cache_u = None
    if guidance_scale != 1.0:
        cache_u = model.video_kv_cache(cond_latents, t0, text_embeds, text_mask, None,
                                       num_frames, height, width)
    taus = shifted_schedule(num_steps, shift)
    a = noise.clone()
    traj, vel, vel_c, vel_u = [a], [], [], []
    for i in range(num_steps):
        t = (taus[i] * 1000.0).reshape(1)
        v_c = model.action_velocity(cache_c, state, a, t)
        if cache_u is not None:
            v_u = model.action_velocity(cache_u, state, a, t)
            v = v_u + guidance_scale * (v_c - v_u)
            vel_u.append(v_u)
        else:
            v = v_c
        vel_c.append(v_c)
        vel.append(v)
        a = a + (taus[i + 1] - taus[i]) * v
        traj.append(a)
    out = {
        "actions": a,
        "sigmas": taus,
        "trajectory": torch.stack(traj),
        "velocity": torch.stack(vel),
        "velocity_guided": torch.stack(vel_c),
    }
    if vel_u:
        out["velocity_unguided"] = torch.stack(vel_u)
    return out

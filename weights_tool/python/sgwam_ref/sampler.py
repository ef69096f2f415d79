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

joint mode (`sample_joint`, SPEC §8): the future video latents and the action chunk are denoised
together, written after diffusers' `LTXImageToVideoPipeline.__call__` (0.43.0):
    * latents: the clean conditioning latents repeated over the F' latent frames, mixed with the
      noise by a conditioning mask that is 1 on frame 0:  x = init*mask + noise*(1 - mask)
      (`prepare_latents`), packed (f, h, w) -> tokens (`_pack_latents`);
    * video schedule: a `FlowMatchEulerDiscreteScheduler` from the bundle's scheduler config,
      `set_timesteps(sigmas=linspace(1, 1/N, N), mu=calculate_shift(F'*H'*W', ...))`
      (exponential resolution shift, terminal stretch, 0 appended);
    * per-token timesteps: t_video * (1 - mask), so the conditioning tokens sit at t = 0;
    * each step: one model call per CFG branch (guided with Z; unguided with Z dropped, as in
      fast mode); v = v_u + w*(v_c - v_u) for both streams; the video velocity is unpacked,
      frame 0 dropped, `scheduler.step` on frames 1.. and frame 0 put back unchanged;
    * the action chunk steps alongside on its own shifted schedule (the same N):
      a <- a + (tau_a[i+1] - tau_a[i]) * v_a with the action timestep tau_a[i]*1000.
Both streams go through one `SGWAM.forward` per branch (joint attention: actions see every video
key of the current noisy latents; video sees video only).
"""

import numpy as np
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


def pack_latents(latents):
    """[B, C, F, H, W] -> [B, F*H*W, C] in (f, h, w) order (diffusers `_pack_latents`, patch 1)."""
    B, C, F, H, W = latents.shape
    return latents.reshape(B, C, F, 1, H, 1, W, 1).permute(0, 2, 4, 6, 1, 3, 5, 7).flatten(4, 7).flatten(1, 3)


def unpack_latents(latents, num_frames, height, width):
    """[B, F*H*W, C] -> [B, C, F, H, W] (diffusers `_unpack_latents`, patch 1)."""
    B = latents.size(0)
    x = latents.reshape(B, num_frames, height, width, -1, 1, 1, 1)
    return x.permute(0, 4, 1, 5, 2, 6, 3, 7).flatten(6, 7).flatten(4, 5).flatten(2, 3)


def video_scheduler(scheduler_config, num_steps, num_tokens):
    """The LTX video schedule as `LTXImageToVideoPipeline` sets it up: a diffusers
    FlowMatchEulerDiscreteScheduler from `scheduler_config` (the bundle's / checkpoint's
    scheduler_config.json, not the class defaults), sigmas linspace(1, 1/N, N) and the
    resolution-dependent mu of `num_tokens` = F'*H'*W' latent tokens."""
    from diffusers import FlowMatchEulerDiscreteScheduler
    from diffusers.pipelines.ltx.pipeline_ltx_image2video import calculate_shift, retrieve_timesteps

    sched = FlowMatchEulerDiscreteScheduler.from_config(scheduler_config)
    sigmas = np.linspace(1.0, 1 / num_steps, num_steps)
    mu = calculate_shift(
        num_tokens,
        sched.config.get("base_image_seq_len", 256),
        sched.config.get("max_image_seq_len", 4096),
        sched.config.get("base_shift", 0.5),
        sched.config.get("max_shift", 1.15),
    )
    timesteps, n = retrieve_timesteps(sched, num_steps, "cpu", None, sigmas=sigmas, mu=mu)
    assert n == num_steps
    return sched, timesteps


@torch.no_grad()
def sample_joint(model, scheduler_config, cond_latents, text_embeds, text_mask, guidance, state,
                 video_noise, action_noise, num_frames, height, width, num_steps, action_shift,
                 guidance_scale):
    """SG-WAM joint mode for one robot sample of V views.

    cond_latents  [V, H'*W', C]      normalized, packed latents of the conditioning frame
    video_noise   [V, C, F', H', W'] initial noise of the video latents (frame 0 is masked out, as
                                     in diffusers' prepare_latents; only frames 1.. are used)
    action_noise  [1, H, A]          initial actions
    num_frames    F' latent frames (conditioning frame included), height/width H', W'
    Returns the final packed video latents [V, F'*H'*W', C] (frame 0 = cond_latents exactly), the
    actions [1, H, A], both schedules and the per-step trajectories.
    """
    V, n0, C = cond_latents.shape
    assert n0 == height * width and num_frames >= 2
    assert video_noise.shape == (V, C, num_frames, height, width), video_noise.shape
    # prepare_latents: the clean frame repeated over time, kept where the mask is 1 (frame 0).
    init = unpack_latents(cond_latents, 1, height, width).repeat(1, 1, num_frames, 1, 1)
    mask = torch.zeros(V, 1, num_frames, height, width)
    mask[:, :, 0] = 1.0
    latents = pack_latents(init * mask + video_noise * (1 - mask))
    mask = pack_latents(mask).squeeze(-1)  # [V, N]

    sched, timesteps = video_scheduler(scheduler_config, num_steps, num_frames * height * width)
    taus_a = shifted_schedule(num_steps, action_shift)
    a = action_noise.clone()
    traj_v, traj_a = [latents], [a]
    for i, t in enumerate(timesteps):
        timestep = t.expand(V).unsqueeze(-1) * (1 - mask)  # [V, N]: 0 on the conditioning tokens
        t_a = (taus_a[i] * 1000.0).reshape(1)
        args = (latents, timestep, text_embeds, text_mask)
        rest = (state, a, t_a, num_frames, height, width)
        out_c = model(*args, guidance, *rest)
        if guidance_scale != 1.0:
            out_u = model(*args, None, *rest)
            v_vid = out_u["sample"] + guidance_scale * (out_c["sample"] - out_u["sample"])
            v_act = out_u["action_velocity"] + guidance_scale * (out_c["action_velocity"] - out_u["action_velocity"])
        else:
            v_vid, v_act = out_c["sample"], out_c["action_velocity"]
        # video: the scheduler steps the future frames only; the conditioning frame is kept.
        v_vid = unpack_latents(v_vid.float(), num_frames, height, width)[:, :, 1:]
        lat = unpack_latents(latents, num_frames, height, width)
        pred = sched.step(v_vid, t, lat[:, :, 1:], return_dict=False)[0]
        latents = pack_latents(torch.cat([lat[:, :, :1], pred], dim=2))
        # actions: Euler on their own schedule (the same step count).
        a = a + (taus_a[i + 1] - taus_a[i]) * v_act
        traj_v.append(latents)
        traj_a.append(a)
    return {
        "video_latents": latents,
        "actions": a,
        "video_sigmas": sched.sigmas.clone(),
        "action_sigmas": taus_a,
        "video_trajectory": torch.stack(traj_v),
        "action_trajectory": torch.stack(traj_a),
    }


@torch.no_grad()
def decode_video(vae, latents, num_frames, height, width, decode_timestep=0.0, decode_noise_scale=None,
                 generator=None):
    """The final packed latents [B, F'*H'*W', C] -> video [B, 3, 1 + 8(F'-1), 32H', 32W'] in [-1, 1],
    as `LTXImageToVideoPipeline.__call__` decodes them (output_type != "latent"): unpack,
    de-normalize, and when the VAE is timestep-conditioned mix noise z <- (1 - s) z + s eps with
    s = decode_noise_scale (default: decode_timestep) and decode at `decode_timestep`."""
    from diffusers.pipelines.ltx.pipeline_ltx_image2video import LTXImageToVideoPipeline

    z = unpack_latents(latents, num_frames, height, width)
    z = LTXImageToVideoPipeline._denormalize_latents(z, vae.latents_mean, vae.latents_std, vae.config.scaling_factor)
    B = z.shape[0]
    if not vae.config.timestep_conditioning:
        timestep = None
    else:
        noise = torch.randn(z.shape, generator=generator, dtype=z.dtype)
        s = decode_timestep if decode_noise_scale is None else decode_noise_scale
        timestep = torch.tensor([decode_timestep] * B, dtype=z.dtype)
        s = torch.tensor([s] * B, dtype=z.dtype)[:, None, None, None, None]
        z = (1 - s) * z + s * noise
    return vae.decode(z, timestep, return_dict=False)[0]

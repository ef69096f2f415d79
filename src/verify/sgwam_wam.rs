//! `sgwam verify --component sgwam_wam`: SG-WAM's world-action model against the goldens of
//! `weights_tool/python/gen_sgwam_heads.py` (`kernels_tests/golden/sgwam/`).
//!
//! - a `wam_tiny`-style golden (has `video_latents`): for the guided and the unguided pass,
//!   the joint graph (`joint.video_sample_*`, `joint.action_velocity_*`), the fast video-KV graph
//!   (`fast.kv_cache_*.{k,v}.{i}`) and the fast action step on that cache
//!   (`fast.action_velocity_*`);
//! - a `sampler_tiny`-style golden (has `noise`): the reference fast-mode sampler
//!   (`sampler.actions`, `sampler.trajectory.{i}`, `sampler.velocity_{guided,unguided}.{i}`).
//!
//! `checkpoint`: the bundle folder (`config.json` + weights; a golden case's `golden.weights`
//! is honoured). The latent grid comes from the `golden` section of the config.json next to
//! the golden file (or of the checkpoint's).

use std::path::Path;

use crate::backend::Backend;
use crate::bail;
use crate::error::{Error, Result};
use crate::golden::{Golden, Report};
use crate::model::config::read_json;
use crate::model::ltx::VideoGrid;
use crate::model::wam::{
    action_inputs, build_action_step_graph, build_context_kv_graph, build_joint_graph, build_joint_step_graph, build_video_kv_graph,
    load_bundle, names, video_inputs, KvCache, VideoInputs, WamSpec,
};
use crate::policy::fast::FastMode;
use crate::sampler::action_sigmas;
use crate::tensor::Tensors;

fn grid_of(checkpoint: &Path, golden: &Path) -> Result<VideoGrid> {
    let mut cands = vec![];
    if let Some(p) = golden.parent() {
        cands.push(p.join("config.json"));
    }
    cands.push(checkpoint.join("config.json"));
    for c in cands {
        if !c.exists() {
            continue;
        }
        let v = read_json(&c)?;
        if let Some(g) = v.get("golden") {
            let f = |k: &str| {
                g.get(k)
                    .and_then(|x| x.as_u64())
                    .map(|x| x as usize)
                    .ok_or_else(|| Error::Input(format!("{}: golden.{k} missing", c.display())))
            };
            return Ok(VideoGrid::new(f("num_frames")?, f("height")?, f("width")?));
        }
    }
    bail!(
        Input,
        "{}: no config.json with a \"golden\" section (num_frames, height, width) next to it or in the checkpoint",
        golden.display()
    )
}

pub fn verify(checkpoint: &Path, golden: &Path, backend: &dyn Backend, tol: f64) -> Result<Report> {
    let (cfg, weights) = load_bundle(checkpoint)?;
    let g = Golden::open(golden)?;
    let grid = grid_of(checkpoint, golden)?;
    let mut report = Report::new("sgwam_wam", &backend.name(), tol);
    let layers = cfg.transformer.num_layers;
    if g.has("noise") {
        // sampler_tiny: fast mode, CFG.
        let lat = g.f32("cond_latents")?;
        let text = g.f32("text_embeds")?;
        let z = g.f32("guidance")?;
        let info = read_json(&golden.parent().unwrap_or(Path::new(".")).join("config.json")).ok();
        let gnum =
            |k: &str, d: f64| info.as_ref().and_then(|v| v.get("golden")).and_then(|g| g.get(k)).and_then(|x| x.as_f64()).unwrap_or(d);
        let steps = gnum("num_steps", cfg.sampler.num_steps as f64) as usize;
        let shift = gnum("action_shift", cfg.sampler.action_shift);
        let w = gnum("guidance_scale", cfg.sampler.guidance_scale) as f32;
        let spec =
            WamSpec { views: lat.shape[0], grid, text_len: text.shape[1], guidance_tokens: Some(z.shape[1]), per_token_timestep: false };
        let mut s = FastMode::new(backend, &cfg, &weights, &spec, w != 1.0)?;
        let vin = VideoInputs {
            latents: lat,
            timestep: vec![0.0; spec.views],
            text_embeds: text,
            text_mask: g.f32("text_mask")?.into_f32()?,
            guidance: Some(z),
        };
        s.video_pass(&vin)?;
        let sigmas = action_sigmas(steps, shift)?;
        let out = s.sample(backend, g.f32("state")?.f32()?, g.f32("noise")?.into_f32()?, &sigmas, w, true)?.sample;
        // one sample of H × A actions; per step (or per sigma) one such chunk
        let chunk = [1, cfg.action_expert.action_horizon, cfg.action_expert.action_dim];
        let per = |n: usize| [n, chunk[0], chunk[1], chunk[2]];
        report.compare_flat("sampler.actions", &out.x, &chunk, &g.f32("actions")?)?;
        report.compare_flat("sampler.sigmas", &sigmas, &[sigmas.len()], &g.f32("sigmas")?)?;
        report.compare_flat("sampler.trajectory", &out.trajectory.concat(), &per(out.trajectory.len()), &g.f32("trajectory")?)?;
        report.compare_flat("sampler.velocity", &out.velocity.concat(), &per(out.velocity.len()), &g.f32("velocity")?)?;
        report.compare_flat(
            "sampler.velocity_guided",
            &out.velocity_guided.concat(),
            &per(out.velocity_guided.len()),
            &g.f32("velocity_guided")?,
        )?;
        if g.has("velocity_unguided") {
            report.compare_flat(
                "sampler.velocity_unguided",
                &out.velocity_unguided.concat(),
                &per(out.velocity_unguided.len()),
                &g.f32("velocity_unguided")?,
            )?;
        }
        return Ok(report);
    }
    let lat = g.f32("video_latents")?;
    let vt = g.f32("video_timestep")?;
    let text = g.f32("text_embeds")?;
    let (views, n) = (lat.shape[0], lat.shape[1]);
    if grid.tokens() != n {
        bail!(Input, "{}: grid {grid:?} has {} tokens, video_latents has {n}", golden.display(), grid.tokens());
    }
    let per_token = vt.numel() == views * n && vt.numel() != views;
    let state = g.f32("state")?;
    let actions = g.f32("actions")?;
    let at = g.f32("action_timestep")?.into_f32()?;
    for (tag, guided) in [("guided", true), ("unguided", false)] {
        let z = if guided { Some(g.f32("guidance")?) } else { None };
        let spec = WamSpec {
            views,
            grid,
            text_len: text.shape[1],
            guidance_tokens: z.as_ref().map(|z| z.shape[1]),
            per_token_timestep: per_token,
        };
        let vin = VideoInputs {
            latents: lat.clone(),
            timestep: vt.f32()?.to_vec(),
            text_embeds: text.clone(),
            text_mask: g.f32("text_mask")?.into_f32()?,
            guidance: z,
        };
        let vmap = video_inputs(&spec, &vin)?;
        let amap = action_inputs(&state, &actions, &at)?;
        // joint
        let mut ins = vmap.clone();
        ins.extend(amap.clone());
        let joint = backend.compile(&build_joint_graph(&cfg, &weights, &spec, false)?, &weights)?.run(&ins)?;
        report.compare(&format!("joint.video_sample_{tag}"), &joint[names::VIDEO_SAMPLE], &g.f32(&format!("video_sample_{tag}"))?)?;
        report.compare(
            &format!("joint.action_velocity_{tag}"),
            &joint[names::ACTION_VELOCITY],
            &g.f32(&format!("action_velocity_{tag}"))?,
        )?;
        // fast: video K/V, then one action step on the cache
        let mut kv = backend.compile(&build_video_kv_graph(&cfg, &weights, &spec)?, &weights)?.run(&vmap)?;
        let cache = KvCache::from_outputs(&mut kv, layers)?;
        for i in 0..layers {
            report.compare(&format!("fast.kv_cache_{tag}.k.{i}"), &cache.k[i], &g.f32(&format!("kv_cache_{tag}.k.{i}"))?)?;
            report.compare(&format!("fast.kv_cache_{tag}.v.{i}"), &cache.v[i], &g.f32(&format!("kv_cache_{tag}.v.{i}"))?)?;
        }
        let mut sins = amap;
        cache.insert_into(&mut sins);
        let step = backend.compile(&build_action_step_graph(&cfg, &weights, &spec, 1)?, &weights)?.run(&sins)?;
        report.compare(
            &format!("fast.action_velocity_{tag}"),
            &step[names::ACTION_VELOCITY],
            &g.f32(&format!("action_velocity_{tag}"))?,
        )?;
    }
    // joint mode as the policy runs it: the context K/V graph once, then the step graph reading it,
    // with CFG's [guided; unguided] batch in one pass.
    let z = g.f32("guidance")?;
    let spec = WamSpec { views, grid, text_len: text.shape[1], guidance_tokens: Some(z.shape[1]), per_token_timestep: per_token };
    let mut cins = Tensors::new();
    cins.insert(names::TEXT_EMBEDS.into(), text.clone());
    cins.insert(names::GUIDANCE.into(), z.clone());
    let ctx = backend.compile(&build_context_kv_graph(&cfg, &weights, &spec)?, &weights)?.run(&cins)?;
    let vin = VideoInputs {
        latents: lat.clone(),
        timestep: vt.f32()?.to_vec(),
        text_embeds: text.clone(),
        text_mask: g.f32("text_mask")?.into_f32()?,
        guidance: Some(z),
    };
    let mut ins = video_inputs(&spec, &vin)?;
    ins.remove(names::TEXT_EMBEDS);
    ins.remove(names::GUIDANCE);
    ins.extend(action_inputs(&state, &actions, &at)?);
    ins.extend(ctx);
    let out = backend.compile(&build_joint_step_graph(&cfg, &weights, &spec, true)?, &weights)?.run(&ins)?;
    let (vs, av) = (out[names::VIDEO_SAMPLE].f32()?, out[names::ACTION_VELOCITY].f32()?);
    let (hv, ha) = (vs.len() / 2, av.len() / 2);
    // [guided; unguided] along the batch axis: each half has batch 1
    let half = |t: &crate::tensor::Tensor| -> Vec<usize> {
        let mut s = t.shape.clone();
        if let Some(b) = s.first_mut() {
            *b /= 2;
        }
        s
    };
    let (vshape, ashape) = (half(&out[names::VIDEO_SAMPLE]), half(&out[names::ACTION_VELOCITY]));
    for (i, tag) in ["guided", "unguided"].iter().enumerate() {
        report.compare_flat(
            &format!("joint_step.video_sample_{tag}"),
            &vs[i * hv..(i + 1) * hv],
            &vshape,
            &g.f32(&format!("video_sample_{tag}"))?,
        )?;
        report.compare_flat(
            &format!("joint_step.action_velocity_{tag}"),
            &av[i * ha..(i + 1) * ha],
            &ashape,
            &g.f32(&format!("action_velocity_{tag}"))?,
        )?;
    }
    Ok(report)
}

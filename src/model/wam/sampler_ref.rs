//! A small reference driver of SG-WAM's `fast`-mode action sampler (docs/sgwam_heads.md §9):
//! one video-KV pass per cache (guided, and unguided when w ≠ 1), then N flow-matching Euler
//! steps of the action expert with classifier-free guidance. The product sampler lives in
//! `src/sampler.rs`; this one exists to pin the arithmetic against the golden.

use crate::backend::{Backend, Executable};
use crate::bail;
use crate::error::Result;
use crate::tensor::Tensor;
use crate::weights::WeightStore;

use super::{action_inputs, build_action_step_graph, build_video_kv_graph, names, video_inputs, KvCache, VideoInputs, WamConfig, WamSpec};

/// `τ_i = s·b_i / (1 + (s − 1)·b_i)` over `b = linspace(1, 1/N, N)` (f64), then 0 appended,
/// rounded to f32: N + 1 values from 1 down to 0.
pub fn shifted_schedule(num_steps: usize, shift: f64) -> Vec<f32> {
    let n = num_steps.max(1);
    let mut out: Vec<f32> = (0..n)
        .map(|i| {
            // torch.linspace(1, 1/N, N) in f64: the first half up from the start, the rest down from the end.
            let (start, end) = (1.0f64, 1.0 / n as f64);
            let b = if n == 1 {
                start
            } else {
                let step = (end - start) / (n - 1) as f64;
                if i < n / 2 {
                    start + step * i as f64
                } else {
                    end - step * (n - 1 - i) as f64
                }
            };
            (shift * b / (1.0 + (shift - 1.0) * b)) as f32
        })
        .collect();
    out.push(0.0);
    out
}

/// `v_u + w·(v_c − v_u)` (f32), elementwise.
pub fn cfg_combine(v_c: &[f32], v_u: &[f32], w: f32) -> Vec<f32> {
    v_c.iter().zip(v_u).map(|(&c, &u)| u + w * (c - u)).collect()
}

/// What the sampler returns: the final actions `[1, H, A]` and the per-step history.
#[derive(Clone, Debug)]
pub struct SampleOut {
    pub actions: Tensor,
    /// τ_0..τ_N.
    pub sigmas: Vec<f32>,
    /// a_0 (the noise) … a_N, each [1, H, A].
    pub trajectory: Vec<Tensor>,
    /// Per step: the combined, guided and (when w ≠ 1) unguided velocity, each [1, H, A].
    pub velocity: Vec<Tensor>,
    pub velocity_guided: Vec<Tensor>,
    pub velocity_unguided: Vec<Tensor>,
}

/// Compiled fast-mode graphs: the guided (and unguided) video-KV graph and one action-step
/// graph (batch 2 = `[guided; unguided]` when CFG is on).
pub struct FastSampler {
    pub cfg: WamConfig,
    pub spec: WamSpec,
    pub guidance_scale: f32,
    video_guided: Box<dyn Executable>,
    video_unguided: Option<Box<dyn Executable>>,
    step: Box<dyn Executable>,
}

impl FastSampler {
    /// `spec` describes the guided pass (`guidance_tokens` set, or `None` to sample without
    /// guidance at all); with `guidance_scale` ≠ 1 an unguided video graph is compiled too.
    pub fn new(backend: &dyn Backend, cfg: &WamConfig, weights: &WeightStore, spec: &WamSpec, guidance_scale: f32) -> Result<Self> {
        let cfg_on = guidance_scale != 1.0;
        if cfg_on && spec.guidance_tokens.is_none() {
            bail!(Input, "CFG scale {guidance_scale} needs a guided spec (guidance_tokens)");
        }
        let video_guided = backend.compile(&build_video_kv_graph(cfg, weights, spec)?, weights)?;
        let video_unguided = if cfg_on {
            let u = WamSpec { guidance_tokens: None, ..spec.clone() };
            Some(backend.compile(&build_video_kv_graph(cfg, weights, &u)?, weights)?)
        } else {
            None
        };
        let step = backend.compile(&build_action_step_graph(cfg, weights, spec, if cfg_on { 2 } else { 1 })?, weights)?;
        Ok(FastSampler { cfg: cfg.clone(), spec: spec.clone(), guidance_scale, video_guided, video_unguided, step })
    }

    /// The stacked cache the action step reads: `[guided]` or `[guided; unguided]`.
    /// `video.timestep` is overridden with 0 (fast mode: clean conditioning tokens).
    pub fn caches(&mut self, video: &VideoInputs) -> Result<KvCache> {
        let n = if self.spec.per_token_timestep { self.spec.video_keys() } else { self.spec.views };
        let v = VideoInputs { timestep: vec![0.0; n], ..video.clone() };
        let layers = self.cfg.transformer.num_layers;
        let mut out = self.video_guided.run(&video_inputs(&self.spec, &v)?)?;
        let guided = KvCache::from_outputs(&mut out, layers)?;
        match self.video_unguided.as_mut() {
            Some(ex) => {
                let u_spec = WamSpec { guidance_tokens: None, ..self.spec.clone() };
                let u = VideoInputs { guidance: None, ..v };
                let mut out = ex.run(&video_inputs(&u_spec, &u)?)?;
                let unguided = KvCache::from_outputs(&mut out, layers)?;
                KvCache::stack(&[&guided, &unguided])
            }
            None => Ok(guided),
        }
    }

    /// The Euler loop from `noise` [1, H, A] over `num_steps` shifted steps.
    pub fn sample(&mut self, cache: &KvCache, state: &Tensor, noise: &Tensor, num_steps: usize, shift: f64) -> Result<SampleOut> {
        let a = &self.cfg.action_expert;
        if noise.shape != [1, a.action_horizon, a.action_dim] || state.shape != [1, a.state_dim] {
            bail!(
                Input,
                "sampler: noise {:?} / state {:?}, expected [1, {}, {}] / [1, {}]",
                noise.shape,
                state.shape,
                a.action_horizon,
                a.action_dim,
                a.state_dim
            );
        }
        let bsz = cache.k.first().map(|k| k.shape[0]).unwrap_or(0);
        let cfg_on = self.video_unguided.is_some();
        if bsz != if cfg_on { 2 } else { 1 } {
            bail!(Input, "sampler: cache batch {bsz} does not match CFG {}", cfg_on);
        }
        let taus = shifted_schedule(num_steps, shift);
        let rep = |t: &Tensor| -> Result<Tensor> {
            let mut s = t.shape.clone();
            s[0] = bsz;
            Tensor::new(&s, t.f32()?.repeat(bsz))
        };
        let state_b = rep(state)?;
        let mut x = noise.f32()?.to_vec();
        let shape = noise.shape.clone();
        let mut out = SampleOut {
            actions: noise.clone(),
            sigmas: taus.clone(),
            trajectory: vec![noise.clone()],
            velocity: vec![],
            velocity_guided: vec![],
            velocity_unguided: vec![],
        };
        let per = x.len();
        for i in 0..num_steps {
            let t = taus[i] * 1000.0;
            let acts = rep(&Tensor::new(&shape, x.clone())?)?;
            let mut ins = action_inputs(&state_b, &acts, &vec![t; bsz])?;
            cache.insert_into(&mut ins);
            let res = self.step.run(&ins)?;
            let vel = res[names::ACTION_VELOCITY].f32()?;
            let v_c = vel[..per].to_vec();
            let v = if cfg_on {
                let v_u = vel[per..2 * per].to_vec();
                let v = cfg_combine(&v_c, &v_u, self.guidance_scale);
                out.velocity_unguided.push(Tensor::new(&shape, v_u)?);
                v
            } else {
                v_c.clone()
            };
            let dt = taus[i + 1] - taus[i];
            for (xi, vi) in x.iter_mut().zip(&v) {
                *xi += dt * vi;
            }
            out.velocity_guided.push(Tensor::new(&shape, v_c)?);
            out.velocity.push(Tensor::new(&shape, v)?);
            out.trajectory.push(Tensor::new(&shape, x.clone())?);
        }
        out.actions = Tensor::new(&shape, x)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_n4_s5() {
        let t = shifted_schedule(4, 5.0);
        let want = [1.0f32, 0.9375, 0.833_333_3, 0.625, 0.0];
        for (a, b) in t.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{t:?}");
        }
    }
}

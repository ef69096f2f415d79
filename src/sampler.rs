//! Flow-matching sampling (SPEC §8, docs/sgwam_heads.md §9, docs/golden/schedule.md).
//!
//! * `action_sigmas`: the action schedule, `linspace(1, 1/N, N)` shifted by
//!   `τ' = s·τ / (1 + (s − 1)·τ)` in f64, cast to f32, then 0 appended.
//! * `FlowMatchConfig::sigmas`: the LTX-Video schedule exactly as diffusers'
//!   `FlowMatchEulerDiscreteScheduler` computes it from a `scheduler_config.json`
//!   (resolution-dependent μ, exponential time shift, terminal stretch), in the
//!   same f32 arithmetic.
//! * `cfg_combine`: `v = v_u + w·(v_c − v_u)`.
//! * `sample` / `sample_batched` / `sample_streams`: the Euler driver
//!   `x ← x + (τ_next − τ)·v`, generic over a velocity callback, counting model
//!   passes per step. Guidance scale 1 never asks for the unguided branch.
//! * `Noise`: seeded Gaussian noise, bit-reproducible on every IEEE-754 platform
//!   (SplitMix64 uniforms, Marsaglia's polar method with a logarithm built from
//!   +, −, ×, ÷ only; no platform libm).
//!
//! The model receives the timestep `t = τ·1000` (f32); callbacks get τ.
//!
//! This driver is the reference loop. The device loop (`SamplerLoop::Device`) runs the same
//! steps as one graph (`model::wam::denoise`, with the `EulerStep` and `TimestepSinusoid` ops)
//! and must match it.

use crate::bail;
use crate::error::{Error, Result};
use crate::tensor::Rng;

/// `numpy.linspace(start, stop, n)` in f64 (`i·step + start`, last value exactly `stop`).
pub fn linspace(start: f64, stop: f64, n: usize) -> Vec<f64> {
    match n {
        0 => vec![],
        1 => vec![start],
        _ => {
            let step = (stop - start) / (n - 1) as f64;
            let mut v: Vec<f64> = (0..n).map(|i| i as f64 * step + start).collect();
            v[n - 1] = stop;
            v
        }
    }
}

/// The action schedule: N + 1 values from 1 down to 0 (SPEC §8; docs/sgwam_heads.md §9).
/// `base_i = linspace(1, 1/N, N)[i]`, `τ_i = s·base_i / (1 + (s − 1)·base_i)` in f64, cast to f32,
/// then `τ_N = 0`. Shift 1 is the plain linear schedule.
pub fn action_sigmas(num_steps: usize, shift: f64) -> Result<Vec<f32>> {
    crate::limits::check_steps("action schedule", num_steps)?;
    if !shift.is_finite() || shift <= 0.0 {
        bail!(Input, "sampler: action_shift must be a finite number > 0, got {shift}");
    }
    let mut out: Vec<f32> =
        linspace(1.0, 1.0 / num_steps as f64, num_steps).into_iter().map(|b| (shift * b / (1.0 + (shift - 1.0) * b)) as f32).collect();
    out.push(0.0);
    Ok(out)
}

/// How the scheduler shifts sigmas when `use_dynamic_shifting` is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimeShift {
    /// `e^μ / (e^μ + (1/σ − 1))` (LTX-Video, FLUX).
    Exponential,
    /// `μ / (μ + (1/σ − 1))`.
    Linear,
}

/// The part of diffusers' `FlowMatchEulerDiscreteScheduler` config that shapes the
/// sigmas of LTX-Video pipelines (`scheduler/scheduler_config.json`).
#[derive(Clone, Debug, PartialEq)]
pub struct FlowMatchConfig {
    pub num_train_timesteps: f64,
    /// Static shift, used when `use_dynamic_shifting` is false.
    pub shift: f64,
    pub use_dynamic_shifting: bool,
    pub base_shift: f64,
    pub max_shift: f64,
    pub base_image_seq_len: f64,
    pub max_image_seq_len: f64,
    /// Stretch so that the last non-zero sigma equals this value.
    pub shift_terminal: Option<f64>,
    pub time_shift_type: TimeShift,
}

impl Default for FlowMatchConfig {
    /// diffusers' class defaults (what a pipeline uses for keys missing from the config).
    fn default() -> Self {
        FlowMatchConfig {
            num_train_timesteps: 1000.0,
            shift: 1.0,
            use_dynamic_shifting: false,
            base_shift: 0.5,
            max_shift: 1.15,
            base_image_seq_len: 256.0,
            max_image_seq_len: 4096.0,
            shift_terminal: None,
            time_shift_type: TimeShift::Exponential,
        }
    }
}

impl FlowMatchConfig {
    /// LTX-Video 0.9.0 / 0.9.1 `scheduler/scheduler_config.json`.
    pub fn ltx_video() -> Self {
        FlowMatchConfig {
            use_dynamic_shifting: true,
            base_shift: 0.95,
            max_shift: 2.05,
            base_image_seq_len: 1024.0,
            max_image_seq_len: 4096.0,
            shift_terminal: Some(0.1),
            ..Self::default()
        }
    }

    /// Reads a diffusers scheduler config object. Missing keys take diffusers' class defaults;
    /// options this engine does not implement (karras/exponential/beta sigmas, inverted
    /// sigmas, stochastic sampling) are an error naming the key. `what` names the source.
    pub fn from_json(v: &serde_json::Value, what: &str) -> Result<Self> {
        let obj = v.as_object().ok_or_else(|| Error::Weights(format!("{what}: the scheduler config must be a JSON object")))?;
        let mut c = Self::default();
        let num = |k: &str, dst: &mut f64| -> Result<()> {
            if let Some(x) = obj.get(k) {
                *dst =
                    x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| Error::Weights(format!("{what}: {k} must be a number, got {x}")))?;
            }
            Ok(())
        };
        num("num_train_timesteps", &mut c.num_train_timesteps)?;
        num("shift", &mut c.shift)?;
        num("base_shift", &mut c.base_shift)?;
        num("max_shift", &mut c.max_shift)?;
        num("base_image_seq_len", &mut c.base_image_seq_len)?;
        num("max_image_seq_len", &mut c.max_image_seq_len)?;
        if let Some(x) = obj.get("use_dynamic_shifting") {
            c.use_dynamic_shifting =
                x.as_bool().ok_or_else(|| Error::Weights(format!("{what}: use_dynamic_shifting must be true or false, got {x}")))?;
        }
        match obj.get("shift_terminal") {
            None | Some(serde_json::Value::Null) => {}
            Some(x) => {
                let t = x.as_f64().ok_or_else(|| Error::Weights(format!("{what}: shift_terminal must be a number or null, got {x}")))?;
                // diffusers tests `if self.config.shift_terminal:`, so 0 means "off".
                c.shift_terminal = if t == 0.0 { None } else { Some(t) };
            }
        }
        match obj.get("time_shift_type").map(|x| x.as_str()) {
            None | Some(Some("exponential")) => c.time_shift_type = TimeShift::Exponential,
            Some(Some("linear")) => c.time_shift_type = TimeShift::Linear,
            Some(_) => bail!(Weights, "{what}: time_shift_type must be \"exponential\" or \"linear\", got {}", obj["time_shift_type"]),
        }
        for k in ["use_karras_sigmas", "use_exponential_sigmas", "use_beta_sigmas", "invert_sigmas", "stochastic_sampling"] {
            if let Some(x) = obj.get(k) {
                if x.as_bool() != Some(false) && !x.is_null() {
                    bail!(Unsupported, "{what}: scheduler option {k} = {x} is not supported (only plain flow-match Euler sigmas)");
                }
            }
        }
        if c.use_dynamic_shifting && c.max_image_seq_len == c.base_image_seq_len {
            bail!(Weights, "{what}: max_image_seq_len equals base_image_seq_len: mu is undefined");
        }
        if let Some(t) = c.shift_terminal {
            if !(t > 0.0 && t < 1.0) {
                bail!(Weights, "{what}: shift_terminal must lie in (0, 1), got {t}");
            }
        }
        Ok(c)
    }

    /// The resolution-dependent shift `μ` for `num_tokens = F'·H'·W'` latent tokens
    /// (diffusers `calculate_shift`, f64, not clamped outside [base, max] seq len).
    pub fn mu(&self, num_tokens: usize) -> f64 {
        let m = (self.max_shift - self.base_shift) / (self.max_image_seq_len - self.base_image_seq_len);
        let b = self.base_shift - m * self.base_image_seq_len;
        num_tokens as f64 * m + b
    }

    /// The N + 1 sigmas (last 0) the LTX pipelines step through for `num_tokens` latent tokens,
    /// in diffusers' f32 arithmetic. N = 1 with a terminal stretch is an error (diffusers
    /// yields NaN there).
    pub fn sigmas(&self, num_steps: usize, num_tokens: usize) -> Result<Vec<f32>> {
        crate::limits::check_steps("LTX schedule", num_steps)?;
        if self.shift_terminal.is_some() && num_steps < 2 {
            bail!(Input, "LTX schedule: with shift_terminal the schedule needs at least 2 steps (diffusers gives NaN for 1)");
        }
        let mut s: Vec<f32> = linspace(1.0, 1.0 / num_steps as f64, num_steps).into_iter().map(|x| x as f32).collect();
        if self.use_dynamic_shifting {
            let mu = self.mu(num_tokens);
            let e = match self.time_shift_type {
                TimeShift::Exponential => mu.exp() as f32,
                TimeShift::Linear => mu as f32,
            };
            for x in &mut s {
                *x = e / (e + (1.0f32 / *x - 1.0f32));
            }
        } else {
            let sh = self.shift as f32;
            let shm1 = (self.shift - 1.0) as f32;
            for x in &mut s {
                *x = sh * *x / (1.0f32 + shm1 * *x);
            }
        }
        if let Some(t) = self.shift_terminal {
            let last = 1.0f32 - s[num_steps - 1];
            let scale = last / ((1.0 - t) as f32);
            for x in &mut s {
                *x = 1.0f32 - (1.0f32 - *x) / scale;
            }
        }
        if let Some(i) = s.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "LTX schedule: sigma {i} is not finite ({} steps, {num_tokens} tokens)", num_steps);
        }
        s.push(0.0);
        Ok(s)
    }

    /// The model timesteps `σ_i · num_train_timesteps` (f32) for the first N sigmas.
    pub fn timesteps(&self, sigmas: &[f32]) -> Vec<f32> {
        let n = self.num_train_timesteps as f32;
        sigmas[..sigmas.len().saturating_sub(1)].iter().map(|&s| s * n).collect()
    }
}

/// Classifier-free guidance: `v = v_u + w·(v_c − v_u)` (f32, this op order).
pub fn cfg_combine(v_c: &[f32], v_u: &[f32], w: f32) -> Result<Vec<f32>> {
    if v_c.len() != v_u.len() {
        bail!(Shape, "cfg: guided velocity has {} values, unguided {}", v_c.len(), v_u.len());
    }
    Ok(v_c.iter().zip(v_u).map(|(&c, &u)| u + w * (c - u)).collect())
}

/// One Euler step in place: `x ← x + (τ_next − τ)·v` with `τ_next − τ` rounded to f32 first.
pub fn euler_step(x: &mut [f32], v: &[f32], tau: f32, tau_next: f32) -> Result<()> {
    if x.len() != v.len() {
        bail!(Shape, "euler step: x has {} values, velocity {}", x.len(), v.len());
    }
    let dt = tau_next - tau;
    for (a, &b) in x.iter_mut().zip(v) {
        *a += dt * b;
    }
    Ok(())
}

/// A state being denoised with its own schedule (e.g. the action chunk, or the future
/// video latents in `joint` mode). All streams of one run have the same number of steps.
#[derive(Clone, Debug, PartialEq)]
pub struct Stream {
    pub name: String,
    /// The initial state x at τ = sigmas[0] (usually pure noise).
    pub x: Vec<f32>,
    /// N + 1 values, the last normally 0.
    pub sigmas: Vec<f32>,
}

/// What a run recorded. `passes[i]` counts the model calls of step i, `evaluations[i]` the
/// velocity fields they produced (1 = guided only, 2 = guided and unguided).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StreamsOutput {
    /// Final state per stream.
    pub x: Vec<Vec<f32>>,
    pub passes: Vec<usize>,
    pub evaluations: Vec<usize>,
    /// With `record`: `trajectory[i][s]` is stream s before step i (i = 0..=N, last = final).
    pub trajectory: Vec<Vec<Vec<f32>>>,
    /// With `record`: the combined, guided and (when w ≠ 1) unguided velocities, `[step][stream]`.
    pub velocity: Vec<Vec<Vec<f32>>>,
    pub velocity_guided: Vec<Vec<Vec<f32>>>,
    pub velocity_unguided: Vec<Vec<Vec<f32>>>,
}

/// The result of a single-stream run (see `StreamsOutput`; the stream axis dropped).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleOutput {
    pub x: Vec<f32>,
    pub passes: Vec<usize>,
    pub evaluations: Vec<usize>,
    pub trajectory: Vec<Vec<f32>>,
    pub velocity: Vec<Vec<f32>>,
    pub velocity_guided: Vec<Vec<f32>>,
    pub velocity_unguided: Vec<Vec<f32>>,
}

impl SampleOutput {
    fn from_streams(o: StreamsOutput) -> Self {
        let first = |v: Vec<Vec<Vec<f32>>>| v.into_iter().map(|mut s| s.swap_remove(0)).collect();
        SampleOutput {
            x: o.x.into_iter().next().unwrap_or_default(),
            passes: o.passes,
            evaluations: o.evaluations,
            trajectory: first(o.trajectory),
            velocity: first(o.velocity),
            velocity_guided: first(o.velocity_guided),
            velocity_unguided: first(o.velocity_unguided),
        }
    }
}

/// Options of a sampling run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleOptions {
    /// CFG scale w; exactly 1 skips the unguided branch.
    pub guidance_scale: f32,
    /// Keep the trajectory and the velocities (for goldens and debugging).
    pub record: bool,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions { guidance_scale: 1.0, record: false }
    }
}

/// The velocities one batched model call returns: guided, and unguided when asked for.
#[derive(Clone, Debug, PartialEq)]
pub struct Guided<T> {
    pub cond: T,
    pub uncond: Option<T>,
}

fn check_streams(streams: &[Stream], w: f32) -> Result<usize> {
    crate::limits::check_guidance("sampler", w as f64)?;
    let first = streams.first().ok_or_else(|| Error::Input("sampler: no stream to denoise".into()))?;
    let n = first.sigmas.len();
    if n < 2 {
        bail!(Input, "sampler: stream {} needs at least 2 sigmas (one step), got {}", first.name, n);
    }
    for s in streams {
        if s.sigmas.len() != n {
            bail!(
                Input,
                "sampler: stream {} has {} sigmas, stream {} has {}: all streams take the same steps",
                s.name,
                s.sigmas.len(),
                first.name,
                n
            );
        }
        if let Some(i) = s.sigmas.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "sampler: stream {} sigma {i} is not finite", s.name);
        }
        if let Some(i) = s.x.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "sampler: stream {} initial state has a non-finite value at index {i}", s.name);
        }
    }
    Ok(n - 1)
}

fn check_velocity(streams: &[Stream], v: &[Vec<f32>], step: usize, branch: &str) -> Result<()> {
    if v.len() != streams.len() {
        bail!(Shape, "sampler step {step}: the {branch} velocity callback returned {} streams, expected {}", v.len(), streams.len());
    }
    for (s, vs) in streams.iter().zip(v) {
        if vs.len() != s.x.len() {
            bail!(
                Shape,
                "sampler step {step}: {branch} velocity of stream {} has {} values, the state has {}",
                s.name,
                vs.len(),
                s.x.len()
            );
        }
        if let Some(i) = vs.iter().position(|x| !x.is_finite()) {
            bail!(NonFinite, "sampler step {step}: {branch} velocity of stream {} is non-finite at index {i} ({})", s.name, vs[i]);
        }
    }
    Ok(())
}

/// The general driver: several streams stepped together. `model(step, taus, xs, want_unguided)`
/// is one model call; it returns the guided velocities and, when `want_unguided`, the unguided
/// ones (a batched pass). `want_unguided` is false whenever `guidance_scale == 1`.
pub fn sample_streams_batched<F>(mut streams: Vec<Stream>, opts: SampleOptions, mut model: F) -> Result<StreamsOutput>
where
    F: FnMut(usize, &[f32], &[Vec<f32>], bool) -> Result<Guided<Vec<Vec<f32>>>>,
{
    let steps = check_streams(&streams, opts.guidance_scale)?;
    let w = opts.guidance_scale;
    let want_u = w != 1.0;
    let mut out = StreamsOutput::default();
    let snapshot = |streams: &[Stream]| streams.iter().map(|s| s.x.clone()).collect::<Vec<_>>();
    if opts.record {
        out.trajectory.push(snapshot(&streams));
    }
    for i in 0..steps {
        let taus: Vec<f32> = streams.iter().map(|s| s.sigmas[i]).collect();
        let xs = snapshot(&streams);
        let g = model(i, &taus, &xs, want_u)?;
        check_velocity(&streams, &g.cond, i, "guided")?;
        let v = match (&g.uncond, want_u) {
            (Some(u), true) => {
                check_velocity(&streams, u, i, "unguided")?;
                g.cond.iter().zip(u).map(|(c, u)| cfg_combine(c, u, w)).collect::<Result<Vec<_>>>()?
            }
            (None, true) => bail!(Input, "sampler step {i}: guidance scale {w} needs the unguided velocity, the callback returned none"),
            (_, false) => g.cond.clone(),
        };
        for (s, vs) in streams.iter_mut().zip(&v) {
            let (t0, t1) = (s.sigmas[i], s.sigmas[i + 1]);
            euler_step(&mut s.x, vs, t0, t1)?;
        }
        out.passes.push(1);
        out.evaluations.push(if want_u { 2 } else { 1 });
        if opts.record {
            out.velocity.push(v);
            out.velocity_guided.push(g.cond);
            if let Some(u) = g.uncond.filter(|_| want_u) {
                out.velocity_unguided.push(u);
            }
            out.trajectory.push(snapshot(&streams));
        }
    }
    out.x = streams.into_iter().map(|s| s.x).collect();
    Ok(out)
}

/// As `sample_streams_batched`, with one model call per branch: `model(step, taus, xs, guided)`
/// runs the guided pass (`guided = true`) and, when `guidance_scale ≠ 1`, the unguided pass.
pub fn sample_streams<F>(streams: Vec<Stream>, opts: SampleOptions, mut model: F) -> Result<StreamsOutput>
where
    F: FnMut(usize, &[f32], &[Vec<f32>], bool) -> Result<Vec<Vec<f32>>>,
{
    let mut calls: Vec<usize> = vec![];
    let mut out = sample_streams_batched(streams, opts, |i, taus, xs, want_u| {
        let cond = model(i, taus, xs, true)?;
        let uncond = if want_u { Some(model(i, taus, xs, false)?) } else { None };
        calls.push(if want_u { 2 } else { 1 });
        Ok(Guided { cond, uncond })
    })?;
    out.passes = calls;
    Ok(out)
}

/// Single-stream Euler sampling with one model call per branch:
/// `model(step, τ, &x, guided) -> v`. Scale 1 → one call per step, otherwise two.
pub fn sample<F>(x0: Vec<f32>, sigmas: &[f32], opts: SampleOptions, mut model: F) -> Result<SampleOutput>
where
    F: FnMut(usize, f32, &[f32], bool) -> Result<Vec<f32>>,
{
    let s = Stream { name: "x".into(), x: x0, sigmas: sigmas.to_vec() };
    let o = sample_streams(vec![s], opts, |i, taus, xs, guided| Ok(vec![model(i, taus[0], &xs[0], guided)?]))?;
    Ok(SampleOutput::from_streams(o))
}

/// Single-stream Euler sampling with one batched model call per step:
/// `model(step, τ, &x, want_unguided) -> Guided { cond, uncond }`.
pub fn sample_batched<F>(x0: Vec<f32>, sigmas: &[f32], opts: SampleOptions, mut model: F) -> Result<SampleOutput>
where
    F: FnMut(usize, f32, &[f32], bool) -> Result<Guided<Vec<f32>>>,
{
    let s = Stream { name: "x".into(), x: x0, sigmas: sigmas.to_vec() };
    let o = sample_streams_batched(vec![s], opts, |i, taus, xs, want_u| {
        let g = model(i, taus[0], &xs[0], want_u)?;
        Ok(Guided { cond: vec![g.cond], uncond: g.uncond.map(|u| vec![u]) })
    })?;
    Ok(SampleOutput::from_streams(o))
}

// ---- noise ----------------------------------------------------------------------

const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // fdlibm ln2_hi
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // fdlibm ln2_lo

/// ln(x) for finite x > 0 from IEEE +, −, ×, ÷ only (so identical on every platform):
/// x = m·2^e with m ∈ [√½, √2), ln m = 2·atanh((m − 1)/(m + 1)) by its odd series.
/// Accurate to a few ulp; non-positive or non-finite input gives NaN.
pub fn portable_ln(x: f64) -> f64 {
    if x.is_nan() || x <= 0.0 || x.is_infinite() {
        return f64::NAN;
    }
    let mut bits = x.to_bits();
    let mut e: i64 = ((bits >> 52) & 0x7ff) as i64;
    if e == 0 {
        // subnormal: scale up by 2^54
        let y = x * f64::from_bits(0x4350_0000_0000_0000);
        bits = y.to_bits();
        e = ((bits >> 52) & 0x7ff) as i64 - 54;
    }
    e -= 1023;
    let mut m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000); // [1, 2)
    if m > std::f64::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    // 2·(t + t³/3 + … + t^27/27): |t| ≤ 0.1716, the next term is below 1e-21 relative.
    let mut sum = 0.0;
    let mut k = 27.0;
    while k >= 3.0 {
        sum = (sum + 1.0 / k) * t2;
        k -= 2.0;
    }
    let ln_m = 2.0 * t + 2.0 * t * sum;
    let ef = e as f64;
    ef * LN2_HI + (ln_m + ef * LN2_LO)
}

/// Seeded standard-normal noise for the sampler's initial states. The same seed (and stream)
/// gives the same bits on every platform.
#[derive(Clone, Debug)]
pub struct Noise {
    rng: Rng,
    spare: Option<f64>,
}

impl Noise {
    pub fn new(seed: u64) -> Self {
        Noise { rng: Rng::new(seed), spare: None }
    }

    /// An independent stream for the same seed (e.g. 0 = actions, 1 = video latents).
    pub fn stream(seed: u64, stream: u64) -> Self {
        let mut mix = Rng::new(stream.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ 0x5851_F42D_4C95_7F2D);
        Noise::new(seed ^ mix.next_u64())
    }

    fn uniform_pm1(&mut self) -> f64 {
        ((self.rng.next_u64() >> 11) as f64) * (1.0 / (1u64 << 52) as f64) - 1.0
        // [−1, 1)
    }

    /// One N(0, 1) draw (Marsaglia polar method, f64, rounded to f32).
    pub fn normal(&mut self) -> f32 {
        if let Some(s) = self.spare.take() {
            return s as f32;
        }
        loop {
            let u = self.uniform_pm1();
            let v = self.uniform_pm1();
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let f = (-2.0 * portable_ln(s) / s).sqrt();
                self.spare = Some(v * f);
                return (u * f) as f32;
            }
        }
    }

    pub fn normal_vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.normal()).collect()
    }
}

/// Inference mode (SPEC §8): `fast` denoises only the actions against a cached video pass;
/// `joint` denoises future video latents and actions together.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mode {
    Fast,
    Joint,
}

impl std::str::FromStr for Mode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Mode> {
        match s {
            "fast" => Ok(Mode::Fast),
            "joint" => Ok(Mode::Joint),
            other => Err(Error::Input(format!("unknown mode {other:?} (want fast or joint)"))),
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Mode::Fast => "fast",
            Mode::Joint => "joint",
        })
    }
}

/// Where a chunk's denoising loop runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SamplerLoop {
    /// This module's driver: one model run per step from the host (the reference, and the CPU
    /// backend's path).
    Host,
    /// All N steps as one graph (`model::wam::denoise`): the Euler updates, the CFG combine and
    /// the timestep embeddings in the graph; on a device, one submission per chunk.
    Device,
}

impl std::fmt::Display for SamplerLoop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SamplerLoop::Host => "host",
            SamplerLoop::Device => "device",
        })
    }
}

impl std::str::FromStr for SamplerLoop {
    type Err = Error;
    fn from_str(s: &str) -> Result<SamplerLoop> {
        match s {
            "host" => Ok(SamplerLoop::Host),
            "device" => Ok(SamplerLoop::Device),
            other => Err(Error::Input(format!("unknown sampler loop {other:?} (want host or device)"))),
        }
    }
}

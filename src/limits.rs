//! Input limits: how much work and memory one request may ask for (docs/limits.md lists every
//! limit of the engine). Each limit here has a default and an environment variable that
//! raises (or lowers) it, for users whose cameras, instructions or schedules need more; the
//! fixed sanity bounds of bundle settings live in `bundle::bounds`.

use crate::error::{Error, Result};

/// One configurable limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limit {
    /// What is limited, as error messages name it.
    pub what: &'static str,
    /// The environment variable that overrides the default.
    pub env: &'static str,
    pub default: f64,
}

impl Limit {
    /// The limit in force: `env` if set (a number ≥ 0), else the default. A malformed value is
    /// an error naming the variable, never silently the default.
    pub fn get(&self) -> Result<f64> {
        match std::env::var(self.env) {
            Err(std::env::VarError::NotPresent) => Ok(self.default),
            Err(e) => Err(Error::Input(format!("{}: {e}", self.env))),
            Ok(s) => match s.trim().parse::<f64>() {
                Ok(x) if x.is_finite() && x >= 0.0 => Ok(x),
                _ => Err(Error::Input(format!("{}={s:?}: expected a finite number >= 0 ({})", self.env, self.what))),
            },
        }
    }

    /// As `get`, for counts and byte sizes.
    pub fn get_usize(&self) -> Result<usize> {
        Ok(self.get()?.min(usize::MAX as f64) as usize)
    }

    /// The error for `value` above the limit in force, with how to raise it.
    pub fn exceeded(&self, context: &str, value: impl std::fmt::Display, limit: impl std::fmt::Display) -> Error {
        Error::Input(format!("{context}: {} is {value}, above the limit of {limit} (set {} to raise it)", self.what, self.env))
    }
}

/// Bytes of one camera image file (PNG, JPEG, GIF).
pub const IMAGE_BYTES: Limit = Limit { what: "image file size in bytes", env: "SGWAM_MAX_IMAGE_BYTES", default: (64u64 << 20) as f64 };

/// Decoded pixels (width × height) of one camera image; the decoder refuses larger headers
/// before allocating.
pub const IMAGE_PIXELS: Limit = Limit { what: "image pixels (width × height)", env: "SGWAM_MAX_IMAGE_PIXELS", default: 33_554_432.0 };

/// Vision patches per view after the planner's resize (the vision tower's sequence length:
/// attention time grows with its square).
pub const VISION_PATCHES: Limit = Limit { what: "vision patches per view", env: "SGWAM_MAX_VISION_PATCHES", default: 16384.0 };

/// UTF-8 bytes of the instruction (checked before tokenizing: BPE time grows faster than
/// linearly in the length of a word).
pub const INSTRUCTION_BYTES: Limit = Limit { what: "instruction length in bytes", env: "SGWAM_MAX_INSTRUCTION_BYTES", default: 4096.0 };

/// Planner tokens of the instruction.
pub const INSTRUCTION_TOKENS: Limit =
    Limit { what: "instruction length in planner tokens", env: "SGWAM_MAX_INSTRUCTION_TOKENS", default: 512.0 };

/// Denoising steps of one control step (a bundle's default and a request's override).
pub const NUM_STEPS: Limit = Limit { what: "number of denoising steps", env: "SGWAM_MAX_STEPS", default: 1000.0 };

/// Largest CFG guidance scale (the smallest is 0: the unguided velocity alone).
pub const GUIDANCE_SCALE: Limit = Limit { what: "guidance scale", env: "SGWAM_MAX_GUIDANCE_SCALE", default: 20.0 };

/// Largest |value| of the normalized state: quantile statistics put the data's 1st..99th
/// percentiles at ±1, mean/std statistics one standard deviation at ±1.
pub const STATE_NORMALIZED: Limit = Limit { what: "normalized state magnitude", env: "SGWAM_MAX_NORMALIZED_STATE", default: 10.0 };

/// Largest |value| of the model's normalized actions before un-normalizing.
pub const ACTION_NORMALIZED: Limit = Limit { what: "normalized action magnitude", env: "SGWAM_MAX_NORMALIZED_ACTION", default: 10.0 };

/// Every configurable limit, for docs/limits.md and its test.
pub const ALL: &[Limit] = &[
    IMAGE_BYTES,
    IMAGE_PIXELS,
    VISION_PATCHES,
    INSTRUCTION_BYTES,
    INSTRUCTION_TOKENS,
    NUM_STEPS,
    GUIDANCE_SCALE,
    STATE_NORMALIZED,
    ACTION_NORMALIZED,
];

/// Checks a step count against `NUM_STEPS`; `context` names where the count came from.
pub fn check_steps(context: &str, n: usize) -> Result<()> {
    if n == 0 {
        return Err(Error::Input(format!("{context}: the number of denoising steps must be at least 1")));
    }
    let max = NUM_STEPS.get_usize()?;
    if n > max {
        return Err(NUM_STEPS.exceeded(context, n, max));
    }
    Ok(())
}

/// Checks a guidance scale: finite, in [0, `GUIDANCE_SCALE`].
pub fn check_guidance(context: &str, w: f64) -> Result<()> {
    let max = GUIDANCE_SCALE.get()?;
    if !w.is_finite() || w < 0.0 {
        return Err(Error::Input(format!("{context}: guidance scale {w} must be a finite number in [0, {max}]")));
    }
    if w > max {
        return Err(GUIDANCE_SCALE.exceeded(context, w, max));
    }
    Ok(())
}

/// Memory the system can give now (`MemAvailable` of /proc/meminfo), if the platform says.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kb.checked_mul(1024)
}

/// Human-readable bytes (GiB/MiB/KiB), for "needs X, have Y" messages.
pub fn human_bytes(n: u64) -> String {
    let n = n as f64;
    if n >= (1u64 << 30) as f64 {
        format!("{:.2} GiB", n / (1u64 << 30) as f64)
    } else if n >= (1u64 << 20) as f64 {
        format!("{:.1} MiB", n / (1u64 << 20) as f64)
    } else if n >= 1024.0 {
        format!("{:.1} KiB", n / 1024.0)
    } else {
        format!("{n} B")
    }
}

/// Refuses an allocation of `needs` bytes for `component` when the system has less available.
pub fn check_memory(component: &str, needs: u64) -> Result<()> {
    if let Some(have) = available_memory() {
        if needs > have {
            return Err(Error::Input(format!("{component}: needs {} of memory, have {} available", human_bytes(needs), human_bytes(have))));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_and_guidance_bounds() {
        assert!(check_steps("t", 0).is_err());
        assert!(check_steps("t", 10).is_ok());
        let e = check_steps("t", usize::MAX).unwrap_err().to_string();
        assert!(e.contains("SGWAM_MAX_STEPS") && e.contains("number of denoising steps"), "{e}");
        assert!(check_guidance("t", 1.0).is_ok());
        assert!(check_guidance("t", 0.0).is_ok());
        for bad in [-0.5, f64::NAN, f64::INFINITY, 1e27] {
            assert!(check_guidance("t", bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn every_limit_has_a_distinct_env_var_and_positive_default() {
        let mut seen = std::collections::BTreeSet::new();
        for l in ALL {
            assert!(l.env.starts_with("SGWAM_MAX_") && seen.insert(l.env), "{l:?}");
            assert!(l.default > 0.0, "{l:?}");
        }
    }

    #[test]
    fn needs_x_have_y() {
        match check_memory("planner", u64::MAX) {
            Err(e) => assert!(e.to_string().contains("planner: needs") && e.to_string().contains("available"), "{e}"),
            Ok(()) => assert!(available_memory().is_none(), "u64::MAX bytes cannot be available"),
        }
        assert_eq!(human_bytes(3 << 30), "3.00 GiB");
    }
}

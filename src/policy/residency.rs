//! Which components keep their device weights between calls. The text encoder (T5-XXL: 9.5 GB
//! of `sgwam-2b`'s 20.2 GB) runs once per new instruction and its output is cached by string, so
//! where memory is short it is evicted after each use and uploaded again for the next new
//! instruction; everything else stays resident. docs/bundle.md §11 has the policy.

use crate::error::{Error, Result};

/// Whether the text encoder's device copy is kept after it has encoded an instruction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TextEncoderResidency {
    /// Evict where the device shares the host's memory and the bundle's weights are more than
    /// `AUTO_EVICT_FRACTION` of it; keep otherwise.
    #[default]
    Auto,
    Keep,
    Evict,
}

/// The share of host memory the bundle's weights may take before `Auto` evicts the text encoder.
pub const AUTO_EVICT_FRACTION: f64 = 0.5;

impl std::str::FromStr for TextEncoderResidency {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(Self::Auto),
            "keep" => Ok(Self::Keep),
            "evict" => Ok(Self::Evict),
            _ => Err(Error::Input(format!("text encoder residency {s:?}: expected auto, keep or evict"))),
        }
    }
}

impl TextEncoderResidency {
    /// Whether to evict, for a bundle of `weight_bytes` on a device that does or does not share
    /// `host_bytes` of host memory (None: unknown, then `Auto` keeps).
    pub fn evicts(self, weight_bytes: u64, shares_host_memory: bool, host_bytes: Option<u64>) -> bool {
        match self {
            Self::Keep => false,
            Self::Evict => true,
            Self::Auto => shares_host_memory && host_bytes.is_some_and(|h| weight_bytes as f64 > AUTO_EVICT_FRACTION * h as f64),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_evicts_only_on_shared_memory_that_the_weights_crowd() {
        let gib = 1u64 << 30;
        let auto = TextEncoderResidency::Auto;
        assert!(auto.evicts(20 * gib, true, Some(24 * gib)));
        assert!(!auto.evicts(3 * gib, true, Some(24 * gib)));
        assert!(!auto.evicts(20 * gib, false, Some(24 * gib)));
        assert!(!auto.evicts(20 * gib, true, None));
        assert!(TextEncoderResidency::Evict.evicts(1, false, None));
        assert!(!TextEncoderResidency::Keep.evicts(20 * gib, true, Some(gib)));
        assert_eq!("evict".parse::<TextEncoderResidency>().unwrap(), TextEncoderResidency::Evict);
        assert!("sometimes".parse::<TextEncoderResidency>().is_err());
    }
}

//! Which vector units the host loops run on: the fused Adam pass ([`crate::adam`]) and the
//! small MLPs' forwards and gradients ([`crate::hostmlp`]).
//!
//! Each such loop is written once, `#[inline(always)]`, and compiled again inside a
//! function with `#[target_feature]` for each level. The operations and their order are
//! the same at every level (nothing is fused into an FMA, no sum is reordered, square
//! roots and divisions round exactly), so every level gives the same bits and only the
//! width changes: four f32 lanes at the x86-64 baseline (SSE2), eight with AVX2, sixteen
//! with AVX-512. A run's results therefore do not depend on the level: the learner and the
//! attacker log it (`simd=`), and no record keeps it.
//!
//! The level used is the widest the CPU has, unless `RDATTACK_SIMD` (`baseline`, `avx2` or
//! `avx512`, read once per process) lowers it, or [`set_cap`] lowers it further: `rdattack bench sps` times
//! the levels against each other in one run, and anyone can check that a run's bits do not
//! change with them.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// The variable that caps the level of a process's host loops.
pub const CAP_VAR: &str = "RDATTACK_SIMD";

/// A level of vector units, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// The target's baseline: SSE2 on x86-64, whatever the target has elsewhere.
    Baseline,
    /// AVX2 (x86-64).
    Avx2,
    /// AVX-512 F, BW and VL (x86-64).
    Avx512,
}

impl Simd {
    /// Every level, narrowest first.
    pub const ALL: [Simd; 3] = [Simd::Baseline, Simd::Avx2, Simd::Avx512];

    /// Its name in the benches' tables.
    pub fn name(self) -> &'static str {
        match self {
            Simd::Baseline => "baseline",
            Simd::Avx2 => "avx2",
            Simd::Avx512 => "avx512",
        }
    }

    /// The level named `name` ([`Simd::name`]).
    pub fn parse(name: &str) -> Option<Simd> {
        Simd::ALL.into_iter().find(|l| l.name() == name)
    }

    fn from_u8(v: u8) -> Simd {
        match v {
            0 => Simd::Baseline,
            1 => Simd::Avx2,
            _ => Simd::Avx512,
        }
    }
}

/// The widest level this CPU has; asked of the CPU once.
pub fn detected() -> Simd {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: OnceLock<Simd> = OnceLock::new();
        *HAS.get_or_init(|| {
            if std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512vl")
            {
                Simd::Avx512
            } else if std::is_x86_feature_detected!("avx2") {
                Simd::Avx2
            } else {
                Simd::Baseline
            }
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    Simd::Baseline
}

/// The levels this CPU can run, narrowest first.
pub fn available() -> Vec<Simd> {
    Simd::ALL.into_iter().filter(|&l| l <= detected()).collect()
}

/// The cap `RDATTACK_SIMD` sets (read once per process): none where it is unset or empty;
/// an error that says what to write where it names no level. The learner and the attacker
/// check it before they start, so a process never runs with a misspelt cap.
pub fn env_cap() -> Result<Option<Simd>, String> {
    static ENV: OnceLock<Result<Option<Simd>, String>> = OnceLock::new();
    ENV.get_or_init(|| match std::env::var(CAP_VAR) {
        Err(std::env::VarError::NotPresent) => Ok(None),
        Ok(v) if v.is_empty() => Ok(None),
        Ok(v) => Simd::parse(&v)
            .map(Some)
            .ok_or_else(|| format!("{CAP_VAR}={v} names no vector level: set it to baseline, avx2 or avx512, or unset it")),
        Err(std::env::VarError::NotUnicode(v)) => Err(format!("{CAP_VAR}={v:?} is not UTF-8: set it to baseline, avx2 or avx512, or unset it")),
    })
    .clone()
}

/// The cap [`set_cap`] set (as `Simd as u8`); `u8::MAX` for none.
static CAP: AtomicU8 = AtomicU8::new(u8::MAX);

/// Caps the level of every host loop of this process from now on, under `RDATTACK_SIMD`'s
/// cap (`None`: that cap alone). For benches that time the levels against each other.
pub fn set_cap(cap: Option<Simd>) {
    CAP.store(cap.map_or(u8::MAX, |c| c as u8), Ordering::Relaxed);
}

/// The level the host loops run at now: the widest the CPU has, under both caps. (A
/// process that has not checked [`env_cap`] and finds it malformed runs uncapped; the
/// learner and the attacker refuse to start with it.)
pub fn level() -> Simd {
    // Resolved once: this runs before every host forward and Adam pass.
    static ENV: OnceLock<Simd> = OnceLock::new();
    let env = *ENV.get_or_init(|| env_cap().ok().flatten().unwrap_or(Simd::Avx512));
    let cap = match CAP.load(Ordering::Relaxed) {
        u8::MAX => env,
        c => Simd::from_u8(c).min(env),
    };
    clamp(cap)
}

/// `want`, or the widest level the CPU has if that is narrower: a level a loop may run at.
pub fn clamp(want: Simd) -> Simd {
    want.min(detected())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_level_parses_from_its_name_and_nothing_else_does() {
        for l in Simd::ALL {
            assert_eq!(Simd::parse(l.name()), Some(l));
        }
        for bad in ["AVX2", "avx", "sse2", " avx2", ""] {
            assert_eq!(Simd::parse(bad), None, "{bad:?}");
        }
    }
}

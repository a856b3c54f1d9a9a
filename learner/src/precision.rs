//! `--precision`: the number format of the training passes.
//!
//! Mixed precision keeps the f32 master weights and Adam moments (what checkpoints and
//! snapshots hold) and runs the forward and backward passes of an update on bf16 working
//! copies: inputs in bf16 (channels-last for the CNN), targets and loss in f32, the bf16
//! gradients applied to the f32 masters by Adam's fused pass, which also refreshes the
//! copies. Acting stays on the f32 network: one observation's forward does not pay in
//! bf16 on this CPU (`shared/TOOLCHAIN.md`).

use crate::net::Arch;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind};

/// The `--precision` flag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PrecisionChoice {
    /// bf16 where the CPU computes it natively (AMX or AVX-512 BF16) and it was measured to
    /// pay (the Nature CNN); f32 otherwise (the MLPs, CUDA devices: not measured here).
    #[default]
    Auto,
    /// f32 throughout.
    Fp32,
    /// bf16 passes over f32 master weights.
    Bf16,
}

/// A resolved precision, as `config.json` records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// f32 throughout.
    #[default]
    Fp32,
    /// bf16 passes over f32 master weights.
    Bf16,
}

impl Precision {
    /// The kind of the training passes' tensors.
    pub fn kind(self) -> Kind {
        match self {
            Precision::Fp32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        }
    }

    /// The code that stands for it in a Q snapshot's header.
    pub fn wire_code(self) -> u32 {
        match self {
            Precision::Fp32 => common::wire::PRECISION_FP32,
            Precision::Bf16 => common::wire::PRECISION_BF16,
        }
    }

    /// The precision a Q snapshot's header names, if it names one.
    pub fn from_wire_code(code: u32) -> Option<Precision> {
        [Precision::Fp32, Precision::Bf16].into_iter().find(|p| p.wire_code() == code)
    }

    /// Its name in flags and reports.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// Whether this CPU computes bf16 natively: `/proc/cpuinfo` lists `amx_bf16` or
/// `avx512_bf16` (false where it cannot be read).
pub fn cpu_has_bf16() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| {
        std::fs::read_to_string("/proc/cpuinfo")
            .map(|s| {
                s.lines().filter(|l| l.starts_with("flags")).any(|l| {
                    l.split_whitespace()
                        .any(|f| f == "amx_bf16" || f == "avx512_bf16")
                })
            })
            .unwrap_or(false)
    })
}

impl From<Precision> for PrecisionChoice {
    fn from(p: Precision) -> Self {
        match p {
            Precision::Fp32 => PrecisionChoice::Fp32,
            Precision::Bf16 => PrecisionChoice::Bf16,
        }
    }
}

impl PrecisionChoice {
    /// The precision a network of `arch` on `device` trains in.
    pub fn resolve(self, arch: Arch, device: Device) -> Precision {
        match self {
            PrecisionChoice::Fp32 => Precision::Fp32,
            PrecisionChoice::Bf16 => Precision::Bf16,
            PrecisionChoice::Auto
                if device == Device::Cpu && arch == Arch::NatureCnn && cpu_has_bf16() =>
            {
                Precision::Bf16
            }
            PrecisionChoice::Auto => Precision::Fp32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_takes_bf16_only_for_the_cnn_on_a_cpu_that_has_it() {
        let auto = PrecisionChoice::Auto;
        assert_eq!(auto.resolve(Arch::Mlp, Device::Cpu), Precision::Fp32);
        assert_eq!(
            auto.resolve(Arch::NatureCnn, Device::Cuda(0)),
            Precision::Fp32
        );
        let want = if cpu_has_bf16() {
            Precision::Bf16
        } else {
            Precision::Fp32
        };
        assert_eq!(auto.resolve(Arch::NatureCnn, Device::Cpu), want);
        assert_eq!(
            PrecisionChoice::Bf16.resolve(Arch::Mlp, Device::Cpu),
            Precision::Bf16
        );
        assert_eq!(
            PrecisionChoice::Fp32.resolve(Arch::NatureCnn, Device::Cpu),
            Precision::Fp32
        );
    }
}

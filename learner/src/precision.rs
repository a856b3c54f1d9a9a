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
use tch::{Device, Kind, Tensor};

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
    *HAS.get_or_init(|| std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| lists_bf16(&s)))
}

/// Whether a `/proc/cpuinfo` text's `flags` lines name `amx_bf16` or `avx512_bf16`.
fn lists_bf16(cpuinfo: &str) -> bool {
    cpuinfo
        .lines()
        .filter(|l| l.starts_with("flags"))
        .any(|l| l.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
}

/// The bf16 training input `[B, C, H, W]` of `bytes`, `B` observations of shape `[C, H,
/// W]` divided by `divisor`, with channels-last strides (what the CNN's bf16 passes take):
/// the values of [`crate::agent::ObsShape::input`] converted to bf16, made in one pass
/// through a table of the 256 byte values, without the f32 tensor and the two copies that
/// converting it and changing its layout take.
pub fn bf16_channels_last(bytes: &[u8], [b, c, h, w]: [usize; 4], divisor: u32) -> Tensor {
    assert_eq!(bytes.len(), b * c * h * w, "observation bytes against their shape");
    let table = bf16_table(divisor);
    let dims = [b as i64, h as i64, w as i64, c as i64];
    let out = Tensor::empty(dims, (Kind::Int16, Device::Cpu));
    let n = bytes.len();
    if n > 0 {
        // SAFETY: `out` is a new contiguous CPU tensor of `n` i16 elements that nothing
        // else refers to until this function returns it; its memory is not yet initialised,
        // so it is written through `MaybeUninit` (every element is written below).
        let dst = unsafe { std::slice::from_raw_parts_mut(out.data_ptr() as *mut std::mem::MaybeUninit<i16>, n) };
        let (hw, chw) = (h * w, c * h * w);
        for (obs, dst) in bytes.chunks_exact(chw).zip(dst.chunks_exact_mut(chw)) {
            // obs is [C, H, W], dst [H, W, C]: read each channel's plane in order.
            for (ch, plane) in obs.chunks_exact(hw).enumerate() {
                for (v, &x) in dst[ch..].iter_mut().step_by(c).zip(plane) {
                    v.write(table[x as usize]);
                }
            }
        }
    }
    out.view_dtype(Kind::BFloat16).permute([0, 3, 1, 2])
}

/// The bf16 bits of every byte value divided by `divisor`, converted by libtorch itself
/// (so the table holds exactly what the tensor path computes).
fn bf16_table(divisor: u32) -> [i16; 256] {
    use std::sync::{Mutex, OnceLock};
    static TABLES: OnceLock<Mutex<Vec<(u32, [i16; 256])>>> = OnceLock::new();
    let tables = TABLES.get_or_init(|| Mutex::new(Vec::new()));
    let mut held = tables.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, t)) = held.iter().find(|(d, _)| *d == divisor) {
        return *t;
    }
    let all: Vec<u8> = (0..=255).collect();
    let bits = (Tensor::from_slice(&all).to_kind(Kind::Float) / divisor as f64).to_kind(Kind::BFloat16).view_dtype(Kind::Int16);
    let v: Vec<i16> = Vec::try_from(&bits).expect("256 bf16 values");
    let mut t = [0i16; 256];
    t.copy_from_slice(&v);
    held.push((divisor, t));
    t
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
    fn the_one_pass_bf16_input_holds_the_tensor_paths_values_in_channels_last_order() {
        let shape = crate::agent::ObsShape { frame: [1, 84, 84], stack: 4, num_actions: 6, divisor: 255 };
        // Every byte value, at every position mod 256, over two observations.
        let bytes: Vec<u8> = (0..2 * shape.obs_bytes()).map(|i| (i * 7 % 256) as u8).collect();
        let want = shape.input(&bytes, 2).to_kind(Kind::BFloat16);
        let got = bf16_channels_last(&bytes, [2, 4, 84, 84], 255);
        assert_eq!(got.size(), want.size());
        assert_eq!(got.kind(), Kind::BFloat16);
        let same = got.view_dtype(Kind::Int16).eq_tensor(&want.view_dtype(Kind::Int16)).all().int64_value(&[]);
        assert_eq!(same, 1, "bit for bit the values of the f32 path converted to bf16");
        // Channels-last: the channel is the innermost stride.
        assert_eq!(got.stride(), [84 * 84 * 4, 1, 84 * 4, 4]);
        // The table is per divisor.
        let ones = bf16_channels_last(&[255, 10], [1, 2, 1, 1], 1).to_kind(Kind::Float);
        assert_eq!(Vec::<f32>::try_from(&ones.flatten(0, -1)).unwrap(), [255.0, 10.0]);
    }

    #[test]
    fn bf16_is_read_from_the_flags_lines_alone() {
        let info = |flags: &str| format!("processor\t: 0\nmodel name\t: A CPU with bf16 in its name\nflags\t\t: {flags}\nbugs\t\t: avx512_bf16\n");
        assert!(lists_bf16(&info("fpu sse2 avx2 avx512f avx512_bf16 avx512_vnni")));
        assert!(lists_bf16(&info("fpu avx2 amx_bf16 amx_tile")));
        // Other flags that merely contain the letters, and the name and bugs lines, do not count.
        assert!(!lists_bf16(&info("fpu sse2 avx2 avx512f avx512_fp16 avx_vnni")));
        assert!(!lists_bf16(&info("fpu avx512_bf16x")));
        assert!(!lists_bf16(""));
    }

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

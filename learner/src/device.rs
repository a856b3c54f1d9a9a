//! The device every tensor of a process lives on, chosen once (`--device`) and handed to
//! everything that makes a tensor; and the one way values leave a tensor for the host
//! ([`host_f32`]), which checks device and dtype instead of assuming them.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// `--device`: where the networks run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceChoice {
    /// The first CUDA device when libtorch sees one (`make setup TORCH=cuda`), else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// The first CUDA device; refused when there is none.
    Cuda,
}

impl DeviceChoice {
    /// Refuses `cuda` where libtorch sees no CUDA device.
    pub fn check(self) -> Result<(), String> {
        if self == DeviceChoice::Cuda && !tch::Cuda::is_available() {
            return Err("--device cuda: libtorch sees no CUDA device (install the CUDA wheel with `make setup TORCH=cuda`, or use --device cpu)".into());
        }
        Ok(())
    }

    /// The device (after [`DeviceChoice::check`]).
    pub fn device(self) -> Device {
        match self {
            DeviceChoice::Auto => Device::cuda_if_available(),
            DeviceChoice::Cpu => Device::Cpu,
            DeviceChoice::Cuda => Device::Cuda(0),
        }
    }
}

/// `t`'s values as a contiguous CPU f32 tensor: moved off the device and converted only
/// when they are not that already, so a raw copy out of it is sound.
pub fn host_f32(t: &Tensor) -> Tensor {
    let mut h = t.detach();
    if h.device() != Device::Cpu {
        h = h.to_device(Device::Cpu);
    }
    if h.kind() != Kind::Float {
        h = h.to_kind(Kind::Float);
    }
    h.contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_leave_a_tensor_as_cpu_f32_whatever_it_held() {
        let d = Tensor::from_slice(&[1.5f64, -2.0, 3.25]).view([3, 1]).transpose(0, 1);
        let h = host_f32(&d);
        assert_eq!((h.device(), h.kind(), h.is_contiguous()), (Device::Cpu, Kind::Float, true));
        assert_eq!(Vec::<f32>::try_from(h.flatten(0, -1)).unwrap(), vec![1.5, -2.0, 3.25]);
        assert_eq!(DeviceChoice::Cpu.device(), Device::Cpu);
        // Auto never names a device libtorch cannot use.
        assert!(DeviceChoice::Auto.check().is_ok());
        assert_eq!(DeviceChoice::Cuda.check().is_ok(), tch::Cuda::is_available());
    }
}

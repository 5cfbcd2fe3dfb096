//! Where a run's tensors live: `--device cpu|cuda|cuda:N`.
//!
//! The rule everywhere: data is read and batched on the CPU (files, windows, sequences), and moved
//! to the device where it meets a model; parameters, optimiser state and every tensor a model
//! makes live on the model's device; results come back to the CPU only to be written. Small
//! double-precision solves (ridge alignments, statistics) stay on the CPU.

use std::fmt;
use std::str::FromStr;
use tch::Device;

/// A device asked for by name that this process cannot use.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("device {given:?}: expected cpu, cuda or cuda:N")]
    Name { given: String },
    #[error("device {given:?}: no CUDA device is visible to libtorch (tch::Cuda::device_count() = 0): the libtorch this binary links is CPU-only, or no GPU is present; build with LIBTORCH pointing at a CUDA libtorch (README, \"libtorch\")")]
    NoCuda { given: String },
    #[error("device {given:?}: only {count} CUDA device(s) visible (cuda:0 .. cuda:{})", count.saturating_sub(1))]
    Ordinal { given: String, count: i64 },
}

/// A device that was checked to exist when it was parsed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ComputeDevice(Device);

impl ComputeDevice {
    pub const CPU: ComputeDevice = ComputeDevice(Device::Cpu);

    /// The libtorch device.
    pub fn tch(self) -> Device {
        self.0
    }

    pub fn is_cuda(self) -> bool {
        matches!(self.0, Device::Cuda(_))
    }
}

impl Default for ComputeDevice {
    fn default() -> Self {
        Self::CPU
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Device::Cuda(n) => write!(f, "cuda:{n}"),
            _ => write!(f, "cpu"),
        }
    }
}

impl FromStr for ComputeDevice {
    type Err = DeviceError;

    /// `cpu`, `cuda` (the first GPU) or `cuda:N`; a CUDA device must be visible now.
    fn from_str(s: &str) -> Result<Self, DeviceError> {
        let given = s.to_string();
        let ordinal = match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => return Ok(Self::CPU),
            "cuda" => 0,
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse::<usize>().ok())
                .ok_or(DeviceError::Name {
                    given: given.clone(),
                })?,
        };
        let count = tch::Cuda::device_count();
        if count == 0 {
            return Err(DeviceError::NoCuda { given });
        }
        if ordinal as i64 >= count {
            return Err(DeviceError::Ordinal { given, count });
        }
        Ok(ComputeDevice(Device::Cuda(ordinal)))
    }
}

/// Waits for the device's queued work (a no-op on the CPU), so a timer measures the work.
pub fn synchronize(device: Device) {
    if let Device::Cuda(n) = device {
        tch::Cuda::synchronize(n as i64);
    }
}

/// The device a benchmark runs on: the `BENCH_DEVICE` environment variable (cpu, cuda, cuda:N),
/// cpu when unset.
pub fn bench_device() -> Result<ComputeDevice, DeviceError> {
    std::env::var("BENCH_DEVICE").map_or(Ok(ComputeDevice::CPU), |v| v.parse())
}

/// The first CUDA device if libtorch sees one, else why not (for tests and benchmarks that run
/// on a GPU where one is present and say so where not).
pub fn first_cuda() -> Result<ComputeDevice, DeviceError> {
    "cuda".parse()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_bad_names_are_refused() {
        assert_eq!("cpu".parse::<ComputeDevice>().unwrap(), ComputeDevice::CPU);
        assert_eq!("CPU".parse::<ComputeDevice>().unwrap().to_string(), "cpu");
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", ""] {
            let e = bad.parse::<ComputeDevice>().unwrap_err();
            assert!(matches!(e, DeviceError::Name { .. }), "{bad}: {e}");
        }
    }

    #[test]
    fn cuda_is_refused_with_the_reason_where_none_is_visible() {
        match first_cuda() {
            Ok(d) => {
                assert!(d.is_cuda());
                assert_eq!(d.to_string(), "cuda:0");
                eprintln!("a CUDA device is visible: {d}");
            }
            Err(e) => {
                assert_eq!(tch::Cuda::device_count(), 0);
                assert!(matches!(e, DeviceError::NoCuda { .. }), "{e}");
                assert!(e.to_string().contains("LIBTORCH"), "{e}");
                let far = "cuda:7".parse::<ComputeDevice>().unwrap_err();
                assert!(matches!(far, DeviceError::NoCuda { .. }), "{far}");
            }
        }
    }
}

//! Choosing the libtorch device from a command-line string.

use tch::Device;

/// A device string that cannot be used on this machine.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Not `cpu`, `cuda` or `cuda:N`.
    #[error("unknown device `{0}` (expected cpu, cuda or cuda:N)")]
    Unknown(String),
    /// CUDA was asked for but libtorch sees no such GPU.
    #[error(
        "device `{requested}` requested but libtorch sees {available} CUDA device(s); build with `--features cuda` after `just setup-gpu`, on a machine with a GPU"
    )]
    Unavailable {
        /// What was asked for.
        requested: String,
        /// How many CUDA devices libtorch reports.
        available: usize,
    },
}

/// Parses `cpu`, `cuda` or `cuda:N` and checks that the device exists. Never falls back to the
/// CPU silently: a run that asked for a GPU and got a CPU would be hours slower without saying so.
///
/// ```
/// assert_eq!(nrseg::device::parse_device("cpu").unwrap(), tch::Device::Cpu);
/// assert!(nrseg::device::parse_device("tpu").is_err());
/// ```
pub fn parse_device(s: &str) -> Result<Device, DeviceError> {
    let index = match s {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse::<usize>().ok())
            .ok_or_else(|| DeviceError::Unknown(s.to_owned()))?,
    };
    let available = tch::Cuda::device_count().max(0) as usize;
    if index >= available {
        return Err(DeviceError::Unavailable { requested: s.to_owned(), available });
    }
    Ok(Device::Cuda(index))
}

//! Where training's tensors live: burn-flex on the CPU, the default and the one backend every
//! build has, or a GPU through cubecl's wgpu runtime (Vulkan, Metal, DX12) in a build with
//! `--features wgpu` — chosen by `train --device`, `serve --training-device` and
//! `bench --backend`. Missions, evaluations and validation never use it: they run on host
//! buffers ([`crate::brain::HostBrain`], rows of a few dozen robots a step are latency-bound),
//! so a model trained on any device is read back into the same host networks.
//!
//! On flex the LSTM's activations are the vectorized kernels (`brain::kernels::activations`); other
//! backends get burn's own `sigmoid` and `tanh`, equal up to the kernels' error (≤ 3.3e−7),
//! their kernels' summation orders (cubecl autotunes which kernels) and their own random
//! stream for the initial weights: a run on a GPU is not the CPU's run to the bit.

use std::fmt;
use std::str::FromStr;

use burn::prelude::Device;
use serde::{Deserialize, Serialize};

/// A burn backend training can run on (`config.json` records which one a model used).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TrainingDevice {
    /// burn-flex on the CPU (every build).
    #[default]
    Flex,
    /// wgpu's default adapter, a high-power GPU first (`--features wgpu`;
    /// `CUBECL_WGPU_DEFAULT_DEVICE`, e.g. `DiscreteGpu(1)`, picks another).
    Wgpu,
    /// burn's deprecated ndarray backend (`--features ndarray`), kept only to compare in the bench.
    Ndarray,
}

impl TrainingDevice {
    pub const ALL: [TrainingDevice; 3] = [Self::Flex, Self::Wgpu, Self::Ndarray];

    pub fn name(self) -> &'static str {
        match self {
            Self::Flex => "flex",
            Self::Wgpu => "wgpu",
            Self::Ndarray => "ndarray",
        }
    }

    /// Whether this build has the backend.
    pub fn is_built(self) -> bool {
        match self {
            Self::Flex => true,
            Self::Wgpu => cfg!(feature = "wgpu"),
            Self::Ndarray => cfg!(feature = "ndarray"),
        }
    }

    /// `devices`' names, comma-separated.
    fn names(devices: impl Iterator<Item = TrainingDevice>) -> String {
        devices.map(Self::name).collect::<Vec<_>>().join(", ")
    }

    /// The burn device (not yet opened: a GPU that is absent fails at its first tensor).
    pub fn device(self) -> anyhow::Result<Device> {
        match self {
            Self::Flex => Ok(Device::flex()),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => Ok(Device::wgpu(burn::prelude::DeviceKind::DefaultDevice)),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            Self::Ndarray => Ok(Device::ndarray()),
            #[allow(unreachable_patterns)]
            other => anyhow::bail!(
                "device '{other}' is not in this build (it has {}): build with `cargo build --release --features {other}`",
                Self::names(Self::ALL.into_iter().filter(|d| d.is_built()))
            ),
        }
    }
}

impl fmt::Display for TrainingDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TrainingDevice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| format!("'{s}' is not a device ({})", Self::names(Self::ALL.into_iter())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_device_reads_back_from_its_name() {
        for d in TrainingDevice::ALL {
            assert_eq!(d.name().parse::<TrainingDevice>(), Ok(d));
            assert_eq!(serde_json::to_string(&d).unwrap(), format!("\"{d}\""));
        }
        assert!("cuda".parse::<TrainingDevice>().is_err());
    }

    #[test]
    fn a_device_missing_from_the_build_says_which_feature_brings_it() {
        assert!(TrainingDevice::Flex.device().is_ok());
        for d in TrainingDevice::ALL.into_iter().filter(|d| !d.is_built()) {
            let err = d.device().unwrap_err().to_string();
            assert!(err.contains(&format!("--features {d}")), "{err}");
        }
    }
}

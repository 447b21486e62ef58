//! Which compute device runs each stage: the network on burn-wgpu or burn-ndarray, the refiner
//! on our WGSL kernels or their CPU twins.
//!
//! `auto` takes a hardware GPU when there is one. On a CPU-only machine it picks burn's ndarray
//! backend and the CPU twins: there, ndarray runs the network several times faster than
//! burn-wgpu on the lavapipe software adapter (measured: 512² matmul 54 vs 7 GFLOP/s), while the
//! tests still run every WGSL kernel on lavapipe.

use std::fmt;
use std::str::FromStr;

use crate::gpu::{GpuContext, GpuError, GpuOptions};

/// A compute device: what the user asked for (`--device`), and, as `Cpu` or `Gpu`, which
/// path a stage ran on (e.g. [`crate::refine::RefinedBatch::device`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// A hardware GPU if present, else the CPU.
    #[default]
    Auto,
    /// The CPU: burn ndarray and the CPU twins.
    Cpu,
    /// wgpu on any adapter, the software one included (for testing the GPU path on a CPU).
    Gpu,
}

impl FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "gpu" | "wgpu" => Ok(Self::Gpu),
            other => Err(format!("unknown device {other:?}: expected auto, cpu or gpu")),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Auto => "auto",
            Self::Cpu => "cpu",
            Self::Gpu => "gpu",
        })
    }
}

/// The resolved device: a wgpu context, or the CPU.
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant, reason = "one per process; boxing would only add a deref")]
pub enum Compute {
    /// Our kernels (and burn-wgpu) on this device.
    Gpu(GpuContext),
    /// CPU twins and burn-ndarray.
    Cpu,
}

impl Compute {
    /// Resolves a choice. `auto` falls back to the CPU where only a software adapter (or none)
    /// exists; `gpu` accepts a software adapter and fails where there is none.
    pub fn resolve(choice: DeviceChoice) -> Result<Self, GpuError> {
        match choice {
            DeviceChoice::Cpu => Ok(Self::Cpu),
            DeviceChoice::Gpu => GpuContext::new(&GpuOptions::from_env()).map(Self::Gpu),
            DeviceChoice::Auto => {
                let opts = GpuOptions { allow_software: false, ..GpuOptions::from_env() };
                Ok(GpuContext::new(&opts).map(Self::Gpu).unwrap_or(Self::Cpu))
            }
        }
    }

    /// The wgpu context, if any.
    pub fn gpu(&self) -> Option<&GpuContext> {
        match self {
            Self::Gpu(g) => Some(g),
            Self::Cpu => None,
        }
    }

    /// The burn device the network runs on: burn-wgpu on our shared wgpu device, or
    /// burn-ndarray on the CPU. Call once per process (burn registers a wgpu setup once).
    pub fn burn_device(
        &self,
    ) -> Result<burn::tensor::Device, crate::gpu::burn_interop::BurnInteropError> {
        match self {
            Self::Gpu(ctx) => crate::gpu::burn_interop::burn_device(ctx),
            #[allow(
                deprecated,
                reason = "burn 0.22 marks ndarray deprecated in favour of flex, which we do not build"
            )]
            Self::Cpu => Ok(burn::tensor::Device::ndarray()),
        }
    }

    /// `n` burn devices for data-parallel training ([`crate::train::train_on`]). One is
    /// [`Self::burn_device`]. More on the GPU: burn's own wgpu devices on the first `n`
    /// discrete GPUs in burn's order (an error where fewer exist; `WGPU_ADAPTER_NAME` does not
    /// apply to them). More on the CPU: `n` handles of the one
    /// ndarray device, whose replicas run in parallel threads on the same cores; that runs
    /// the strategy (tests use it) but is no faster than one device.
    pub fn burn_devices(
        &self,
        n: usize,
    ) -> Result<Vec<burn::tensor::Device>, crate::gpu::burn_interop::BurnInteropError> {
        use crate::gpu::burn_interop::BurnInteropError;
        match (self, n) {
            (_, 0) => Err(BurnInteropError::Init("--devices must be at least 1".into())),
            (_, 1) => Ok(vec![self.burn_device()?]),
            (Self::Gpu(_), n) => {
                // One GPU may show up on several backends (Vulkan, GL): count per backend.
                let adapters = crate::gpu::context::enumerate(&GpuOptions::from_env());
                let mut per_backend = std::collections::BTreeMap::<&str, usize>::new();
                for a in adapters.iter().filter(|a| a.device_type == "DiscreteGpu") {
                    *per_backend.entry(a.backend.as_str()).or_default() += 1;
                }
                let discrete = per_backend.values().copied().max().unwrap_or(0);
                if discrete < n {
                    return Err(BurnInteropError::Init(format!(
                        "{n} devices asked for, this machine has {discrete} discrete GPU(s)"
                    )));
                }
                Ok((0..n)
                    .map(|i| burn::tensor::Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i)))
                    .collect())
            }
            (Self::Cpu, n) => Ok(vec![self.burn_device()?; n]),
        }
    }

    /// One line for logs and reports: which backend runs the network and the refiner.
    pub fn describe(&self) -> String {
        match self {
            Self::Gpu(g) => {
                format!("network: burn-wgpu, refiner: WGSL kernels, on {}", g.summary())
            }
            Self::Cpu => "network: burn-ndarray (CPU), refiner: CPU twins (rayon)".to_string(),
        }
    }
}

//! Which compute device runs each stage: the network on burn-wgpu or a burn CPU backend, the
//! refiner on our WGSL kernels or their CPU twins.
//!
//! `auto` takes a hardware GPU when there is one. On a CPU-only machine it picks a burn CPU
//! backend and the CPU twins: there, burn's CPU backends run the network several times faster
//! than burn-wgpu on the lavapipe software adapter (measured: 512² matmul 54 vs 7 GFLOP/s on
//! ndarray), while the tests still run every WGSL kernel on lavapipe.
//!
//! The CPU backend is [`CpuBackend::Flex`] (burn 0.22's recommended one: SIMD kernels, im2col +
//! gemm convolutions, a rayon pool over every core) unless `OPGP_CPU_BACKEND=ndarray` asks for
//! burn-ndarray (single-threaded here, kept for comparison and as a fallback).

use std::fmt;
use std::str::FromStr;

use crate::gpu::{GpuContext, GpuError, GpuOptions};

/// Whether `device` is burn-flex's (plain or autodiff): layers with a faster flex path
/// ([`crate::model::layers::ConvSame`]) ask.
pub fn is_flex(device: &burn::tensor::Device) -> bool {
    // burn's device equality compares the hardware and ignores the autodiff wrapper.
    let flex = burn::tensor::Device::flex();
    *device == flex || *device == flex.clone().autodiff()
}

/// Why no compute device could be chosen.
#[derive(Debug, thiserror::Error)]
pub enum ComputeError {
    /// `OPGP_CPU_BACKEND` names no backend.
    #[error("{0}")]
    CpuBackend(String),
    /// No wgpu device could be made.
    #[error(transparent)]
    Gpu(#[from] GpuError),
}

/// The environment variable that picks the CPU backend of the network ([`CpuBackend`]).
pub const CPU_BACKEND_ENV: &str = "OPGP_CPU_BACKEND";

/// Which burn backend runs the network on the CPU.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CpuBackend {
    /// burn-flex: SIMD, im2col + gemm convolutions, rayon over every core (the default;
    /// `cargo bench --bench model` and `opgp bench forward|train` measure it against ndarray).
    #[default]
    Flex,
    /// burn-ndarray on one core (what every release before this one used).
    Ndarray,
}

impl CpuBackend {
    /// The backend `OPGP_CPU_BACKEND` names (`flex` or `ndarray`, any case), [`Self::Flex`] when
    /// it is unset or empty; an error naming the valid values otherwise.
    pub fn from_env() -> Result<Self, ComputeError> {
        match std::env::var(CPU_BACKEND_ENV) {
            Ok(v) if !v.trim().is_empty() => v.parse().map_err(ComputeError::CpuBackend),
            _ => Ok(Self::default()),
        }
    }

    /// The burn device of this backend.
    pub fn device(self) -> burn::tensor::Device {
        match self {
            Self::Flex => burn::tensor::Device::flex(),
            #[allow(deprecated, reason = "burn 0.22 marks ndarray deprecated in favour of flex")]
            Self::Ndarray => burn::tensor::Device::ndarray(),
        }
    }

    /// `flex` or `ndarray`, as `OPGP_CPU_BACKEND` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Flex => "flex",
            Self::Ndarray => "ndarray",
        }
    }
}

impl FromStr for CpuBackend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "flex" => Ok(Self::Flex),
            "ndarray" => Ok(Self::Ndarray),
            other => Err(format!("{CPU_BACKEND_ENV}={other:?}: expected flex or ndarray")),
        }
    }
}

impl fmt::Display for CpuBackend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A compute device: what the user asked for (`--device`), and, as `Cpu` or `Gpu`, which
/// path a stage ran on (e.g. [`crate::refine::RefinedBatch::device`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// A hardware GPU if present, else the CPU.
    #[default]
    Auto,
    /// The CPU: a burn CPU backend ([`CpuBackend`]) and the CPU twins.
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
    /// CPU twins and a burn CPU backend.
    Cpu(CpuBackend),
}

impl Compute {
    /// Resolves a choice. `auto` falls back to the CPU where only a software adapter (or none)
    /// exists; `gpu` accepts a software adapter and fails where there is none. The CPU backend
    /// is [`CpuBackend::from_env`]'s (a bad `OPGP_CPU_BACKEND` is an error even where a GPU
    /// would be chosen, so a typo never goes unnoticed).
    pub fn resolve(choice: DeviceChoice) -> Result<Self, ComputeError> {
        let cpu = CpuBackend::from_env()?;
        match choice {
            DeviceChoice::Cpu => Ok(Self::Cpu(cpu)),
            DeviceChoice::Gpu => Ok(GpuContext::new(&GpuOptions::from_env()).map(Self::Gpu)?),
            DeviceChoice::Auto => {
                let opts = GpuOptions { allow_software: false, ..GpuOptions::from_env() };
                Ok(GpuContext::new(&opts).map(Self::Gpu).unwrap_or(Self::Cpu(cpu)))
            }
        }
    }

    /// The CPU with the default backend ([`CpuBackend::Flex`]), whatever the environment says.
    pub fn cpu() -> Self {
        Self::Cpu(CpuBackend::default())
    }

    /// The wgpu context, if any.
    pub fn gpu(&self) -> Option<&GpuContext> {
        match self {
            Self::Gpu(g) => Some(g),
            Self::Cpu(_) => None,
        }
    }

    /// The burn device the network runs on: burn-wgpu on our shared wgpu device, or
    /// the CPU backend. Call once per process (burn registers a wgpu setup once).
    pub fn burn_device(
        &self,
    ) -> Result<burn::tensor::Device, crate::gpu::burn_interop::BurnInteropError> {
        match self {
            Self::Gpu(ctx) => crate::gpu::burn_interop::burn_device(ctx),
            Self::Cpu(backend) => Ok(backend.device()),
        }
    }

    /// `n` burn devices for data-parallel training ([`crate::train::train_on`]). One is
    /// [`Self::burn_device`]. More on the GPU: burn's own wgpu devices on the first `n`
    /// discrete GPUs in burn's order (an error where fewer exist; `WGPU_ADAPTER_NAME` does not
    /// apply to them). More on the CPU: `n` handles of the one CPU device, whose replicas run
    /// in parallel threads on its cores (faster than one with flex, whose elementwise kernels
    /// use one core each: [`Self::parallel_parts`]).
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
            (Self::Cpu(_), n) => Ok(vec![self.burn_device()?; n]),
        }
    }

    /// How many parts a CPU batch is cut into, each in a thread of its own, for the network
    /// (inference: `eval::NetworkStage1::in_parts`; training: data-parallel replicas of
    /// `train::batch_gradients`): the cores available with burn-flex, whose elementwise
    /// kernels use one core each (only its matrix products are multi-threaded); 1 with
    /// burn-ndarray (kept as it ran before) and on the GPU.
    pub fn parallel_parts(&self) -> usize {
        match self {
            Self::Cpu(CpuBackend::Flex) => {
                std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
            }
            Self::Cpu(CpuBackend::Ndarray) | Self::Gpu(_) => 1,
        }
    }

    /// One line for logs and reports: which backend runs the network and the refiner.
    pub fn describe(&self) -> String {
        match self {
            Self::Gpu(g) => {
                format!("network: burn-wgpu, refiner: WGSL kernels, on {}", g.summary())
            }
            Self::Cpu(CpuBackend::Flex) => {
                "network: burn-flex (CPU, SIMD, all cores; OPGP_CPU_BACKEND=ndarray for \
                 burn-ndarray), refiner: CPU twins (rayon)"
                    .to_string()
            }
            Self::Cpu(CpuBackend::Ndarray) => {
                "network: burn-ndarray (CPU, one core; OPGP_CPU_BACKEND), refiner: CPU twins \
                 (rayon)"
                    .to_string()
            }
        }
    }
}

//! The one wgpu device of the process: adapter choice, device creation, and what `opgp info`
//! prints.
//!
//! Adapter choice, in order:
//! 1. `WGPU_ADAPTER_NAME` (substring of the adapter name, case-insensitive) and/or
//!    `WGPU_BACKEND` (`vulkan`, `gl`, `metal`, `dx12`, comma separated) from the environment;
//! 2. the best hardware adapter (discrete, then integrated, then virtual GPU);
//! 3. the software adapter (Mesa lavapipe / llvmpipe), if [`GpuOptions::allow_software`].
//!
//! The same device is handed to burn (see [`crate::gpu::burn_interop`]) so that network outputs
//! feed our kernels without a copy through the CPU.

use std::fmt;
use std::sync::Arc;

use super::transfers::TransferCounter;

/// How to pick an adapter. `Default` reads nothing from the environment; use
/// [`GpuOptions::from_env`] for the documented overrides.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GpuOptions {
    /// Backends to enumerate (`WGPU_BACKEND`); all native backends when `None`.
    pub backends: Option<wgpu::Backends>,
    /// Case-insensitive substring the adapter name must contain (`WGPU_ADAPTER_NAME`).
    pub adapter_name: Option<String>,
    /// Accept a CPU (software) adapter when no hardware adapter exists.
    pub allow_software: bool,
    /// Only accept a CPU (software) adapter: what tests use, so that they behave the same on
    /// every machine.
    pub software_only: bool,
}

impl Default for GpuOptions {
    fn default() -> Self {
        Self { backends: None, adapter_name: None, allow_software: true, software_only: false }
    }
}

impl GpuOptions {
    /// Defaults plus the `WGPU_BACKEND` and `WGPU_ADAPTER_NAME` overrides.
    pub fn from_env() -> Self {
        let backends = std::env::var("WGPU_BACKEND")
            .ok()
            .filter(|s| !s.trim().is_empty())
            .map(|s| wgpu::Backends::from_comma_list(&s));
        let adapter_name = std::env::var("WGPU_ADAPTER_NAME").ok().filter(|s| !s.trim().is_empty());
        Self { backends, adapter_name, ..Self::default() }
    }

    /// Options for tests: the software adapter (lavapipe), still honouring the env overrides.
    pub fn software() -> Self {
        Self { software_only: true, ..Self::from_env() }
    }
}

/// Why no device could be made.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter passed the filters. `seen` lists what was enumerated.
    #[error("no suitable wgpu adapter ({reason}); adapters seen: {seen}")]
    NoAdapter {
        /// Which filter rejected them.
        reason: String,
        /// One line per adapter found.
        seen: String,
    },
    /// The adapter refused the device request.
    #[error("wgpu device request failed on {adapter}: {source}")]
    RequestDevice {
        /// Adapter name.
        adapter: String,
        /// wgpu's error.
        #[source]
        source: wgpu::RequestDeviceError,
    },
}

/// A GPU operation that failed after the device was made: a validation error, a lost device,
/// a failed readback. Each variant keeps wgpu's error as its source.
#[derive(Debug, thiserror::Error)]
pub enum GpuRunError {
    /// Work inside a validation error scope was invalid (a bad binding, a dispatch too large).
    #[error("{what}: validation failed")]
    Validation {
        /// What was being recorded or submitted.
        what: String,
        /// wgpu's validation error.
        #[source]
        source: wgpu::Error,
    },
    /// Waiting for the queue failed (device lost, timeout).
    #[error("waiting for the GPU failed")]
    Poll(#[source] wgpu::PollError),
    /// The map callback was dropped without an answer (device lost).
    #[error("the readback's map callback was dropped")]
    MapDropped(#[source] std::sync::mpsc::RecvError),
    /// Mapping the staging buffer failed.
    #[error("mapping the readback buffer failed")]
    Map(#[source] wgpu::BufferAsyncError),
    /// The mapped range could not be viewed.
    #[error("viewing the mapped readback buffer failed")]
    MappedRange(#[source] wgpu::MapRangeError),
}

/// One adapter as enumerated, for `opgp info` and error messages.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    /// Adapter name, e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`.
    pub name: String,
    /// `Vulkan`, `Gl`, ...
    pub backend: String,
    /// `DiscreteGpu`, `IntegratedGpu`, `Cpu`, ...
    pub device_type: String,
    /// Driver name and info.
    pub driver: String,
}

impl AdapterSummary {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        Self {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
        }
    }
}

impl fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} [{} {}] {}", self.name, self.backend, self.device_type, self.driver)
    }
}

/// The process's wgpu instance, adapter, device and queue.
#[derive(Clone, Debug)]
pub struct GpuContext {
    /// The instance the adapter came from (burn needs it for its `WgpuSetup`).
    pub instance: wgpu::Instance,
    /// The chosen adapter.
    pub adapter: wgpu::Adapter,
    /// The device shared by our kernels and burn.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// What the adapter reports about itself.
    pub info: wgpu::AdapterInfo,
    /// Bytes moved between host and device through this context (shared by its clones).
    pub transfers: Arc<TransferCounter>,
}

/// Rank of an adapter type: lower is better. Software adapters come last.
fn preference(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn make_instance(backends: Option<wgpu::Backends>) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if let Some(b) = backends {
        desc.backends = b;
    }
    wgpu::Instance::new(desc)
}

/// Every adapter the instance can see, in enumeration order.
pub fn enumerate(options: &GpuOptions) -> Vec<AdapterSummary> {
    let instance = make_instance(options.backends);
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    adapters.iter().map(|a| AdapterSummary::of(&a.get_info())).collect()
}

impl GpuContext {
    /// Picks an adapter as the module docs describe and creates the device with the adapter's
    /// full limits and features (what cubecl requests, so burn's kernels run on it).
    pub fn new(options: &GpuOptions) -> Result<Self, GpuError> {
        let instance = make_instance(options.backends);
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let seen = || {
            let v: Vec<String> =
                adapters.iter().map(|a| AdapterSummary::of(&a.get_info()).to_string()).collect();
            if v.is_empty() { "none".to_string() } else { v.join("; ") }
        };
        let name_filter = options.adapter_name.as_ref().map(|n| n.to_lowercase());
        let mut candidates: Vec<&wgpu::Adapter> = adapters
            .iter()
            .filter(|a| {
                let info = a.get_info();
                let name_ok =
                    name_filter.as_ref().is_none_or(|n| info.name.to_lowercase().contains(n));
                let is_cpu = info.device_type == wgpu::DeviceType::Cpu;
                let kind_ok = if options.software_only {
                    is_cpu
                } else {
                    options.allow_software || !is_cpu || name_filter.is_some()
                };
                name_ok && kind_ok
            })
            .collect();
        // Stable sort: among equal types the enumeration order (Vulkan before GL) decides.
        candidates.sort_by_key(|a| preference(a.get_info().device_type));
        let Some(adapter) = candidates.first().map(|a| (*a).clone()) else {
            let reason = match (&options.adapter_name, options.software_only) {
                (Some(n), _) => format!("none is named like {n:?}"),
                (None, true) => "no software adapter; install mesa-vulkan-drivers".to_string(),
                (None, false) => {
                    "no hardware adapter and software adapters not allowed".to_string()
                }
            };
            return Err(GpuError::NoAdapter { reason, seen: seen() });
        };
        let info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("opgp"),
            // The same set cubecl's WGSL path asks for, so burn accepts this device.
            required_features:
                adapter.features().difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS),
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|source| GpuError::RequestDevice { adapter: info.name.clone(), source })?;
        log::info!("gpu: using {}", AdapterSummary::of(&info));
        Ok(Self { instance, adapter, device, queue, info, transfers: Arc::default() })
    }

    /// The software adapter for tests, or `None` (with a note on stderr) where there is none.
    /// Set `OPGP_REQUIRE_GPU=1` to turn a missing adapter into a panic (CI does), so that a
    /// broken lavapipe install fails loudly instead of skipping every GPU test.
    pub fn for_tests() -> Option<Self> {
        match Self::new(&GpuOptions::software()) {
            Ok(ctx) => Some(ctx),
            Err(e) if std::env::var_os("OPGP_REQUIRE_GPU").is_some() => {
                panic!("OPGP_REQUIRE_GPU is set but no software adapter is usable: {e}")
            }
            Err(e) => {
                eprintln!("GPU tests skipped: {e}");
                None
            }
        }
    }

    /// A one-line description of the chosen adapter.
    pub fn summary(&self) -> AdapterSummary {
        AdapterSummary::of(&self.info)
    }

    /// True when the adapter is a CPU (software) rasteriser such as lavapipe.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Blocks until all submitted work is done.
    pub fn wait_idle(&self) {
        // A lost device has nothing left to wait for: ignore the error.
        let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
    }
}

//! The trained network as [`Stage1`]: samples → tensors → `Opgp::forward` → probabilities,
//! plans and scores on the host.
//!
//! On the GPU ([`NetworkStage1::on_gpu`]) the outputs also stay on the device for stage 2
//! ([`super::stage2_device`]): the probabilities are read back for Table II, the plans and
//! scores for Table I, but the flow is not (stage 2 reads it in place), and every byte handed
//! to burn or read back from it is counted on the GPU context's transfer counter.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

use super::EvalError;
use super::stage1::{Stage1, Stage1Output};
use super::stage2_device::DeviceStage1;
use crate::features::Sample;
use crate::gpu::TransferCounter;
use crate::model::batching::host_input;
use crate::model::input::HostInput;
use crate::model::{ModelInput, Opgp, OpgpConfig, OpgpOutput};
use crate::shapes::N_CURRENT_CLASSES;
use crate::train::{TrainError, load_run};

/// The bundled model (a run folder, relative to the project root): `assets/configs/small.toml`
/// trained on 3,000 synthetic scenes (its README.md has the commands and the numbers).
pub const BUNDLED_MODEL: &str = "assets/models/small";

/// The bundled DIM-OPGP baseline (`assets/configs/dim.toml`, same data and schedule as
/// [`BUNDLED_MODEL`]; `opgp eval --compare`).
pub const BUNDLED_DIM_MODEL: &str = "assets/models/dim";

/// The bundled occupancy-only baseline (`assets/configs/occupancy-only.toml`;
/// `opgp eval --compare`).
pub const BUNDLED_OCCUPANCY_ONLY_MODEL: &str = "assets/models/occupancy-only";

/// A trained [`Opgp`] on a burn device.
pub struct NetworkStage1 {
    model: Opgp,
    config: OpgpConfig,
    device: Device,
    run: PathBuf,
    /// Set on the GPU: where transfers are counted, and the outputs stay on the device.
    transfers: Option<Arc<TransferCounter>>,
    /// On the CPU: how many parts a batch is cut into, each run from samples to host outputs
    /// in a thread of its own ([`Self::in_parts`]).
    parts: usize,
}

impl NetworkStage1 {
    /// Loads a run folder written by `opgp train` (its `config.toml` and
    /// `checkpoint/model.bpk`) onto `device`.
    pub fn load(run: &Path, device: Device) -> Result<Self, TrainError> {
        let (model, config) = load_run(run, &device)?;
        Ok(Self { model, config, device, run: run.to_path_buf(), transfers: None, parts: 1 })
    }

    /// Marks the device as the GPU context's burn-wgpu device (`Compute::burn_device`): the
    /// outputs stay on it for stage 2 ([`Stage1Output::device`]) and the bytes moved are
    /// counted on `transfers` (the context's counter).
    pub fn on_gpu(self, transfers: Arc<TransferCounter>) -> Self {
        Self { transfers: Some(transfers), ..self }
    }

    /// On the CPU: cut every batch into `parts` (at most one per sample), each run from the
    /// samples to the host outputs (batch building, forward pass, sigmoid, readback) in a
    /// thread of its own ([`crate::compute::Compute::parallel_parts`]). Each sample's
    /// outputs do not depend on the others of its batch, so only float rounding in the
    /// matrix products can differ from one pass (`tests/cpu/cpu_backends.rs` bounds it).
    /// Ignored on the GPU.
    pub fn in_parts(self, parts: usize) -> Self {
        Self { parts: parts.max(1), ..self }
    }

    /// The network's config.
    pub fn config(&self) -> &OpgpConfig {
        &self.config
    }

    /// Samples → tensors (their bytes counted on the GPU) → the network's forward pass.
    fn forward(&self, samples: &[Sample]) -> Result<(ModelInput, OpgpOutput), EvalError> {
        let refs: Vec<&Sample> = samples.iter().collect();
        let name = self.name();
        let hi = host_input(&refs, &self.config.input).map_err(|e| EvalError::stage1(&name, e))?;
        if let Some(c) = self.transfers.as_deref() {
            c.to_device(input_bytes(&hi));
        }
        let input =
            hi.to_tensors(&self.config, &self.device).map_err(|e| EvalError::stage1(&name, e))?;
        let out = self.model.forward(&input);
        Ok((input, out))
    }
}

/// A tensor read back to the host, its bytes counted on `transfers`.
fn host<const D: usize>(
    name: &str,
    t: Tensor<D>,
    transfers: Option<&TransferCounter>,
) -> Result<Vec<f32>, EvalError> {
    let v = t.into_data().try_to_vec::<f32>().map_err(|e| {
        EvalError::stage1(name.to_string(), format!("reading the network output: {e:?}"))
    })?;
    if let Some(c) = transfers {
        c.from_device(4 * v.len() as u64);
    }
    Ok(v)
}

/// Bytes of a batch's network inputs as they are handed to burn (f32 each).
fn input_bytes(hi: &HostInput) -> u64 {
    let n = hi.visual.len()
        + hi.agents.len()
        + hi.agents_mask.len()
        + hi.lanes.len()
        + hi.lanes_mask.len()
        + hi.crosswalks.len()
        + hi.crosswalks_mask.len()
        + hi.ego_state.len()
        + hi.route.len()
        + hi.route_offset.len();
    4 * n as u64
}

impl NetworkStage1 {
    /// `run` on contiguous parts of `samples` in parallel threads (one part where
    /// [`Self::in_parts`] asked for none, on the GPU, or for a single sample), in order.
    fn on_parts<T: Send>(
        &self,
        samples: &[Sample],
        run: impl Fn(&[Sample]) -> Result<T, EvalError> + Sync,
    ) -> Result<Vec<T>, EvalError> {
        let parts = if self.transfers.is_some() { 1 } else { self.parts };
        let ranges = crate::model::part_ranges(samples.len(), parts);
        if ranges.len() <= 1 {
            return Ok(vec![run(samples)?]);
        }
        std::thread::scope(|scope| {
            let handles: Vec<_> =
                ranges.into_iter().map(|r| scope.spawn(|| run(&samples[r]))).collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(EvalError::stage1(self.name(), "a stage-1 worker thread panicked"))
                    })
                })
                .collect()
        })
    }

    /// Stage 1 of `samples` in one pass, every output read back (the CPU path).
    fn predict_host(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        let name = self.name();
        let (_, out) = self.forward(samples)?;
        let Some(plan) = out.plan else {
            return Err(no_planning_head(&name));
        };
        let g = self.config.input.output_grid;
        let flow = match out.flow {
            Some(f) => host(&name, f, None)?,
            None => Vec::new(),
        };
        Ok(Stage1Output::from_flat(
            self.config.plan.modes,
            g,
            g,
            host(&name, sigmoid(out.occupancy), None)?,
            &host(&name, plan.plans, None)?,
            host(&name, plan.scores, None)?,
        )?
        .with_flow(flow))
    }
}

/// The error of a network without a planning head asked for plans.
fn no_planning_head(name: &str) -> EvalError {
    EvalError::stage1(
        name,
        "this network has no planning head (plan.head = \"none\", occupancy only): \
         it can only be scored for occupancy (`opgp eval --compare` uses it so)",
    )
}

impl Stage1 for NetworkStage1 {
    fn name(&self) -> String {
        self.run.display().to_string()
    }

    fn predict_occupancy(&self, samples: &[Sample]) -> Result<Vec<f32>, EvalError> {
        let parts = self.on_parts(samples, |part| {
            let (_, out) = self.forward(part)?;
            host(&self.name(), sigmoid(out.occupancy), self.transfers.as_deref())
        })?;
        Ok(parts.concat())
    }

    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        if self.transfers.is_none() {
            let parts = self.on_parts(samples, |part| self.predict_host(part))?;
            return Stage1Output::concat(parts);
        }
        let name = self.name();
        let counter = self.transfers.as_deref();
        let (input, out) = self.forward(samples)?;
        let Some(plan) = out.plan else {
            return Err(no_planning_head(&name));
        };
        let g = self.config.input.output_grid;
        let occupancy = sigmoid(out.occupancy);
        // On the GPU the flow stays there: stage 2 reads it in place.
        let flow = match (&out.flow, counter) {
            (Some(f), None) => host(&name, f.clone(), None)?,
            _ => Vec::new(),
        };
        let host_out = Stage1Output::from_flat(
            self.config.plan.modes,
            g,
            g,
            host(&name, occupancy.clone(), counter)?,
            &host(&name, plan.plans, counter)?,
            host(&name, plan.scores, counter)?,
        )?
        .with_flow(flow);
        let current = self.config.current_class_channels();
        Ok(match &self.transfers {
            Some(t)
                if current.len() == N_CURRENT_CLASSES && current.end <= input.visual.dims()[1] =>
            {
                host_out.with_device(DeviceStage1::new(
                    occupancy,
                    out.flow,
                    input.visual.narrow(1, current.start, N_CURRENT_CLASSES),
                    self.device.clone(),
                    t.clone(),
                ))
            }
            _ => host_out,
        })
    }
}

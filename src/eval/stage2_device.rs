//! Stage 2 fed from the device: with the network on burn-wgpu and the refiner on the same
//! wgpu device, the published post-processing of the network's output (flow warp, per-class
//! thresholds, the SDC's own cells zeroed) runs as the `stage2_occupancy` kernel on burn's
//! output buffers in place, and the refiner's kernels read the grid it writes. Only the
//! problems' own numbers go up (reference-line samples, ego state, targets, the SDC's box as a
//! few bits) and only the refined positions and summaries come down: no occupancy byte
//! crosses the bus for stage 2.
//!
//! [`DeviceStage1`] is what the network leaves on the device for this ([`super::Stage1Output::device`]):
//! the sigmoid probabilities, the flow and the current step's three class planes of the
//! network's visual input (stage 2's frame 0 and the origin of the first warp). [`DeviceStage2::build`] decides
//! whether the device path applies to a batch (a refiner with a GPU, the network's outputs on
//! it, network occupancy, the 128 grid, bindings within the device's limits) and otherwise
//! returns `None`, so the caller takes the host path ([`super::stage2::build_refine_batch`],
//! the reference). Both paths compute the same cells ([`super::stage2::predicted_cell`] is
//! the kernel's CPU twin).

use std::fmt;
use std::sync::Arc;

use burn::tensor::{Device, Tensor};
use rayon::prelude::*;

use super::config::OccupancySource;
use super::stage1::Stage1Output;
use super::stage2::{Stage2Scene, refine_problem};
use super::{EvalConfig, EvalError};
use crate::features::Sample;
use crate::gpu::TransferCounter;
use crate::gpu::buffers::max_binding;
use crate::gpu::burn_interop::{BurnInteropError, tensor_buffer};
use crate::refine::gpu::DeviceOccupancy;
use crate::refine::layout::{Stage2Params, Stage2Problem};
use crate::refine::{RefineProblem, RefinedBatch, Refiner};
use crate::shapes::{GRID_PIXELS, GRID_SIZE, N_CLASSES, N_CURRENT_CLASSES, N_PRED_FRAMES};

/// The network's outputs left on the device by stage 1 (burn-wgpu tensors), shared by the
/// clones of a [`Stage1Output`].
#[derive(Clone)]
pub struct DeviceStage1 {
    inner: Arc<DeviceTensors>,
}

struct DeviceTensors {
    /// `[B, 4, 5, H, W]` probabilities (after the sigmoid).
    occupancy: Tensor<5>,
    /// `[B, 2, 5, H, W]` backward flow, when the model has a flow head.
    flow: Option<Tensor<5>>,
    /// `[B, 3, H, W]` the current observed occupancy: the current step's vehicle,
    /// pedestrian and cyclist planes of the network's visual input (SDC removed).
    current: Tensor<4>,
    /// The burn device they live on.
    device: Device,
    /// Where reads back to the host are counted.
    transfers: Arc<TransferCounter>,
}

impl fmt::Debug for DeviceStage1 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DeviceStage1")
            .field("occupancy", &self.inner.occupancy.shape())
            .field("flow", &self.inner.flow.as_ref().map(Tensor::shape))
            .field("current", &self.inner.current.shape())
            .finish()
    }
}

/// Two handles are equal when they share the tensors (a clone of the same output).
impl PartialEq for DeviceStage1 {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.inner, &other.inner)
    }
}

impl DeviceStage1 {
    /// Wraps stage 1's device tensors: `occupancy` `[B, 4, 5, H, W]` probabilities, `flow`
    /// `[B, 2, 5, H, W]`, `current` `[B, 3, H, W]` (the current step's class planes of the
    /// network's visual input, `eval::stage1::current_occupancy` of each sample), all on `device` (burn-wgpu); host reads of
    /// them are counted on `transfers`.
    pub fn new(
        occupancy: Tensor<5>,
        flow: Option<Tensor<5>>,
        current: Tensor<4>,
        device: Device,
        transfers: Arc<TransferCounter>,
    ) -> Self {
        Self { inner: Arc::new(DeviceTensors { occupancy, flow, current, device, transfers }) }
    }

    /// Whether the model predicted flow.
    pub fn has_flow(&self) -> bool {
        self.inner.flow.is_some()
    }

    /// The flow read back to the host, `[B][2][5][H][W]` (empty without a flow head), for the
    /// host path of stage 2 (closed loop, pictures); counted as a transfer.
    pub fn read_flow(&self) -> Result<Vec<f32>, EvalError> {
        let Some(f) = &self.inner.flow else { return Ok(Vec::new()) };
        let v = f.clone().into_data().try_to_vec::<f32>().map_err(|e| {
            EvalError::Shape(format!("reading the network's flow from the device: {e:?}"))
        })?;
        self.inner.transfers.from_device(4 * v.len() as u64);
        Ok(v)
    }
}

/// The device path of stage 2 for one batch.
pub struct DeviceStage2 {
    /// The samples refined, in batch order.
    pub scenes: Vec<Stage2Scene>,
    /// Samples left out: (index in the evaluated batch, reason).
    pub skips: Vec<(usize, &'static str)>,
    problems: Vec<RefineProblem>,
    stage2: Vec<Stage2Problem>,
    ego_bits: Vec<u32>,
    params: Stage2Params,
    tensors: DeviceStage1,
}

/// The SDC's own cells at the current step as a bounding box and its bits, appended to `bits`
/// (what the kernel's `free` reads; the CPU twin reads the plane itself).
fn ego_box(sample: &Sample, bits: &mut Vec<u32>) -> (u32, u32, u32, u32, u32) {
    let h = &sample.history_ego;
    if h.planes == 0 {
        return (0, 0, 0, 0, bits.len() as u32);
    }
    let plane = h.plane_u8(h.planes - 1);
    let w = h.width.max(1);
    let (mut r0, mut r1, mut c0, mut c1) = (usize::MAX, 0, usize::MAX, 0);
    for (cell, _) in plane.iter().enumerate().filter(|(_, v)| **v != 0) {
        let (r, c) = (cell / w, cell % w);
        (r0, r1, c0, c1) = (r0.min(r), r1.max(r), c0.min(c), c1.max(c));
    }
    let start = bits.len() as u32;
    if r0 == usize::MAX {
        return (0, 0, 0, 0, start);
    }
    let (rows, cols) = (r1 - r0 + 1, c1 - c0 + 1);
    let mut words = vec![0u32; (rows * cols).div_ceil(32)];
    for r in 0..rows {
        for c in 0..cols {
            if plane[(r0 + r) * w + c0 + c] != 0 {
                let bit = r * cols + c;
                words[bit / 32] |= 1 << (bit % 32);
            }
        }
    }
    bits.extend(words);
    (r0 as u32, c0 as u32, rows as u32, cols as u32, start)
}

impl DeviceStage2 {
    /// The device path's inputs for `samples` (stage-1 output `out`, already validated), or
    /// `None` where it does not apply (see the module docs) and the host path must run.
    pub fn build(
        samples: &[Sample],
        out: &Stage1Output,
        cfg: &EvalConfig,
        refiner: &Refiner<'_>,
    ) -> Result<Option<Self>, EvalError> {
        let (Some(ctx), Some(tensors)) = (refiner.gpu(), out.device.as_ref()) else {
            return Ok(None);
        };
        let Some(first) = samples.first() else { return Ok(None) };
        let hist = &first.history;
        let layout_ok = cfg.occupancy_source == OccupancySource::Network
            && out.height * out.width == GRID_PIXELS
            && hist.height == GRID_SIZE as usize
            && hist.width == GRID_SIZE as usize
            && hist.planes >= N_CURRENT_CLASSES
            && samples.iter().all(|s| {
                s.history.planes == hist.planes
                    && s.history_ego.planes == hist.planes / N_CURRENT_CLASSES
                    && s.history_ego.plane_len() == GRID_PIXELS
            });
        let t = &tensors.inner;
        let current = t.current.dims();
        let occ = t.occupancy.dims();
        let shapes_ok = current == [samples.len(), N_CURRENT_CLASSES, out.height, out.width]
            && occ == [samples.len(), N_CLASSES, N_PRED_FRAMES, out.height, out.width];
        let limit = max_binding(ctx);
        let fits = |elements: usize| (elements as u64) * 4 <= limit;
        let sizes_ok = fits(t.occupancy.shape().num_elements())
            && fits(t.current.shape().num_elements())
            && t.flow.as_ref().is_none_or(|f| fits(f.shape().num_elements()));
        if !(layout_ok && shapes_ok && sizes_ok) {
            return Ok(None);
        }
        let built: Vec<_> =
            samples.par_iter().enumerate().map(|(b, s)| refine_problem(s, out, b, cfg)).collect();
        let mut me = Self {
            scenes: Vec::new(),
            skips: Vec::new(),
            problems: Vec::new(),
            stage2: Vec::new(),
            ego_bits: Vec::new(),
            params: Stage2Params {
                grid_size: GRID_SIZE,
                n_channels: N_CURRENT_CLASSES as u32,
                current_channel: 0,
                flow_warp: u32::from(cfg.flow_warp && t.flow.is_some()),
                threshold: cfg.occupancy_threshold,
                vru_gain: cfg.vru_gain,
                floor: cfg.occupancy_floor,
                ..Stage2Params::default()
            },
            tensors: tensors.clone(),
        };
        for (b, r) in built.into_iter().enumerate() {
            match r {
                Ok(problem) => {
                    let (ego_row0, ego_col0, ego_rows, ego_cols, ego_bits) =
                        ego_box(&samples[b], &mut me.ego_bits);
                    me.stage2.push(Stage2Problem {
                        sample: b as u32,
                        ego_row0,
                        ego_col0,
                        ego_rows,
                        ego_cols,
                        ego_bits,
                        ..Stage2Problem::default()
                    });
                    me.problems.push(problem.clone());
                    me.scenes.push(Stage2Scene { sample: b, problem });
                }
                Err(reason) => me.skips.push((b, reason)),
            }
        }
        Ok(Some(me))
    }

    /// Refines the batch on the device: binds the network's buffers in place, then
    /// `stage2_occupancy` → gather → cost → Gauss-Newton in one submission, one readback.
    /// `None` when no sample had a problem to refine.
    pub fn refine(&self, refiner: &Refiner<'_>) -> Result<Option<RefinedBatch>, EvalError> {
        if self.problems.is_empty() {
            return Ok(None);
        }
        self.on_device(|d| Ok(refiner.refine_on_device(&self.problems, d)?)).map(Some)
    }

    /// The u8 occupancy grids `[n][6][H][W]` the device path refines against, one per
    /// [`Self::scenes`] entry, read back: for comparing with the CPU twin
    /// ([`super::stage2::stage2_occupancy`]).
    pub fn grids(&self, refiner: &Refiner<'_>) -> Result<Vec<u8>, EvalError> {
        if self.problems.is_empty() {
            return Ok(Vec::new());
        }
        self.on_device(|d| Ok(refiner.stage2_grids(d)?))
    }

    /// Binds the network's buffers in place and hands them to `f`.
    fn on_device<T>(
        &self,
        f: impl FnOnce(&DeviceOccupancy<'_>) -> Result<T, EvalError>,
    ) -> Result<T, EvalError> {
        let t = &self.tensors.inner;
        let occupancy = tensor_buffer(&t.occupancy)?;
        // A view of the visual input: made dense on the device here.
        let current = tensor_buffer(&t.current)?;
        // The flow is a view of the head's output: made dense on the device here.
        let flow = match &t.flow {
            Some(f) if self.params.flow_warp == 1 => Some(tensor_buffer(f)?),
            _ => None,
        };
        // burn's pending work (the forward pass, those copies) lands on the shared queue first.
        t.device.sync().map_err(|e| BurnInteropError::Sync(format!("{e:?}")))?;
        let device = DeviceOccupancy {
            params: self.params,
            problems: &self.stage2,
            ego_bits: &self.ego_bits,
            occupancy: occupancy.binding(),
            flow: flow.as_ref().map(|f| f.binding()),
            current: current.binding(),
        };
        f(&device)
    }
}

//! Host side of `shaders/stage2_occupancy.wgsl`: the network's outputs, bound in place from
//! burn's buffers, → the refiner's u8 occupancy grid on the device (CPU twin:
//! [`crate::eval::stage2::stage2_occupancy`], cell by cell
//! [`crate::eval::stage2::predicted_cell`]). This module knows buffers, not samples: the
//! evaluation builds the [`Stage2Problem`]s and binds the tensors
//! (`eval::stage2_device`).
//!
//! # Bindings
//! 0 uniform [`Stage2Params`]; 1 problems `[n]` [`Stage2Problem`] (indexed by
//! `problem_offset + b`; phase 0 writes `present`); 2 ego bits; 3 occupancy probabilities
//! `[B_net][4][5][H][W]` f32; 4 flow `[B_net][2][5][H][W]` f32 (any buffer when
//! `flow_warp` is 0); 5 current observed occupancy `[B_net][C][H][W]` f32 (the current step's
//! class planes of the network's visual input, from channel `current_channel`); 6 grid `[n][6][H][W]` u8 packed
//! four per u32 (local problem index). Dispatch: phase 0 (n, 1, 1), phase 1
//! (⌈6·H·W/4/64⌉, n, 1), in one compute pass.

use crate::gpu::GpuContext;
use crate::gpu::buffers::{MAX_WORKGROUPS_PER_DIM, bind_group, uniform, workgroups};
use crate::refine::RefineError;
use crate::refine::gpu::shaders::ShaderId;
use crate::refine::layout::{Stage2Params, WG_SIZE};
use crate::shapes::{GRID_SIZE, N_FRAMES};

/// The `stage2_occupancy` pipeline.
pub struct Stage2OccupancyKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

/// The buffers one dispatch binds (1..=6 in order).
#[derive(Clone, Debug)]
pub struct Stage2Bindings<'a> {
    /// `[n]` problems.
    pub problems: wgpu::BufferBinding<'a>,
    /// The SDC boxes' bits.
    pub ego_bits: wgpu::BufferBinding<'a>,
    /// The network's occupancy probabilities.
    pub occupancy: wgpu::BufferBinding<'a>,
    /// The network's flow (or any buffer without warp).
    pub flow: wgpu::BufferBinding<'a>,
    /// The current observed occupancy planes.
    pub current: wgpu::BufferBinding<'a>,
    /// The output grid.
    pub grid: wgpu::BufferBinding<'a>,
}

impl Stage2OccupancyKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = ShaderId::Stage2Occupancy.pipeline(&ctx.device, 6);
        Self { pipeline, layout }
    }

    /// Output words per problem: `[6][H][W]` bytes, four per u32.
    pub fn words_per_problem(grid_size: u32) -> u64 {
        (N_FRAMES as u64 * u64::from(grid_size) * u64::from(grid_size)).div_ceil(4)
    }

    /// Records both phases for `params.n_problems` problems (`params.phase` is set here).
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &Stage2Params,
        bindings: &Stage2Bindings<'_>,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<(), RefineError> {
        let words = Self::words_per_problem(params.grid_size);
        let x = workgroups(words, WG_SIZE);
        let (Some(x), true) = (x, params.n_problems <= MAX_WORKGROUPS_PER_DIM) else {
            return Err(RefineError::DispatchTooLarge {
                what: "stage2_occupancy",
                groups: u64::from(params.n_problems).max(words.div_ceil(u64::from(WG_SIZE))),
                limit: MAX_WORKGROUPS_PER_DIM,
            });
        };
        if params.grid_size != GRID_SIZE {
            return Err(RefineError::Shape {
                what: "stage2_occupancy grid side",
                expected: GRID_SIZE as usize,
                got: params.grid_size as usize,
            });
        }
        let groups: Vec<wgpu::BindGroup> = [0u32, 1]
            .iter()
            .map(|&phase| {
                let ub = uniform(
                    ctx,
                    "opgp.stage2_occupancy.params",
                    &Stage2Params { phase, ..*params },
                );
                let b = bindings.clone();
                bind_group(
                    &ctx.device,
                    ShaderId::Stage2Occupancy.label(),
                    &self.layout,
                    &[
                        ub.as_entire_binding(),
                        wgpu::BindingResource::Buffer(b.problems),
                        wgpu::BindingResource::Buffer(b.ego_bits),
                        wgpu::BindingResource::Buffer(b.occupancy),
                        wgpu::BindingResource::Buffer(b.flow),
                        wgpu::BindingResource::Buffer(b.current),
                        wgpu::BindingResource::Buffer(b.grid),
                    ],
                )
            })
            .collect();
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::Stage2Occupancy.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &groups[0], &[]);
        pass.dispatch_workgroups(params.n_problems, 1, 1);
        pass.set_bind_group(0, &groups[1], &[]);
        pass.dispatch_workgroups(x, params.n_problems, 1);
        Ok(())
    }
}

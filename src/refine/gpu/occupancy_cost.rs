//! Host side of `shaders/occupancy_cost.wgsl` (CPU twin: [`crate::refine::cpu::occupancy_cost`]).
//!
//! # Bindings
//! 0 uniform [`FrenetParams`]; 1 mass `[B][6][S]`; 2 pq `[B][6][S+1]` vec2; 3 next
//! `[B][6][S+1]`, all indexed by `problem_offset + b`. Dispatch (⌈n·F/64⌉, 1, 1).

use crate::gpu::GpuContext;
use crate::gpu::buffers::{MAX_WORKGROUPS_PER_DIM, bind_group, uniform, workgroups};
use crate::refine::RefineError;
use crate::refine::gpu::shaders::ShaderId;
use crate::refine::layout::{FrenetParams, WG_SIZE};

/// The `occupancy_cost` pipeline.
pub struct OccupancyCostKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl OccupancyCostKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = ShaderId::OccupancyCost.pipeline(&ctx.device, 3);
        Self { pipeline, layout }
    }

    /// Records one dispatch for `params.n_problems` problems.
    #[allow(clippy::too_many_arguments, reason = "one argument per binding")]
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &FrenetParams,
        mass: &wgpu::Buffer,
        pq: &wgpu::Buffer,
        next: &wgpu::Buffer,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<(), RefineError> {
        let n = u64::from(params.n_problems) * u64::from(params.n_frames);
        let x = workgroups(n, WG_SIZE).ok_or(RefineError::DispatchTooLarge {
            what: "occupancy_cost",
            groups: n.div_ceil(u64::from(WG_SIZE)),
            limit: MAX_WORKGROUPS_PER_DIM,
        })?;
        let ub = uniform(ctx, "opgp.occupancy_cost.params", params);
        let bg = bind_group(
            &ctx.device,
            ShaderId::OccupancyCost.label(),
            &self.layout,
            &[
                ub.as_entire_binding(),
                mass.as_entire_binding(),
                pq.as_entire_binding(),
                next.as_entire_binding(),
            ],
        );
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::OccupancyCost.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(x, 1, 1);
        Ok(())
    }
}

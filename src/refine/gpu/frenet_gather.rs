//! Host side of `shaders/frenet_gather.wgsl` (CPU twin: [`crate::refine::cpu::frenet_gather`]).
//!
//! # Bindings
//! 0 uniform [`FrenetParams`]; 1 problems `[B]`, 2 geometry `[B][S]` vec4 (both indexed by
//! `problem_offset + b`); 3 occupancy `[n][6][128][128]` u8 packed four per u32 (the local
//! chunk); 4 mass `[B][6][S]`. Dispatch (⌈S/64⌉, n, 1).

use crate::gpu::GpuContext;
use crate::gpu::buffers::{MAX_WORKGROUPS_PER_DIM, bind_group, uniform, workgroups};
use crate::refine::RefineError;
use crate::refine::gpu::shaders::ShaderId;
use crate::refine::layout::{FrenetParams, WG_SIZE};

/// The `frenet_gather` pipeline.
pub struct FrenetGatherKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl FrenetGatherKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = ShaderId::FrenetGather.pipeline(&ctx.device, 4);
        Self { pipeline, layout }
    }

    /// Records one dispatch for `params.n_problems` problems. `occupancy` may be a sub-range of
    /// a larger (e.g. burn-owned) buffer.
    #[allow(clippy::too_many_arguments, reason = "one argument per binding")]
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &FrenetParams,
        problems: &wgpu::Buffer,
        geometry: &wgpu::Buffer,
        occupancy: wgpu::BufferBinding<'_>,
        mass: &wgpu::Buffer,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<(), RefineError> {
        let x = workgroups(u64::from(params.n_stations), WG_SIZE);
        let (Some(x), true) = (x, params.n_problems <= MAX_WORKGROUPS_PER_DIM) else {
            return Err(RefineError::DispatchTooLarge {
                what: "frenet_gather",
                groups: u64::from(params.n_problems.max(params.n_stations.div_ceil(WG_SIZE))),
                limit: MAX_WORKGROUPS_PER_DIM,
            });
        };
        let ub = uniform(ctx, "opgp.frenet_gather.params", params);
        let bg = bind_group(
            &ctx.device,
            ShaderId::FrenetGather.label(),
            &self.layout,
            &[
                ub.as_entire_binding(),
                problems.as_entire_binding(),
                geometry.as_entire_binding(),
                wgpu::BindingResource::Buffer(occupancy),
                mass.as_entire_binding(),
            ],
        );
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::FrenetGather.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(x, params.n_problems, 1);
        Ok(())
    }
}

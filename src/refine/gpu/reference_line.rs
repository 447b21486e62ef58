//! Host side of `shaders/reference_line.wgsl` (CPU twin: [`crate::refine::frenet::station_tangent`],
//! as [`crate::refine::ReferenceLine::from_polyline`] applies it).
//!
//! # Bindings
//! 0 uniform [`FrenetParams`]; 1 points `[B][S+2]` vec2 ([`crate::refine::ReferenceLine::samples`]);
//! 2 geometry `[B][S]` vec4 (x, y, t_x, t_y), both indexed by `problem_offset + b`.
//! Dispatch (⌈S/64⌉, n, 1).

use crate::gpu::GpuContext;
use crate::gpu::buffers::{MAX_WORKGROUPS_PER_DIM, bind_group, uniform, workgroups};
use crate::refine::RefineError;
use crate::refine::gpu::shaders::ShaderId;
use crate::refine::layout::{FrenetParams, WG_SIZE};

/// The `reference_line` pipeline.
pub struct ReferenceLineKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl ReferenceLineKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = ShaderId::ReferenceLine.pipeline(&ctx.device, 2);
        Self { pipeline, layout }
    }

    /// Records one dispatch for `params.n_problems` problems.
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &FrenetParams,
        points: &wgpu::Buffer,
        geometry: &wgpu::Buffer,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<(), RefineError> {
        let x = workgroups(u64::from(params.n_stations), WG_SIZE);
        let (Some(x), true) = (x, params.n_problems <= MAX_WORKGROUPS_PER_DIM) else {
            return Err(RefineError::DispatchTooLarge {
                what: "reference_line",
                groups: u64::from(params.n_problems.max(params.n_stations.div_ceil(WG_SIZE))),
                limit: MAX_WORKGROUPS_PER_DIM,
            });
        };
        let ub = uniform(ctx, "opgp.reference_line.params", params);
        let bg = bind_group(
            &ctx.device,
            ShaderId::ReferenceLine.label(),
            &self.layout,
            &[ub.as_entire_binding(), points.as_entire_binding(), geometry.as_entire_binding()],
        );
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::ReferenceLine.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(x, params.n_problems, 1);
        Ok(())
    }
}

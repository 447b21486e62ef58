//! Host side of `shaders/occupancy_cost.wgsl` (CPU twin: [`crate::refine::cpu::occupancy_cost`]).
//!
//! # Bindings
//! 0 uniform [`FrenetParams`]; 1 c_ogm `[n][6][S][D]`; 2 pq `[B][6][S+1]` vec2; 3 i_safe
//! `[B][6]`; 4 flags `[B][6]` (outputs indexed by `problem_offset + b`). Dispatch (F, n, 1).

use crate::gpu::GpuContext;
use crate::gpu::kernels::{
    MAX_WORKGROUPS_PER_DIM, bind_group, make_pipeline, max_binding, output, submit_and_read,
    uniform, upload, validated,
};
use crate::gpu::layout::FrenetParams;
use crate::gpu::shaders::ShaderId;
use crate::refine::RefineError;

/// Outputs of a standalone `occupancy_cost` run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OccupancyCostOutput {
    /// `[B][F][S+1]` (P, Q).
    pub pq: Vec<[f32; 2]>,
    /// `[B][F]` first station with C > ε (S if none).
    pub i_safe: Vec<u32>,
    /// `[B][F]` 1 when a column mass was not finite.
    pub flags: Vec<u32>,
}

/// The `occupancy_cost` pipeline.
pub struct OccupancyCostKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl OccupancyCostKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = make_pipeline(&ctx.device, ShaderId::OccupancyCost, 4);
        Self { pipeline, layout }
    }

    /// Records one dispatch for `params.n_problems` problems.
    #[allow(clippy::too_many_arguments, reason = "one argument per binding")]
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &FrenetParams,
        c_ogm: &wgpu::Buffer,
        pq: &wgpu::Buffer,
        i_safe: &wgpu::Buffer,
        flags: &wgpu::Buffer,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) {
        let ub = uniform(&ctx.device, "opgp.occupancy_cost.params", params);
        let bg = bind_group(
            &ctx.device,
            ShaderId::OccupancyCost.label(),
            &self.layout,
            &[
                ub.as_entire_binding(),
                c_ogm.as_entire_binding(),
                pq.as_entire_binding(),
                i_safe.as_entire_binding(),
                flags.as_entire_binding(),
            ],
        );
        debug_assert!(params.n_problems <= MAX_WORKGROUPS_PER_DIM);
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::OccupancyCost.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(params.n_frames, params.n_problems, 1);
    }

    /// Standalone run over `params.n_problems` problems of `c_ogm` (chunked to fit a binding).
    pub fn run(
        &self,
        ctx: &GpuContext,
        params: &FrenetParams,
        c_ogm: &[f32],
    ) -> Result<OccupancyCostOutput, RefineError> {
        let b = params.n_problems as usize;
        let f_n = params.n_frames as usize;
        let s_n = params.n_stations as usize;
        let cells = f_n * s_n * params.n_lateral as usize;
        let chunk = (max_binding(ctx) / (cells as u64 * 4))
            .clamp(1, u64::from(MAX_WORKGROUPS_PER_DIM)) as usize;
        validated(ctx, "occupancy_cost", || {
            let pq = output(&ctx.device, "opgp.pq", (b * f_n * (s_n + 1) * 8) as u64);
            let i_safe = output(&ctx.device, "opgp.i_safe", (b * f_n * 4) as u64);
            let flags = output(&ctx.device, "opgp.flags", (b * f_n * 4) as u64);
            let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("opgp.occupancy_cost"),
            });
            let mut inputs = Vec::new();
            for lo in (0..b).step_by(chunk) {
                let hi = (lo + chunk).min(b);
                let c = upload(&ctx.device, "opgp.c_ogm", &c_ogm[lo * cells..hi * cells]);
                let p = FrenetParams {
                    n_problems: (hi - lo) as u32,
                    problem_offset: lo as u32,
                    ..*params
                };
                self.encode(ctx, &mut enc, &p, &c, &pq, &i_safe, &flags, None);
                inputs.push(c);
            }
            let bytes = submit_and_read(
                ctx,
                enc,
                &[
                    (&pq, (b * f_n * (s_n + 1) * 8) as u64),
                    (&i_safe, (b * f_n * 4) as u64),
                    (&flags, (b * f_n * 4) as u64),
                ],
            )?;
            Ok(OccupancyCostOutput {
                pq: bytemuck::pod_collect_to_vec(&bytes[0]),
                i_safe: bytemuck::pod_collect_to_vec(&bytes[1]),
                flags: bytemuck::pod_collect_to_vec(&bytes[2]),
            })
        })
    }
}

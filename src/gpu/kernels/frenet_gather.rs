//! Host side of `shaders/frenet_gather.wgsl` (CPU twin: [`crate::refine::cpu::frenet_gather`]).
//!
//! # Bindings
//! 0 uniform [`FrenetParams`]; 1 geometry `[B][S]` vec4 (indexed by `problem_offset + b`);
//! 2 occupancy `[n][4][5][128][128]`; 3 current `[n][3][128][128]`; 4 c_ogm `[n][6][S][D]`.
//! Dispatch (⌈S·D/64⌉, F, n).

use crate::gpu::GpuContext;
use crate::gpu::kernels::{
    MAX_WORKGROUPS_PER_DIM, bind_group, make_pipeline, output, submit_and_read, uniform, upload,
    validated,
};
use crate::gpu::layout::{FrenetParams, WG_SIZE};
use crate::gpu::shaders::ShaderId;
use crate::refine::RefineError;
use crate::shapes::{CURRENT_LEN, OCCUPANCY_LEN};

/// The `frenet_gather` pipeline.
pub struct FrenetGatherKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl FrenetGatherKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = make_pipeline(&ctx.device, ShaderId::FrenetGather, 4);
        Self { pipeline, layout }
    }

    /// Records one dispatch for `params.n_problems` problems. `occupancy` and `current` may be
    /// sub-ranges of larger (e.g. burn-owned) buffers.
    #[allow(clippy::too_many_arguments, reason = "one argument per binding")]
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &FrenetParams,
        geometry: &wgpu::Buffer,
        occupancy: wgpu::BufferBinding<'_>,
        current: wgpu::BufferBinding<'_>,
        c_ogm: &wgpu::Buffer,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) {
        let ub = uniform(&ctx.device, "opgp.frenet_gather.params", params);
        let bg = bind_group(
            &ctx.device,
            ShaderId::FrenetGather.label(),
            &self.layout,
            &[
                ub.as_entire_binding(),
                geometry.as_entire_binding(),
                wgpu::BindingResource::Buffer(occupancy),
                wgpu::BindingResource::Buffer(current),
                c_ogm.as_entire_binding(),
            ],
        );
        let x = (params.n_stations * params.n_lateral).div_ceil(WG_SIZE);
        debug_assert!(x <= MAX_WORKGROUPS_PER_DIM && params.n_problems <= MAX_WORKGROUPS_PER_DIM);
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::FrenetGather.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(x, params.n_frames, params.n_problems);
    }

    /// Standalone run (tests, benches): gathers all `params.n_problems` problems, chunked so that
    /// each binding fits, with one submission and one readback. Returns c_ogm `[B][6][S][D]`.
    pub fn run(
        &self,
        ctx: &GpuContext,
        params: &FrenetParams,
        geometry: &[[f32; 4]],
        occupancy: &[f32],
        current: &[f32],
    ) -> Result<Vec<f32>, RefineError> {
        let b = params.n_problems as usize;
        let cells =
            params.n_frames as usize * params.n_stations as usize * params.n_lateral as usize;
        let per = (OCCUPANCY_LEN * 4).max(cells * 4) as u64;
        let chunk = (crate::gpu::kernels::max_binding(ctx) / per)
            .clamp(1, u64::from(MAX_WORKGROUPS_PER_DIM)) as usize;
        validated(ctx, "frenet_gather", || {
            let geo = upload(&ctx.device, "opgp.geometry", geometry);
            let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("opgp.frenet_gather"),
            });
            let mut outs = Vec::new();
            for lo in (0..b).step_by(chunk.max(1)) {
                let hi = (lo + chunk).min(b);
                let occ = upload(
                    &ctx.device,
                    "opgp.occupancy",
                    &occupancy[lo * OCCUPANCY_LEN..hi * OCCUPANCY_LEN],
                );
                let cur = upload(
                    &ctx.device,
                    "opgp.current",
                    &current[lo * CURRENT_LEN..hi * CURRENT_LEN],
                );
                let out = output(&ctx.device, "opgp.c_ogm", ((hi - lo) * cells * 4) as u64);
                let p = FrenetParams {
                    n_problems: (hi - lo) as u32,
                    problem_offset: params.problem_offset + lo as u32,
                    ..*params
                };
                self.encode(
                    ctx,
                    &mut enc,
                    &p,
                    &geo,
                    occ.as_entire_buffer_binding(),
                    cur.as_entire_buffer_binding(),
                    &out,
                    None,
                );
                outs.push((out, ((hi - lo) * cells * 4) as u64));
            }
            let sources: Vec<(&wgpu::Buffer, u64)> = outs.iter().map(|(b, n)| (b, *n)).collect();
            let bytes = submit_and_read(ctx, enc, &sources)?;
            Ok(bytes.iter().flat_map(|v| bytemuck::pod_collect_to_vec::<u8, f32>(v)).collect())
        })
    }
}

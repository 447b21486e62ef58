//! Host side of `shaders/gauss_newton.wgsl` (CPU twin: [`crate::refine::cpu::gauss_newton`]).
//!
//! # Bindings
//! 0 uniform [`GnParams`]; 1 problems `[B]`; 2 targets `[B][50]` vec2; 3 u_init `[B][100]`;
//! 4 pq `[B][6][S+1]` vec2; 5 flags `[B][6]`; 6 u_out `[B][100]`; 7 summary `[B]`;
//! 8 scratch `[B][3160]` (each problem's 50 x 50 matrix, vectors and solver state).
//! Dispatch (⌈B/64⌉, 1, 1) per phase: init, `max_iterations` x one iteration, finish, all
//! in one compute pass of the same submission (state stays in the scratch buffer).

use crate::gpu::GpuContext;
use crate::gpu::kernels::{
    MAX_WORKGROUPS_PER_DIM, bind_group, make_pipeline, output, submit_and_read, uniform, upload,
    validated,
};
use crate::gpu::layout::{GnParams, GnProblem, GnSummary, WG_SIZE};
use crate::gpu::shaders::ShaderId;
use crate::refine::{N_VARS, RefineError};

/// f32 of per-problem working memory (binding 8); mirrors `const SCRATCH` in the shader.
pub const GN_SCRATCH_F32: usize = 3160;

/// The `gauss_newton` pipeline.
pub struct GaussNewtonKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl GaussNewtonKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = make_pipeline(&ctx.device, ShaderId::GaussNewton, 8);
        Self { pipeline, layout }
    }

    /// Bytes of the scratch buffer (binding 8) for `n` problems.
    pub fn scratch_bytes(n: usize) -> u64 {
        (n * GN_SCRATCH_F32 * 4) as u64
    }

    /// Records one dispatch. `buffers` are bindings 1..=8 in order.
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &GnParams,
        buffers: [&wgpu::Buffer; 8],
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) {
        let x = params.n_problems.div_ceil(WG_SIZE);
        debug_assert!(x <= MAX_WORKGROUPS_PER_DIM);
        let groups: Vec<wgpu::BindGroup> = [0u32, 1, 2]
            .iter()
            .map(|&phase| {
                let ub = uniform(
                    &ctx.device,
                    "opgp.gauss_newton.params",
                    &GnParams { phase, ..*params },
                );
                let mut resources = vec![ub.as_entire_binding()];
                resources.extend(buffers.iter().map(|b| b.as_entire_binding()));
                bind_group(&ctx.device, ShaderId::GaussNewton.label(), &self.layout, &resources)
            })
            .collect();
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(ShaderId::GaussNewton.label()),
            timestamp_writes: timestamps,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &groups[0], &[]);
        pass.dispatch_workgroups(x, 1, 1);
        pass.set_bind_group(0, &groups[1], &[]);
        for _ in 0..params.max_iterations {
            pass.dispatch_workgroups(x, 1, 1);
        }
        pass.set_bind_group(0, &groups[2], &[]);
        pass.dispatch_workgroups(x, 1, 1);
    }

    /// Standalone run (tests, benches): returns (u_out `[B][100]`, summaries `[B]`).
    #[allow(clippy::too_many_arguments, reason = "one argument per binding")]
    pub fn run(
        &self,
        ctx: &GpuContext,
        params: &GnParams,
        problems: &[GnProblem],
        targets: &[[f32; 2]],
        u_init: &[f32],
        pq: &[[f32; 2]],
        flags: &[u32],
    ) -> Result<(Vec<f32>, Vec<GnSummary>), RefineError> {
        let b = params.n_problems as usize;
        validated(ctx, "gauss_newton", || {
            let d = &ctx.device;
            let bufs = [
                upload(d, "opgp.problems", problems),
                upload(d, "opgp.targets", targets),
                upload(d, "opgp.u_init", u_init),
                upload(d, "opgp.pq", pq),
                upload(d, "opgp.flags", flags),
                output(d, "opgp.u_out", (b * N_VARS * 4) as u64),
                output(d, "opgp.summary", (b * std::mem::size_of::<GnSummary>()) as u64),
                output(d, "opgp.gn_scratch", Self::scratch_bytes(b)),
            ];
            let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("opgp.gauss_newton"),
            });
            self.encode(
                ctx,
                &mut enc,
                params,
                [&bufs[0], &bufs[1], &bufs[2], &bufs[3], &bufs[4], &bufs[5], &bufs[6], &bufs[7]],
                None,
            );
            let bytes = submit_and_read(
                ctx,
                enc,
                &[
                    (&bufs[5], (b * N_VARS * 4) as u64),
                    (&bufs[6], (b * std::mem::size_of::<GnSummary>()) as u64),
                ],
            )?;
            Ok((bytemuck::pod_collect_to_vec(&bytes[0]), bytemuck::pod_collect_to_vec(&bytes[1])))
        })
    }
}

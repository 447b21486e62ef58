//! Host side of `shaders/gauss_newton.wgsl` (CPU twin: [`crate::refine::cpu::gauss_newton`]).
//!
//! # Bindings
//! 0 uniform [`GnParams`]; 1 problems `[B]`; 2 targets `[B][50]` vec2; 3 pq `[B][6][S+1]`
//! vec2; 4 next `[B][6][S+1]`; 5 x_init `[B][100]`; 6 x_out `[B][100]`; 7 summary `[B]`;
//! 8 hconst `[100]` vec4 (the constant bands of [`ConstBand`], s then d); 9 scratch
//! `[GN_SLOTS][B]` (the solver state as a structure of arrays).
//! Dispatch (⌈B/64⌉, 1, 1) per phase: init, `max_iterations` x one iteration, finish, all in
//! one compute pass of the same submission (one dispatch per iteration: with the whole loop
//! inside one invocation, llvmpipe left the loop after two iterations without an error).

use crate::gpu::GpuContext;
use crate::gpu::buffers::{MAX_WORKGROUPS_PER_DIM, bind_group, uniform, workgroups};
use crate::refine::RefineError;
use crate::refine::cpu::gauss_newton::ConstBand;
use crate::refine::gpu::shaders::ShaderId;
use crate::refine::layout::{GnParams, WG_SIZE};

/// f32 of solver state per problem (binding 9); mirrors the `S_*` slots in the shader.
pub const GN_SLOTS: usize = 107;

/// The constant bands as the shader reads them: 50 rows of the s band, then 50 of the d band.
pub fn hconst_rows(cb: &ConstBand) -> Vec<[f32; 4]> {
    cb.s.iter().chain(cb.d.iter()).copied().collect()
}

/// The `gauss_newton` pipeline.
pub struct GaussNewtonKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl GaussNewtonKernel {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        let (pipeline, layout) = ShaderId::GaussNewton.pipeline(&ctx.device, 9);
        Self { pipeline, layout }
    }

    /// Bytes of the scratch buffer (binding 9) for `n` problems.
    pub fn scratch_bytes(n: usize) -> u64 {
        (n * GN_SLOTS * 4) as u64
    }

    /// Records the whole solve: `buffers` are bindings 1..=9 in order.
    pub fn encode(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &GnParams,
        buffers: [&wgpu::Buffer; 9],
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<(), RefineError> {
        let x = workgroups(u64::from(params.n_problems), WG_SIZE).ok_or(
            RefineError::DispatchTooLarge {
                what: "gauss_newton",
                groups: u64::from(params.n_problems.div_ceil(WG_SIZE)),
                limit: MAX_WORKGROUPS_PER_DIM,
            },
        )?;
        let groups: Vec<wgpu::BindGroup> = [0u32, 1, 2]
            .iter()
            .map(|&phase| {
                let ub = uniform(ctx, "opgp.gauss_newton.params", &GnParams { phase, ..*params });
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
        Ok(())
    }
}

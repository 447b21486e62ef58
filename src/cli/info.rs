//! `opgp info`: adapters, the chosen one, its limits, whether burn's fusion and autotune are
//! compiled in (the `gpu-fast` feature), and which backends would run.

use opgp::compute::{Compute, DeviceChoice};
use opgp::gpu::{GpuContext, GpuOptions, burn_interop, context};

/// Show the wgpu adapters, the one opgp would use, its limits, and the network backend.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Device policy to resolve (auto, cpu, gpu).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

/// Runs the subcommand.
pub fn run(args: InfoArgs) -> anyhow::Result<()> {
    let options = GpuOptions::from_env();
    println!("opgp {}", env!("CARGO_PKG_VERSION"));
    println!(
        "env: WGPU_BACKEND={:?} WGPU_ADAPTER_NAME={:?}",
        std::env::var("WGPU_BACKEND").ok(),
        std::env::var("WGPU_ADAPTER_NAME").ok()
    );
    let adapters = context::enumerate(&options);
    println!("adapters found: {}", adapters.len());
    for a in &adapters {
        println!("  - {a}");
    }
    match GpuContext::new(&options) {
        Ok(ctx) => {
            let l = ctx.device.limits();
            println!("chosen adapter: {}", ctx.summary());
            println!("  software adapter: {}", ctx.is_software());
            println!("  max_storage_buffer_binding_size: {}", l.max_storage_buffer_binding_size);
            println!("  max_buffer_size: {}", l.max_buffer_size);
            println!(
                "  max_compute_workgroups_per_dimension: {}",
                l.max_compute_workgroups_per_dimension
            );
            println!(
                "  max_compute_invocations_per_workgroup: {}",
                l.max_compute_invocations_per_workgroup
            );
            println!(
                "  max_compute_workgroup_storage_size: {}",
                l.max_compute_workgroup_storage_size
            );
            println!(
                "  max_storage_buffers_per_shader_stage: {}",
                l.max_storage_buffers_per_shader_stage
            );
            println!(
                "  timestamp queries: {}",
                ctx.device.features().contains(wgpu::Features::TIMESTAMP_QUERY)
            );
        }
        Err(e) => println!("chosen adapter: none ({e})"),
    }
    println!(
        "burn fusion + autotune: {}",
        if burn_interop::FUSION_AND_AUTOTUNE {
            "on (built with --features gpu-fast, for hardware GPUs)"
        } else {
            "off (the default, right for the software adapter; --features gpu-fast turns them on)"
        }
    );
    let compute = Compute::resolve(args.device)?;
    println!("--device {}: {}", args.device, compute.describe());
    Ok(())
}

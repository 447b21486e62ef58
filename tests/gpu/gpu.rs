//! The shared wgpu device on the software adapter (lavapipe): adapter choice, burn running on
//! our device, and a hand-written WGSL kernel reading and writing burn tensors' buffers in
//! place, with no copy through the CPU.

use std::sync::LazyLock;

use burn::tensor::{Device, Int, Tensor, TensorData};
use opgp::gpu::GpuContext;
use opgp::gpu::burn_interop::{burn_device, tensor_buffer};

/// One context and one burn registration for the whole binary (burn allows one per setup).
static SHARED: LazyLock<Option<(GpuContext, Device)>> = LazyLock::new(|| {
    let ctx = GpuContext::for_tests()?;
    let device = burn_device(&ctx).expect("burn accepts our device");
    Some((ctx, device))
});

pub(crate) fn shared(test: &str) -> Option<&'static (GpuContext, Device)> {
    let s = SHARED.as_ref();
    if s.is_none() {
        eprintln!("{test}: skipped (no software adapter)");
    }
    s
}

const AXPY: &str = r#"
// z[i] = a * x[i] + y[i]. All bindings read_write: burn may pack x, y and z into one buffer.
struct Params { a: f32, n: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> z: array<f32>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x < params.n) { z[id.x] = params.a * x[id.x] + y[id.x]; }
}
"#;

#[test]
fn software_adapter_is_chosen_for_tests() {
    let Some((ctx, _)) = shared("software_adapter_is_chosen_for_tests") else { return };
    assert!(ctx.is_software(), "tests run on the CPU adapter, got {}", ctx.summary());
    assert!(ctx.device.limits().max_compute_workgroups_per_dimension >= 65_535);
}

#[test]
fn wgsl_kernel_runs_on_burn_tensor_buffers_without_cpu_copy() {
    let Some((ctx, device)) = shared("wgsl_kernel_runs_on_burn_tensor_buffers") else { return };
    // 100,003 elements: crosses 64-wide workgroups and the 65,535-element mark where burn's
    // whole-tensor reductions go wrong on lavapipe.
    let n = 100_003usize;
    let x: Tensor<1> = Tensor::<1, Int>::arange(0..n as i64, device).float() * 0.5; // computed by burn on the GPU
    let y: Tensor<1> = x.clone().cos();
    let z: Tensor<1> = Tensor::zeros([n], device);
    device.sync().expect("burn work flushed before ours");

    let (bx, by, bz) = (
        tensor_buffer(&x).expect("x"),
        tensor_buffer(&y).expect("y"),
        tensor_buffer(&z).expect("z"),
    );
    let module = ctx.device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("test.axpy"),
        source: wgpu::ShaderSource::Wgsl(AXPY.into()),
    });
    let pipeline = ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("test.axpy"),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    let a = 3.0f32;
    let mut params = [0u8; 8];
    params[..4].copy_from_slice(&a.to_le_bytes());
    params[4..].copy_from_slice(&(n as u32).to_le_bytes());
    let ubuf = wgpu::util::DeviceExt::create_buffer_init(
        &ctx.device,
        &wgpu::util::BufferInitDescriptor {
            label: Some("test.axpy.params"),
            contents: &params,
            usage: wgpu::BufferUsages::UNIFORM,
        },
    );
    let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("test.axpy"),
        layout: &pipeline.get_bind_group_layout(0),
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: ubuf.as_entire_binding() },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: wgpu::BindingResource::Buffer(bx.binding()),
            },
            wgpu::BindGroupEntry {
                binding: 2,
                resource: wgpu::BindingResource::Buffer(by.binding()),
            },
            wgpu::BindGroupEntry {
                binding: 3,
                resource: wgpu::BindingResource::Buffer(bz.binding()),
            },
        ],
    });
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups(n.div_ceil(64) as u32, 1, 1);
    }
    ctx.queue.submit([enc.finish()]);
    ctx.wait_idle();

    // burn reads z after our submission on the same queue.
    let got: Vec<f32> = z.clone().into_data().try_to_vec::<f32>().expect("f32 data");
    let mut worst = 0.0f32;
    for (i, g) in got.iter().enumerate() {
        let xi = i as f32 * 0.5;
        let want = a * xi + xi.cos();
        worst = worst.max((g - want).abs() / want.abs().max(1.0));
    }
    // cos on lavapipe vs Rust's: a few ulp at |x| up to 5e4.
    assert!(worst < 1e-5, "worst relative error {worst}");
    // And burn keeps computing on the buffer we wrote: a per-row reduction (dim reductions are
    // correct on lavapipe; whole-tensor ones over 65,536 elements are not).
    let rows = z.clone().slice(0..100_000).reshape([4, 25_000]).sum_dim(1);
    let sums: Vec<f32> = rows.into_data().try_to_vec::<f32>().expect("sums");
    for (r, s) in sums.iter().enumerate() {
        let want: f64 = (r * 25_000..(r + 1) * 25_000)
            .map(|i| 3.0 * i as f64 * 0.5 + (i as f64 * 0.5).cos())
            .sum();
        assert!(((*s as f64) - want).abs() / want < 1e-5, "row {r}: {s} vs {want}");
    }
}

#[test]
fn large_dim_reductions_are_correct_on_the_software_adapter() {
    // Keeps the lavapipe reduction bug visible: reduce along a dimension (correct), never over a
    // whole tensor of more than 65,536 elements.
    let Some((_, device)) = shared("large_dim_reductions") else { return };
    let n = 100_000usize;
    // Max over distinct-ish values; sums of small integers stay below 2^24, so f32 sums are
    // exact in any order and the comparison can be exact too.
    let data: Vec<f32> = (0..4 * n).map(|i| ((i * 7919) % 9973) as f32).collect();
    let small: Vec<f32> = (0..4 * n).map(|i| ((i * 31) % 7) as f32).collect();
    let t: Tensor<2> = Tensor::from_data(TensorData::new(data.clone(), [4, n]), device);
    let u: Tensor<2> = Tensor::from_data(TensorData::new(small.clone(), [4, n]), device);
    let max: Vec<f32> = t.max_dim(1).into_data().try_to_vec::<f32>().expect("max");
    let sum: Vec<f32> = u.sum_dim(1).into_data().try_to_vec::<f32>().expect("sum");
    for r in 0..4 {
        let row = &data[r * n..(r + 1) * n];
        assert_eq!(max[r], row.iter().copied().fold(f32::MIN, f32::max), "max of row {r}");
        let want: f32 = small[r * n..(r + 1) * n].iter().sum();
        assert_eq!(sum[r], want, "sum of row {r}");
    }
}

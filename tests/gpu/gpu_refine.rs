//! The refiner's WGSL kernels against their CPU twins, on the software adapter (lavapipe) or
//! whatever `GpuContext::for_tests` finds; skipped with a note when there is no adapter
//! (`OPGP_REQUIRE_GPU=1` turns that into a failure). The shader-validation and layout test
//! needs no GPU.
//!
//! Each kernel is compared on its own inputs: the GPU's tables of one stage feed the CPU twin
//! of the next, so a difference is attributed to the kernel that made it. Tolerances (and why):
//! - `reference_line`: positions equal (copied); tangents to 1e-6 (the GPU may fuse the
//!   multiply-add of the squared length).
//! - `frenet_gather`: column masses are integer sums over u8 pixels, so they are equal; a
//!   sample point r_i + d_j·n_i within an ulp of a pixel border may round to the neighbouring
//!   pixel when the GPU fuses the multiply-add, so up to 1e-4 of the masses (and at least 4)
//!   may differ.
//! - `occupancy_cost`: N exact; P bit-exact (same additions in the same order); Q to 1e-5
//!   relative (fused multiply-add).
//! - `gauss_newton` and end to end: the same iterations in f32; fused multiply-adds change the
//!   last bits, and Gauss-Newton amplifies them only mildly, so costs agree to 1e-2 relative,
//!   positions to 0.05 + 1e-2·|x| and the plans to 0.1 m; terminations are equal.

use crate::common::refine as common_refine;

use std::sync::{LazyLock, OnceLock};

use common_refine::{edge, edge_case_batch};
use opgp::gpu::GpuContext;
use opgp::refine::bench::{KernelInputs, synthetic_batch};
use opgp::refine::gpu::shaders::ShaderId;
use opgp::refine::gpu::{GpuOutputs, RefineKernels, Tables};
use opgp::refine::layout::{
    FrenetParams, GnParams, GnProblem, GnSummary, Stage2Params, Stage2Problem,
};
use opgp::refine::{N_VARS, RefineBatch, RefineError, Refiner, RefinerConfig, Termination, cpu};
use opgp::shapes::N_FRAMES;

static GPU: LazyLock<Option<GpuContext>> = LazyLock::new(GpuContext::for_tests);
static KERNELS: OnceLock<RefineKernels> = OnceLock::new();

fn gpu_or_skip(test: &str) -> Option<(&'static GpuContext, &'static RefineKernels)> {
    match GPU.as_ref() {
        Some(g) => Some((g, KERNELS.get_or_init(|| RefineKernels::new(g).expect("pipelines")))),
        None => {
            eprintln!("{test}: skipped (no wgpu adapter)");
            None
        }
    }
}

const SIZES: [usize; 4] = [1, 7, 64, 300];

/// Host-prepared inputs of a batch and the CPU twins' tables.
type Inputs = KernelInputs;

fn inputs(batch: RefineBatch) -> Inputs {
    KernelInputs::new(&RefinerConfig::default(), batch)
}

/// The GPU pipeline on `inp` with its intermediate tables.
fn run_gpu(k: &RefineKernels, gpu: &GpuContext, inp: &Inputs) -> GpuOutputs {
    run_gpu_with(k, gpu, &RefinerConfig::default(), inp)
}

/// [`run_gpu`] under `cfg`.
fn run_gpu_with(
    k: &RefineKernels,
    gpu: &GpuContext,
    cfg: &RefinerConfig,
    inp: &Inputs,
) -> GpuOutputs {
    k.run_with(gpu, cfg, &inp.gpu(), true).expect("gpu run")
}

#[test]
fn shaders_validate_and_layout_sizes_match_naga() {
    let want = [
        ("FrenetParams", std::mem::size_of::<FrenetParams>()),
        ("GnParams", std::mem::size_of::<GnParams>()),
        ("GnProblem", std::mem::size_of::<GnProblem>()),
        ("GnSummary", std::mem::size_of::<GnSummary>()),
        ("Stage2Params", std::mem::size_of::<Stage2Params>()),
        ("Stage2Problem", std::mem::size_of::<Stage2Problem>()),
    ];
    for id in ShaderId::ALL {
        let module = wgpu::naga::front::wgsl::parse_str(id.source())
            .unwrap_or_else(|e| panic!("{}: {}", id.label(), e.emit_to_string(id.source())));
        wgpu::naga::valid::Validator::new(
            wgpu::naga::valid::ValidationFlags::all(),
            wgpu::naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}: {e:?}", id.label()));
        for (name, size) in want {
            let span = module.types.iter().find_map(|(_, t)| match (&t.name, &t.inner) {
                (Some(n), wgpu::naga::TypeInner::Struct { span, .. }) if n == name => {
                    Some(*span as usize)
                }
                _ => None,
            });
            assert_eq!(span, Some(size), "{}: WGSL {name} vs Rust size_of", id.label());
        }
    }
}

/// `reference_line_matches_cpu`, `frenet_gather_matches_cpu` and `occupancy_cost_matches_cpu`
/// in one pass over the sizes.
#[test]
fn frenet_gather_and_occupancy_cost_match_cpu() {
    let Some((gpu, k)) = gpu_or_skip("frenet_gather_and_occupancy_cost_match_cpu") else {
        return;
    };
    let cfg = RefinerConfig::default();
    let s_n = cfg.n_stations as usize;
    for n in SIZES {
        let inp = inputs(synthetic_batch(n, 11 + n as u64));
        let out = run_gpu(k, gpu, &inp);
        let Tables { geometry, mass, pq, next } = out.tables.expect("tables");
        // reference_line: positions copied, tangents as the host's station_tangent but for
        // a fused multiply-add in the squared length (a few ulps).
        assert_eq!(geometry.len(), inp.geometry.len());
        for (i, (g, w)) in geometry.iter().zip(&inp.geometry).enumerate() {
            assert_eq!([g[0], g[1]], [w[0], w[1]], "reference_line B={n}: station {i} position");
            assert!(
                (g[2] - w[2]).abs() <= 1e-6 && (g[3] - w[3]).abs() <= 1e-6,
                "reference_line B={n}: station {i} tangent {g:?} vs {w:?}"
            );
        }
        // frenet_gather on the same inputs.
        let fp = cfg.frenet_params(n as u32, 0);
        let want = &inp.mass;
        assert_eq!(mass.len(), want.len());
        let bad = mass.iter().zip(want).filter(|(g, w)| g != w).count();
        let allowed = (want.len() / 10_000).max(4);
        let nonzero = want.iter().filter(|w| **w != 0.0).count();
        eprintln!(
            "frenet_gather B={n}: {bad} of {} masses differ ({nonzero} non-zero)",
            want.len()
        );
        assert!(bad <= allowed, "frenet_gather B={n}: {bad} masses differ (allowed {allowed})");
        assert!(nonzero > 0 || n == 1, "the synthetic batch should put occupancy in the corridor");
        // occupancy_cost on the GPU's masses.
        let mut want_pq = vec![[0.0f32; 2]; n * N_FRAMES * (s_n + 1)];
        let mut want_next = vec![0u32; n * N_FRAMES * (s_n + 1)];
        cpu::occupancy_cost(&fp, &mass, &mut want_pq, &mut want_next);
        assert_eq!(next, want_next, "occupancy_cost B={n}: next confident stations");
        for (i, (g, w)) in pq.iter().zip(&want_pq).enumerate() {
            assert_eq!(g[0], w[0], "occupancy_cost B={n}: P[{i}]");
            assert!(
                (g[1] - w[1]).abs() <= 1e-5 * (1.0 + w[1].abs()),
                "Q[{i}] {} vs {}",
                g[1],
                w[1]
            );
        }
    }
}

fn assert_gn_close(what: &str, got: (&[f32], &[GnSummary]), want: (&[f32], &[GnSummary])) {
    let mut worst_x = 0.0f32;
    let mut worst_c = 0.0f32;
    for b in 0..want.1.len() {
        assert_eq!(
            got.1[b].termination, want.1[b].termination,
            "{what}: termination of problem {b}"
        );
        for i in 0..N_VARS {
            let (g, w) = (got.0[b * N_VARS + i], want.0[b * N_VARS + i]);
            let e = (g - w).abs() / (0.05 + 1e-2 * w.abs());
            worst_x = worst_x.max(e);
            assert!(e <= 1.0, "{what}: x[{b}][{i}] gpu {g} cpu {w}");
        }
        let (g, w) = (got.1[b].costs.iter().sum::<f32>(), want.1[b].costs.iter().sum::<f32>());
        let e = (g - w).abs() / (1e-2 * (1.0 + w.abs()));
        worst_c = worst_c.max(e);
        assert!(e <= 1.0, "{what}: cost of problem {b}: gpu {g} cpu {w}");
    }
    eprintln!("{what}: worst position error {worst_x:.3} and cost error {worst_c:.3} of tolerance");
}

#[test]
fn gauss_newton_matches_cpu() {
    let Some((gpu, k)) = gpu_or_skip("gauss_newton_matches_cpu") else {
        return;
    };
    // The defaults, and a time headway (the safety offset then differs per problem) with a
    // rear window.
    let both =
        RefinerConfig { safety_headway_s: 0.8, rear_margin_m: 6.0, ..RefinerConfig::default() };
    for cfg in [RefinerConfig::default(), both] {
        for n in SIZES {
            let mut inp = inputs(synthetic_batch(n, 31 + n as u64));
            // A host-rejected problem passes through with its reason.
            inp.problems[n / 2].status = Termination::NonFiniteInput.code();
            let out = run_gpu_with(k, gpu, &cfg, &inp);
            let Tables { pq, next, .. } = out.tables.as_ref().expect("tables");
            let gp = cfg.gn_params(n as u32);
            let mut x = vec![0.0f32; n * N_VARS];
            let mut s = vec![GnSummary::default(); n];
            let (targets, init) = (&inp.targets, &inp.x_init);
            cpu::gauss_newton(&gp, &inp.problems, targets, pq, next, init, &mut x, &mut s);
            let (h, r) = (cfg.safety_headway_s, cfg.rear_margin_m);
            let what = format!("gauss_newton B={n}, headway {h} s, rear margin {r} m");
            assert_gn_close(&what, (&out.x, &out.summary), (&x, &s));
            assert_eq!(out.summary[n / 2].termination, Termination::NonFiniteInput.code());
        }
    }
    // The rear window alone changes some problem of the largest batch (so the parity above
    // covered it, not just the headway).
    let n = SIZES[SIZES.len() - 1];
    let inp = inputs(synthetic_batch(n, 31 + n as u64));
    let out = run_gpu(k, gpu, &inp);
    let Tables { pq, next, .. } = out.tables.as_ref().expect("tables");
    let cpu_summaries = |cfg: &RefinerConfig| {
        let mut x = vec![0.0f32; n * N_VARS];
        let mut s = vec![GnSummary::default(); n];
        let (gp, p, t, init) = (cfg.gn_params(n as u32), &inp.problems, &inp.targets, &inp.x_init);
        cpu::gauss_newton(&gp, p, t, pq, next, init, &mut x, &mut s);
        s
    };
    let rear_only = RefinerConfig { rear_margin_m: 6.0, ..RefinerConfig::default() };
    let (plain, rear) = (cpu_summaries(&RefinerConfig::default()), cpu_summaries(&rear_only));
    let changed = plain.iter().zip(&rear).filter(|(a, b)| a.initial_cost != b.initial_cost);
    assert!(changed.count() > 0, "the rear window never saw any mass in B = {n}");
}

/// Refines `batch` on the CPU twins and on `gpu`; asserts equal terminations and finite GPU
/// plans within 0.1 m of the CPU's at every step; returns the GPU result and the worst
/// difference.
fn refine_both(gpu: &GpuContext, batch: &RefineBatch) -> (opgp::refine::RefinedBatch, f32) {
    let refine = |g| {
        Refiner::new(RefinerConfig::default(), g).expect("refiner").refine(batch).expect("refine")
    };
    let (cpu_out, gpu_out) = (refine(None), refine(Some(gpu)));
    let mut worst = 0.0f32;
    for (b, (g, c)) in gpu_out.plans.iter().zip(&cpu_out.plans).enumerate() {
        assert_eq!(g.termination, c.termination, "problem {b}");
        for (k, (pg, pc)) in g.plan.iter().zip(&c.plan).enumerate() {
            let e = ((pg[0] - pc[0]).powi(2) + (pg[1] - pc[1]).powi(2)).sqrt();
            assert!(
                e < 0.1 && pg.iter().all(|x| x.is_finite()),
                "problem {b} step {k}: gpu {pg:?} cpu {pc:?}"
            );
            worst = worst.max(e);
        }
    }
    (gpu_out, worst)
}

#[test]
fn refine_gpu_matches_cpu_on_edge_cases() {
    let Some((gpu, _)) = gpu_or_skip("refine_gpu_matches_cpu_on_edge_cases") else {
        return;
    };
    let (gpu_out, _) = refine_both(gpu, &edge_case_batch());
    assert_eq!(gpu_out.plans[edge::NAN_PLAN].termination, Termination::NonFiniteInput);
    assert_eq!(gpu_out.plans[edge::ZERO_WIDTH].termination, Termination::NonFiniteInput);
}

#[test]
fn refine_gpu_matches_cpu_end_to_end() {
    let Some((gpu, _)) = gpu_or_skip("refine_gpu_matches_cpu_end_to_end") else {
        return;
    };
    let (gpu_out, worst) = refine_both(gpu, &synthetic_batch(64, 5));
    eprintln!("refine end to end B=64: worst plan difference {worst} m; gpu {:?}", gpu_out.timings);
}

/// Occupancy chunks of 3 problems: batches of 7 and 64 cross chunk boundaries (including a
/// last partial chunk) and give what one chunk gives, bit for bit.
#[test]
fn chunked_occupancy_gives_the_unchunked_result() {
    let Some((gpu, _)) = gpu_or_skip("chunked_occupancy_gives_the_unchunked_result") else {
        return;
    };
    let mut chunked = RefineKernels::new(gpu).expect("pipelines");
    chunked.set_chunk_limit(Some(3));
    assert_eq!(chunked.chunk(gpu), 3);
    let whole = RefineKernels::new(gpu).expect("pipelines");
    assert!(whole.chunk(gpu) >= 64, "one chunk holds the whole batch on this device");
    for n in [7, 64] {
        let inp = inputs(synthetic_batch(n, 77));
        let (a, b) = (run_gpu(&chunked, gpu, &inp), run_gpu(&whole, gpu, &inp));
        assert_eq!(a.tables, b.tables, "B={n}: tables");
        assert_eq!(a.x, b.x, "B={n}: positions");
        assert_eq!(a.summary, b.summary, "B={n}: summaries");
        // A second call reuses the buffers and gives the same again.
        assert_eq!(run_gpu(&chunked, gpu, &inp).x, a.x, "B={n}: reused buffers");
    }
}

/// A dispatch past the per-dimension workgroup limit is a typed error, in release builds too.
#[test]
fn oversized_dispatches_are_typed_errors() {
    let Some((gpu, k)) = gpu_or_skip("oversized_dispatches_are_typed_errors") else {
        return;
    };
    let cfg = RefinerConfig::default();
    let buf = opgp::gpu::buffers::output(&gpu.device, "test", 64);
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    let fp = FrenetParams { n_problems: 70_000, ..cfg.frenet_params(1, 0) };
    let binding = buf.as_entire_buffer_binding();
    let e = k.gather.encode(gpu, &mut enc, &fp, &buf, &buf, binding, &buf, None);
    assert!(matches!(e, Err(RefineError::DispatchTooLarge { what: "frenet_gather", .. })), "{e:?}");
    let gp = GnParams { n_problems: 65_535 * 64 + 1, ..cfg.gn_params(1) };
    let e = k.gn.encode(gpu, &mut enc, &gp, [&buf; 9], None);
    assert!(matches!(e, Err(RefineError::DispatchTooLarge { what: "gauss_newton", .. })), "{e:?}");
    let fp = FrenetParams { n_problems: 65_535 * 64 / 6 + 1, ..cfg.frenet_params(1, 0) };
    let e = k.cost.encode(gpu, &mut enc, &fp, &buf, &buf, &buf, None);
    assert!(
        matches!(e, Err(RefineError::DispatchTooLarge { what: "occupancy_cost", .. })),
        "{e:?}"
    );
}

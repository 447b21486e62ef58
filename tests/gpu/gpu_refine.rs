//! The refiner's WGSL kernels against their CPU twins, on the software adapter (lavapipe) or
//! whatever `GpuContext::for_tests` finds; skipped with a note when there is no adapter
//! (`OPGP_REQUIRE_GPU=1` turns that into a failure). The shader-validation and layout test
//! needs no GPU.
//!
//! Tolerances (and why):
//! - `frenet_gather`: values equal to 1e-6 relative; a sample point r_i + d_j·n_i that lands
//!   within an ulp of a pixel border may round to the neighbouring pixel when the GPU fuses the
//!   multiply-add, so up to 1e-4 of the cells (and at least 4) may differ.
//! - `occupancy_cost`: i_safe and flags exact; P bit-exact (same additions in the same order);
//!   Q to 1e-5 relative (fused multiply-add).
//! - `gauss_newton` and end to end: the same iterations in f32; fused multiply-adds change the
//!   last bits, and Gauss-Newton amplifies them only mildly, so costs agree to 1e-2 relative,
//!   (ṡ, ḋ) to 0.05 + 1e-2·|u| and the plans to 0.1 m; terminations are equal.

use crate::common::refine as common_refine;

use std::sync::{LazyLock, OnceLock};

use common_refine::{edge, edge_case_batch};
use opgp::gpu::GpuContext;
use opgp::gpu::kernels::RefineKernels;
use opgp::gpu::layout::{FrenetParams, GnParams, GnProblem, GnSummary};
use opgp::gpu::shaders::ShaderId;
use opgp::refine::batch::{Prepared, prepare};
use opgp::refine::bench::synthetic_batch;
use opgp::refine::{N_VARS, RefineBatch, Refiner, RefinerConfig, Termination, cpu};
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

/// Host-prepared inputs of a synthetic batch.
struct Inputs {
    batch: RefineBatch,
    prepared: Vec<Prepared>,
    geometry: Vec<[f32; 4]>,
}

fn inputs(n: usize, seed: u64) -> Inputs {
    let cfg = RefinerConfig::default();
    let batch = synthetic_batch(n, seed);
    let prepared: Vec<Prepared> = batch.problems.iter().map(|p| prepare(&cfg, p)).collect();
    let geometry = prepared
        .iter()
        .flat_map(|p| p.line.as_ref().expect("synthetic problems are valid").geometry())
        .collect();
    Inputs { batch, prepared, geometry }
}

fn cpu_gather(p: &FrenetParams, inp: &Inputs) -> Vec<f32> {
    let cells = N_FRAMES * p.n_stations as usize * p.n_lateral as usize;
    let mut out = vec![0.0f32; p.n_problems as usize * cells];
    cpu::frenet_gather(
        p,
        &inp.geometry,
        &inp.batch.occupancy,
        &inp.batch.current_occupancy,
        &mut out,
    );
    out
}

fn cpu_cost(p: &FrenetParams, c_ogm: &[f32]) -> (Vec<[f32; 2]>, Vec<u32>, Vec<u32>) {
    let b = p.n_problems as usize;
    let mut pq = vec![[0.0f32; 2]; b * N_FRAMES * (p.n_stations as usize + 1)];
    let (mut i_safe, mut flags) = (vec![0u32; b * N_FRAMES], vec![0u32; b * N_FRAMES]);
    cpu::occupancy_cost(p, c_ogm, &mut pq, &mut i_safe, &mut flags);
    (pq, i_safe, flags)
}

#[test]
fn shaders_validate_and_layout_sizes_match_naga() {
    use opgp::gpu::layout::GnSummary;
    let want = [
        ("FrenetParams", std::mem::size_of::<FrenetParams>()),
        ("GnParams", std::mem::size_of::<GnParams>()),
        ("GnProblem", std::mem::size_of::<GnProblem>()),
        ("GnSummary", std::mem::size_of::<GnSummary>()),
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

#[test]
fn frenet_gather_matches_cpu() {
    let Some((gpu, k)) = gpu_or_skip("frenet_gather_matches_cpu") else {
        return;
    };
    let cfg = RefinerConfig::default();
    for n in SIZES {
        let inp = inputs(n, 11 + n as u64);
        let p = cfg.frenet_params(n as u32, 0);
        let want = cpu_gather(&p, &inp);
        let got = k
            .gather
            .run(gpu, &p, &inp.geometry, &inp.batch.occupancy, &inp.batch.current_occupancy)
            .expect("gpu gather");
        assert_eq!(got.len(), want.len());
        let bad =
            got.iter().zip(&want).filter(|(g, w)| (*g - *w).abs() > 1e-6 * (1.0 + w.abs())).count();
        let allowed = (want.len() / 10_000).max(4);
        let nonzero = want.iter().filter(|w| **w != 0.0).count();
        eprintln!("frenet_gather B={n}: {bad} of {} cells differ ({nonzero} non-zero)", want.len());
        assert!(bad <= allowed, "frenet_gather B={n}: {bad} cells differ (allowed {allowed})");
        assert!(nonzero > 0 || n == 1, "the synthetic batch should put occupancy on the grid");
    }
}

#[test]
fn occupancy_cost_matches_cpu() {
    let Some((gpu, k)) = gpu_or_skip("occupancy_cost_matches_cpu") else {
        return;
    };
    let cfg = RefinerConfig::default();
    for n in SIZES {
        let inp = inputs(n, 21 + n as u64);
        let p = cfg.frenet_params(n as u32, 0);
        let mut c_ogm = cpu_gather(&p, &inp);
        // Edge cases in the last problem: an empty frame, a fully blocked frame, a NaN frame.
        let cells = cfg.n_stations as usize * cfg.n_lateral as usize;
        let last = (n - 1) * N_FRAMES * cells;
        c_ogm[last..last + cells].fill(0.0);
        c_ogm[last + cells..last + 2 * cells].fill(1.0);
        c_ogm[last + 2 * cells + 123] = f32::NAN;
        let (pq, i_safe, flags) = cpu_cost(&p, &c_ogm);
        let got = k.cost.run(gpu, &p, &c_ogm).expect("gpu cost");
        assert_eq!(got.i_safe, i_safe, "i_safe B={n}");
        assert_eq!(got.flags, flags, "flags B={n}");
        let g = (n - 1) * N_FRAMES;
        assert_eq!((i_safe[g], i_safe[g + 1], flags[g + 2]), (cfg.n_stations, 0, 1), "edge frames");
        for (i, (a, b)) in got.pq.iter().zip(&pq).enumerate() {
            assert_eq!(a[0].to_bits(), b[0].to_bits(), "P[{i}] B={n}: {} vs {}", a[0], b[0]);
            assert!(
                (a[1] - b[1]).abs() <= 1e-5 * (1.0 + b[1].abs()),
                "Q[{i}] B={n}: {} vs {}",
                a[1],
                b[1]
            );
        }
    }
}

/// GN inputs of a prepared batch, with P/Q from the CPU twins.
#[allow(clippy::type_complexity, reason = "test fixture tuple")]
fn gn_inputs(
    cfg: &RefinerConfig,
    inp: &Inputs,
) -> (Vec<GnProblem>, Vec<[f32; 2]>, Vec<f32>, Vec<[f32; 2]>, Vec<u32>) {
    let n = inp.prepared.len();
    let p = cfg.frenet_params(n as u32, 0);
    let (pq, _, flags) = cpu_cost(&p, &cpu_gather(&p, inp));
    let problems = inp.prepared.iter().map(|p| p.problem).collect();
    let targets = inp.prepared.iter().flat_map(|p| p.targets).collect();
    let u_init = inp.prepared.iter().flat_map(|p| p.u_init).collect();
    (problems, targets, u_init, pq, flags)
}

fn assert_gn_close(what: &str, got: (&[f32], &[GnSummary]), want: (&[f32], &[GnSummary])) {
    let mut worst_u = 0.0f32;
    let mut worst_c = 0.0f32;
    for b in 0..want.1.len() {
        assert_eq!(
            got.1[b].termination, want.1[b].termination,
            "{what}: termination of problem {b}"
        );
        for i in 0..N_VARS {
            let (g, w) = (got.0[b * N_VARS + i], want.0[b * N_VARS + i]);
            let e = (g - w).abs() / (0.05 + 1e-2 * w.abs());
            worst_u = worst_u.max(e);
            assert!(e <= 1.0, "{what}: u[{b}][{i}] gpu {g} cpu {w}");
        }
        let (g, w) = (got.1[b].costs.iter().sum::<f32>(), want.1[b].costs.iter().sum::<f32>());
        let e = (g - w).abs() / (1e-2 * (1.0 + w.abs()));
        worst_c = worst_c.max(e);
        assert!(e <= 1.0, "{what}: cost of problem {b}: gpu {g} cpu {w}");
    }
    eprintln!("{what}: worst u error {worst_u:.3} and cost error {worst_c:.3} of tolerance");
}

#[test]
fn gauss_newton_matches_cpu() {
    let Some((gpu, k)) = gpu_or_skip("gauss_newton_matches_cpu") else {
        return;
    };
    let cfg = RefinerConfig::default();
    for n in SIZES {
        let inp = inputs(n, 31 + n as u64);
        let (mut problems, targets, u_init, pq, flags) = gn_inputs(&cfg, &inp);
        // A host-rejected problem passes through with its reason.
        problems[n / 2].status = Termination::NonFiniteInput.code();
        let gp: GnParams = cfg.gn_params(n as u32);
        let mut u = vec![0.0f32; n * N_VARS];
        let mut s = vec![GnSummary::default(); n];
        cpu::gauss_newton(&gp, &problems, &targets, &u_init, &pq, &flags, &mut u, &mut s);
        let (gu, gs) =
            k.gn.run(gpu, &gp, &problems, &targets, &u_init, &pq, &flags).expect("gpu gn");
        assert_gn_close(&format!("gauss_newton B={n}"), (&gu, &gs), (&u, &s));
        assert_eq!(gs[n / 2].termination, Termination::NonFiniteInput.code());
    }
}

#[test]
fn refine_gpu_matches_cpu_on_edge_cases() {
    let Some((gpu, _)) = gpu_or_skip("refine_gpu_matches_cpu_on_edge_cases") else {
        return;
    };
    let batch = edge_case_batch();
    let cpu_out = Refiner::new(RefinerConfig::default(), None)
        .expect("cpu")
        .refine(&batch)
        .expect("cpu refine");
    let gpu_out = Refiner::new(RefinerConfig::default(), Some(gpu))
        .expect("gpu")
        .refine(&batch)
        .expect("gpu refine");
    for (b, (g, c)) in gpu_out.plans.iter().zip(&cpu_out.plans).enumerate() {
        assert_eq!(g.termination, c.termination, "problem {b}");
        for (k, (pg, pc)) in g.plan.iter().zip(&c.plan).enumerate() {
            let e = ((pg[0] - pc[0]).powi(2) + (pg[1] - pc[1]).powi(2)).sqrt();
            assert!(
                e < 0.1 && pg.iter().all(|x| x.is_finite()),
                "problem {b} step {k}: gpu {pg:?} cpu {pc:?}"
            );
        }
    }
    assert_eq!(gpu_out.plans[edge::NAN_PLAN].termination, Termination::NonFiniteInput);
    assert_eq!(gpu_out.plans[edge::NAN_OCCUPANCY].termination, Termination::NonFiniteInput);
}

#[test]
fn refine_gpu_matches_cpu_end_to_end() {
    let Some((gpu, _)) = gpu_or_skip("refine_gpu_matches_cpu_end_to_end") else {
        return;
    };
    let batch = synthetic_batch(64, 5);
    let cpu_out = Refiner::new(RefinerConfig::default(), None)
        .expect("cpu")
        .refine(&batch)
        .expect("cpu refine");
    let gpu_out = Refiner::new(RefinerConfig::default(), Some(gpu))
        .expect("gpu")
        .refine(&batch)
        .expect("gpu refine");
    let mut worst = 0.0f32;
    for (b, (g, c)) in gpu_out.plans.iter().zip(&cpu_out.plans).enumerate() {
        assert_eq!(g.termination, c.termination, "problem {b}");
        for (pg, pc) in g.plan.iter().zip(&c.plan) {
            worst = worst.max(((pg[0] - pc[0]).powi(2) + (pg[1] - pc[1]).powi(2)).sqrt());
        }
    }
    eprintln!("refine end to end B=64: worst plan difference {worst} m; gpu {:?}", gpu_out.timings);
    assert!(worst < 0.1, "plans differ by {worst} m");
}

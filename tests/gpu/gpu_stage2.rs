//! Stage 2 fed from the device (`eval::stage2_device`) against the host path, the reference
//! (`eval::stage2::build_refine_batch` + the CPU refiner), on the bundled shard's samples:
//! - the `stage2_occupancy` kernel, reading burn tensors in place, against the host grids on
//!   seeded random probabilities and flows (thresholds hit from both sides, flows off the
//!   grid, a few NaNs), 70 samples (more than one 64-wide workgroup of problems; refiner
//!   chunks of 32, so problem offsets are exercised), a strided flow tensor, and a model
//!   without a flow head;
//! - the bundled network on burn-wgpu end to end: `run_stage2` on the device against the host
//!   path with the CPU refiner.
//!
//! Tolerances (and why): grids are equal byte for byte except where the GPU fuses a
//! multiply-add in the bilinear warp and a value lands on the other side of a threshold or a
//! rounding boundary; at most 1e-5 of the cells may differ (measured: 0). Refined plans: the
//! `gpu_refine` tolerances (0.1 m per step, equal terminations).

use burn::tensor::{Device, Tensor, TensorData};
use opgp::eval::run::{Transfers, merge_partials};
use opgp::eval::stage2::{Stage2Batch, build_refine_batch, run_stage2};
use opgp::eval::stage2_device::{DeviceStage1, DeviceStage2};
use opgp::eval::{
    BUNDLED_MODEL, ConstantVelocity, EvalConfig, EvalInput, EvalOptions, EvalReport, NetworkStage1,
    Partial, ShardSpec, Stage1, Stage1Output, evaluate, predict_checked,
};
use opgp::features::{FeatureConfig, Sample, build_sample};
use opgp::gpu::GpuContext;
use opgp::model::batching::host_input;
use opgp::model::config::InputConfig;
use opgp::refine::layout::{GnProblem, Stage2Problem};
use opgp::refine::{N_VARS, RefinedBatch, Refiner, RefinerConfig};
use opgp::rng::SplitMix64;
use opgp::shapes::{GRID_PIXELS, N_CLASSES, N_PRED_FRAMES, N_STEPS, REFINE_OCCUPANCY_LEN};
use opgp::womd::tfrecord::{ReaderOptions, read_scenarios};

use crate::gpu::shared;

/// One sample per scene of the bundled 24-scene shard, at its current step.
fn bundled_samples() -> Vec<Sample> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets/data/val/synth-00000-of-00001.tfrecord");
    read_scenarios(path, ReaderOptions::default())
        .expect("bundled shard reads")
        .iter()
        .map(|sc| {
            build_sample(sc, &FeatureConfig::opgp(), sc.current_time_index() as usize)
                .expect("bundled scene featurises")
        })
        .collect()
}

/// A probability for the random network output: zero, near the vehicle threshold or the
/// floor, exactly one, anything in between, or (rarely) NaN.
fn probability(rng: &mut SplitMix64, cfg: &EvalConfig) -> f32 {
    let r = rng.unit();
    if r < 0.4 {
        0.0
    } else if r < 0.5 {
        cfg.occupancy_threshold + rng.uniform(-1e-3, 1e-3)
    } else if r < 0.55 {
        (cfg.occupancy_floor / cfg.vru_gain + rng.uniform(-1e-3, 1e-3)).max(0.0)
    } else if r < 0.57 {
        1.0
    } else if r < 0.5701 {
        f32::NAN
    } else {
        rng.unit()
    }
}

/// A flow component in cells: mostly within a few cells, some far off the grid, rarely NaN.
fn flow_value(rng: &mut SplitMix64) -> f32 {
    let r = rng.unit();
    if r < 0.05 {
        rng.uniform(-300.0, 300.0)
    } else if r < 0.0501 {
        f32::NAN
    } else {
        rng.uniform(-3.0, 3.0)
    }
}

/// `samples`' stage-1 output with seeded random probabilities and flow (`with_flow`), the
/// constant-velocity plans, and the same numbers on the device as burn tensors. The flow
/// tensor is a strided view (a `narrow` of a larger one), as the network's head gives it.
fn random_output(
    ctx: &GpuContext,
    device: &Device,
    samples: &[Sample],
    with_flow: bool,
    seed: u64,
) -> Stage1Output {
    let cfg = EvalConfig::default();
    let b = samples.len();
    let mut rng = SplitMix64::new(seed);
    let mut out = ConstantVelocity.predict(samples).expect("cv predicts");
    out.occupancy = (0..b * N_CLASSES * N_PRED_FRAMES * GRID_PIXELS)
        .map(|_| probability(&mut rng, &cfg))
        .collect();
    // The current step's class planes of the network's visual input: its last history step.
    let refs: Vec<&Sample> = samples.iter().collect();
    let input = InputConfig::default();
    let visual = host_input(&refs, &input).expect("inputs").visual;
    let channels = visual.len() / (b * GRID_PIXELS);
    let current_channel = 3 * (input.history_steps - 1);
    let g = out.height;
    let occupancy = Tensor::<5>::from_data(
        TensorData::new(out.occupancy.clone(), [b, N_CLASSES, N_PRED_FRAMES, g, g]),
        device,
    );
    let current: Vec<f32> = visual
        .chunks_exact(channels * GRID_PIXELS)
        .flat_map(|v| {
            v[current_channel * GRID_PIXELS..(current_channel + 3) * GRID_PIXELS].to_vec()
        })
        .collect();
    let current = Tensor::<4>::from_data(TensorData::new(current, [b, 3, g, g]), device);
    let flow = with_flow.then(|| {
        // [B][3][5][H][W] of which channels 0..2 are the flow: the view is not contiguous.
        let wide: Vec<f32> =
            (0..b * 3 * N_PRED_FRAMES * GRID_PIXELS).map(|_| flow_value(&mut rng)).collect();
        let plane = N_PRED_FRAMES * GRID_PIXELS;
        out.flow = wide.chunks_exact(3 * plane).flat_map(|s| s[..2 * plane].to_vec()).collect();
        Tensor::<5>::from_data(TensorData::new(wide, [b, 3, N_PRED_FRAMES, g, g]), device)
            .narrow(1, 0, 2)
    });
    out.with_device(DeviceStage1::new(
        occupancy,
        flow,
        current,
        device.clone(),
        ctx.transfers.clone(),
    ))
}

/// Asserts the device grids equal the host path's within the stated tolerance; returns the
/// number of differing cells.
fn assert_grids_close(what: &str, device: &[u8], host: &[u8]) -> usize {
    assert_eq!(device.len(), host.len(), "{what}: grid sizes");
    let differ: Vec<usize> = (0..host.len()).filter(|&i| device[i] != host[i]).collect();
    if let Some(&i) = differ.first() {
        let (p, r) = (i / REFINE_OCCUPANCY_LEN, i % REFINE_OCCUPANCY_LEN);
        eprintln!(
            "{what}: {} of {} cells differ; first: problem {p} frame {} cell {}: device {} host {}",
            differ.len(),
            host.len(),
            r / GRID_PIXELS,
            r % GRID_PIXELS,
            device[i],
            host[i]
        );
    }
    assert!(
        differ.len() as f64 <= 1e-5 * host.len() as f64,
        "{what}: {} of {} cells differ",
        differ.len(),
        host.len()
    );
    differ.len()
}

fn assert_plans_close(what: &str, device: &RefinedBatch, host: &RefinedBatch) -> f32 {
    assert_eq!(device.plans.len(), host.plans.len(), "{what}: plan count");
    let mut worst = 0.0f32;
    for (b, (g, c)) in device.plans.iter().zip(&host.plans).enumerate() {
        assert_eq!(g.termination, c.termination, "{what}: problem {b}");
        for (k, (pg, pc)) in g.plan.iter().zip(&c.plan).enumerate() {
            let e = ((pg[0] - pc[0]).powi(2) + (pg[1] - pc[1]).powi(2)).sqrt();
            assert!(
                e < 0.1 && pg.iter().all(|x| x.is_finite()),
                "{what}: problem {b} step {k}: device {pg:?} host {pc:?}"
            );
            worst = worst.max(e);
        }
    }
    worst
}

/// The device path's grids and refined plans against the host path's on `out`.
fn compare_paths(what: &str, ctx: &GpuContext, samples: &[Sample], out: &Stage1Output) {
    let cfg = EvalConfig::default();
    let mut gpu_refiner = Refiner::new(RefinerConfig::default(), Some(ctx)).expect("refiner");
    gpu_refiner.kernels_mut().expect("gpu kernels").set_chunk_limit(Some(32));
    let cpu_refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");

    let Stage2Batch { batch, scenes, skips } =
        build_refine_batch(samples, out, &cfg).expect("host stage 2");
    let d = DeviceStage2::build(samples, out, &cfg, &gpu_refiner)
        .expect("device stage 2")
        .expect("the device path applies");
    assert_eq!(d.scenes, scenes, "{what}: same problems");
    assert_eq!(d.skips, skips, "{what}: same skips");
    assert!(!scenes.is_empty(), "{what}: something to refine");
    let differ = assert_grids_close(what, &d.grids(&gpu_refiner).expect("grids"), &batch.occupancy);

    let run = run_stage2(samples, out, &cfg, &gpu_refiner).expect("run_stage2");
    assert!(run.on_device, "{what}: run_stage2 took the device path");
    let host = cpu_refiner.refine(&batch).expect("cpu refine");
    let worst = assert_plans_close(what, run.refined.as_ref().expect("refined"), &host);
    eprintln!(
        "{what}: {} problems, {differ} grid cells differ, worst plan difference {worst} m",
        scenes.len()
    );
}

#[test]
fn stage2_occupancy_on_the_device_equals_the_host_path() {
    let Some((ctx, device)) = shared("stage2_occupancy_on_the_device_equals_the_host_path") else {
        return;
    };
    let bundled = bundled_samples();
    // 70 samples: the 24 scenes cycled, so problems cross 64-wide workgroups and the
    // refiner's 32-problem chunks.
    let samples: Vec<Sample> = bundled.iter().cycle().take(70).cloned().collect();
    let out = random_output(ctx, device, &samples, true, 16);
    compare_paths("random output, flow, B=70", ctx, &samples, &out);
    // A model without a flow head: no warp, the flow binding a stand-in.
    let few = &bundled[..5];
    let out = random_output(ctx, device, few, false, 17);
    compare_paths("random output, no flow, B=5", ctx, few, &out);
}

#[test]
fn bundled_network_stage2_on_the_device_equals_the_host_path() {
    let Some((ctx, device)) = shared("bundled_network_stage2_on_the_device_equals_the_host_path")
    else {
        return;
    };
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL);
    let net = NetworkStage1::load(&model, device.clone())
        .expect("bundled model loads")
        .on_gpu(ctx.transfers.clone());
    let samples = &bundled_samples()[..9];
    let out = predict_checked(&net, samples).expect("forward on burn-wgpu");
    assert!(out.device.is_some(), "the network's outputs stay on the device");
    assert!(out.flow.is_empty(), "the flow is not read back for the device path");
    compare_paths("bundled network, B=9", ctx, samples, &out);
    assert_stage2_transfers(ctx, samples, &out);
}

/// Stage 2's transfers of one device-path batch, counted on the context's counter: the
/// readback is exactly the refined positions and summaries (plus the timestamps where the
/// device has them), and what goes up is the problems' own numbers, no occupancy.
fn assert_stage2_transfers(ctx: &GpuContext, samples: &[Sample], out: &Stage1Output) {
    let cfg = EvalConfig::default();
    let rcfg = RefinerConfig::default();
    let refiner = Refiner::new(rcfg.clone(), Some(ctx)).expect("refiner");
    let before = ctx.transfers.snapshot();
    let run = run_stage2(samples, out, &cfg, &refiner).expect("run_stage2");
    let moved = ctx.transfers.snapshot().since(before);
    assert!(run.on_device);
    let b = run.scenes.len() as u64;
    // Timestamps: 4 passes per chunk (one chunk here) and Gauss-Newton, two u64 each.
    let ts =
        if ctx.device.features().contains(wgpu::Features::TIMESTAMP_QUERY) { 5 * 16 } else { 0 };
    assert_eq!(moved.from_device, b * (4 * N_VARS as u64 + 64) + ts, "stage-2 readback");
    // Up: per problem its GnProblem, S + 2 reference-line samples, 50 targets, the initial
    // iterate and its Stage2Problem; per batch the constant band, the SDC boxes' bits and the
    // uniforms (a few hundred bytes).
    let per_problem = (std::mem::size_of::<GnProblem>()
        + 8 * (rcfg.n_stations as usize + 2)
        + 8 * N_STEPS
        + 4 * N_VARS
        + std::mem::size_of::<Stage2Problem>()) as u64;
    let lower = b * per_problem;
    assert!(
        moved.to_device >= lower && moved.to_device <= lower + 16 * 1024,
        "stage-2 upload {} B for {b} problems (problem data {lower} B)",
        moved.to_device
    );
    assert!(moved.to_device < b * REFINE_OCCUPANCY_LEN as u64 / 8, "no occupancy goes up");
    eprintln!(
        "stage 2 on the device, {b} problems: {} B up, {} B down",
        moved.to_device, moved.from_device
    );
}

#[test]
fn gpu_eval_counts_transfers_and_shards_carry_them_exactly() {
    let Some((ctx, _)) = shared("gpu_eval_counts_transfers_and_shards_carry_them_exactly") else {
        return;
    };
    let refiner = Refiner::new(RefinerConfig::default(), Some(ctx)).expect("refiner");
    let dir = tempfile::tempdir().expect("tempdir");
    let data = EvalInput::TfRecord {
        files: vec![
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("assets/data/val/synth-00000-of-00001.tfrecord"),
        ],
        features: FeatureConfig::opgp(),
    };
    // Constant velocity leaves nothing on the device: stage 2 takes the host path and
    // uploads each problem's u8 occupancy.
    let parts: Vec<Partial> = (0..3)
        .map(|i| {
            let o = EvalOptions {
                shard: ShardSpec::new(i, 3).expect("shard"),
                batch_items: 5,
                out_dir: Some(dir.path().to_path_buf()),
                ..EvalOptions::default()
            };
            let run = evaluate(&data, &ConstantVelocity, &refiner, &o).expect("shard run");
            let on_disk = Partial::read(&run.path.expect("written")).expect("partial reads");
            assert_eq!(on_disk.transfers, run.partial.transfers, "the partial file keeps them");
            run.partial
        })
        .collect();
    let mut sum = Transfers::default();
    for p in &parts {
        let t = p.transfers.expect("a GPU run counts transfers");
        assert!(t.stage2_host_batches > 0 && t.stage2_device_batches == 0);
        assert!(t.stage2.to_device >= p.accumulator.scenes * REFINE_OCCUPANCY_LEN as u64);
        sum.merge(&t);
    }
    let (merged, _) = merge_partials(&parts).expect("merge");
    assert_eq!(merged.transfers, Some(sum), "merged totals are the parts' sums");
    // With a part that has none (a CPU shard), per-scene figures cannot be made.
    let mut mixed = parts.clone();
    mixed[1].transfers = None;
    assert_eq!(merge_partials(&mixed).expect("merge").0.transfers, None);
    let report = EvalReport::new(&merged.accumulator, &merged.device, &merged.stage1)
        .with_transfers(merged.transfers.as_ref());
    let g = report.gpu.as_ref().expect("gpu section");
    let scenes = report.scenes as f64;
    assert!(scenes > 0.0);
    assert_eq!(g.stage2_bytes_to_device_per_scene, Some(sum.stage2.to_device as f64 / scenes));
    assert_eq!(g.stage2_bytes_from_device_per_scene, Some(sum.stage2.from_device as f64 / scenes));
    assert_eq!(
        g.bytes_to_device_per_scene,
        Some((sum.stage1.to_device + sum.stage2.to_device) as f64 / scenes)
    );
    assert_eq!(
        g.bytes_from_device_per_scene,
        Some((sum.stage1.from_device + sum.stage2.from_device) as f64 / scenes)
    );
    let json: serde_json::Value = serde_json::from_str(&report.to_json()).expect("json");
    let printed = json["gpu"]["stage2_bytes_to_device_per_scene"].as_f64().expect("in the JSON");
    let expected = g.stage2_bytes_to_device_per_scene.expect("scenes");
    assert!((printed - expected).abs() <= 1e-9 * printed);
    // A CPU run has no such section.
    let cpu = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    let o = EvalOptions { batch_items: 8, ..EvalOptions::default() };
    assert_eq!(
        evaluate(&data, &ConstantVelocity, &cpu, &o).expect("cpu run").partial.transfers,
        None
    );
}

//! `opgp eval` library: sharded runs merge exactly, hand-derived accumulator cases, counted
//! skips (corrupt record, scene without a route), and interrupted runs that keep and resume
//! their partial results. Stage 1 is the network-free constant-velocity baseline.

use std::cell::Cell;
use std::path::PathBuf;

use opgp::cache::build_shard;
use opgp::eval::accumulate::{ExactPlanning, FrameScore, OccupancyTable, scene_metrics};
use opgp::eval::report::{OccupancyRow, PlanningRow};
use opgp::eval::run::{Transfers, merge_partials};
use opgp::eval::stage1::current_occupancy;
use opgp::eval::stage2::{NO_ROUTE, build_refine_batch, flow_warped};
use opgp::eval::{
    BUNDLED_MODEL, ConstantVelocity, EvalConfig, EvalError, EvalInput, EvalOptions, EvalReport,
    NetworkStage1, Partial, PlanSelection, ShardSpec, Stage1, Stage1Output, evaluate,
    predict_checked,
};
use opgp::features::{BitPlanes, FeatureConfig, Sample, build_sample};
use opgp::gpu::TransferBytes;
use opgp::metrics::occupancy::{PrAuc, SoftIou};
use opgp::metrics::planning::{Comfort, PlanningMetrics};
use opgp::refine::{Refiner, RefinerConfig};
use opgp::womd::Scenario;
use opgp::womd::tfrecord::{ReaderOptions, RecordWriter, read_scenarios};

/// The bundled 24-scene synthetic shard.
fn bundled() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/data/val/synth-00000-of-00001.tfrecord")
}

fn input(files: Vec<PathBuf>) -> EvalInput {
    EvalInput::TfRecord { files, features: FeatureConfig::opgp() }
}

fn refiner() -> Refiner<'static> {
    Refiner::new(RefinerConfig::default(), None).expect("default refiner config is valid")
}

fn options(shard: ShardSpec, batch: usize, out: Option<PathBuf>) -> EvalOptions {
    EvalOptions { shard, batch_items: batch, out_dir: out, ..EvalOptions::default() }
}

fn report_json(p: &Partial) -> String {
    EvalReport::new(&p.accumulator, &p.device, &p.stage1).to_json()
}

fn first_sample() -> (Scenario, Sample) {
    let sc =
        read_scenarios(bundled(), ReaderOptions::default()).expect("bundled shard reads").remove(0);
    let anchor = sc.current_time_index() as usize;
    let s = build_sample(&sc, &FeatureConfig::opgp(), anchor).expect("bundled scene 0 featurises");
    (sc, s)
}

#[test]
fn four_shards_merged_equal_the_single_run_bit_for_bit() {
    let r = refiner();
    let whole = evaluate(
        &input(vec![bundled()]),
        &ConstantVelocity,
        &r,
        &options(ShardSpec::default(), 8, None),
    )
    .expect("single run");
    assert_eq!(whole.partial.accumulator.scenes, 24, "every bundled scene has a route");
    let dir = tempfile::tempdir().expect("tempdir");
    let mut parts = Vec::new();
    // Shards in reverse order and with another batch size: neither may change a bit.
    for i in (0..4).rev() {
        let o =
            options(ShardSpec::new(i, 4).expect("valid shard"), 3, Some(dir.path().to_path_buf()));
        let out = evaluate(&input(vec![bundled()]), &ConstantVelocity, &r, &o).expect("shard run");
        assert_eq!(out.partial.accumulator.scenes, 6, "24 scenes mod 4");
        let path = out.path.expect("written");
        assert_eq!(
            path.file_name().and_then(|n| n.to_str()),
            Some(format!("part-{i:05}-of-00004.json").as_str())
        );
        parts.push(Partial::read(&path).expect("partial reads back"));
    }
    let (merged, missing) = merge_partials(&parts).expect("merge");
    assert!(missing.is_empty() && merged.complete);
    assert_eq!(merged.accumulator, whole.partial.accumulator);
    assert_eq!(report_json(&merged), report_json(&whole.partial));
    // The same shard twice is refused.
    let twice = [parts[0].clone(), parts[0].clone()];
    assert!(matches!(merge_partials(&twice), Err(EvalError::Merge(_))));
}

#[test]
fn exact_planning_sums_are_hand_derived_and_order_free() {
    let m = |l2: [f32; 3], collision: bool, red: bool, gt_red: bool, jerk: f32| PlanningMetrics {
        l2_m: l2,
        ade_m: l2[0],
        collision,
        red_light: red,
        gt_red_light: gt_red,
        comfort: Comfort { jerk, ..Default::default() },
        ..Default::default()
    };
    let ms = [
        m([1.0, 2.0, f32::NAN], true, true, false, 0.1),
        m([3.0, 4.0, 5.0], false, true, true, 0.2),
        m([2.0, 3.0, 8.0], false, false, false, 0.3),
    ];
    let mut a = ExactPlanning::default();
    ms.iter().for_each(|x| a.add(x));
    let r = PlanningRow::of(&a);
    assert_eq!(r.l2_1s, Some(2.0));
    assert_eq!(r.l2_3s, Some(3.0));
    assert_eq!(r.l2_5s, Some(6.5), "NaN (invalid ground truth) is left out: (5 + 8) / 2");
    assert_eq!(r.collision_rate, Some(1.0 / 3.0));
    // Red light only where the log does not run it: 1 of the 2 such scenes.
    assert_eq!(r.red_light_rate, Some(0.5));
    assert_eq!(r.red_light_rate_all, Some(2.0 / 3.0));
    let jerk = r.jerk.expect("scored scenes");
    assert!((jerk - 0.2).abs() < 1e-7, "jerk {jerk}");
    // Any grouping of the same scenes gives identical sums (unlike f64 addition).
    let mut b = ExactPlanning::default();
    let (mut p, mut q) = (ExactPlanning::default(), ExactPlanning::default());
    p.add(&ms[2]);
    q.add(&ms[1]);
    q.add(&ms[0]);
    b.merge(&q);
    b.merge(&p);
    assert_eq!(a, b);
    assert_ne!((0.1f64 + 0.2) + 0.3, 0.1f64 + (0.2 + 0.3), "the f64 sums this avoids");
}

#[test]
fn collision_needs_more_than_three_cells_and_errors_are_hand_derived() {
    let (_, mut s) = first_sample();
    s.observed = BitPlanes::new(15, 128, 128);
    s.occluded = BitPlanes::new(15, 128, 128);
    s.ego_future_mask = BitPlanes::new(5, 128, 128);
    s.agents.size[0] = 4.0;
    s.agents.size[1] = 1.8;
    // 10 m/s straight ahead: at t = 1 s the ego is at x = 10 m, i.e. row 96 − 16 = 80, col 64.
    let plan: [[f32; 3]; 50] = std::array::from_fn(|k| [(k + 1) as f32, 0.0, 0.0]);
    // The log is 3 m ahead of the plan everywhere: L2 = ADE = 3.
    for k in 0..50 {
        s.ego_future[k * 5] = (k + 1) as f32 + 3.0;
        s.ego_future[k * 5 + 1] = 0.0;
        s.ego_future_valid[k] = 1;
    }
    let cfg = EvalConfig::default();
    for (r, c) in [(80, 64), (80, 65), (80, 63)] {
        s.observed.set(0, r, c);
    }
    let m = scene_metrics(&s, &plan, &cfg).expect("metrics");
    assert!(!m.collision, "3 cells under the box are not a collision (code: > 3)");
    assert_eq!(m.l2_m, [3.0, 3.0, 3.0]);
    assert!((m.ade_m - 3.0).abs() < 1e-6);
    s.observed.set(0, 79, 64);
    assert!(scene_metrics(&s, &plan, &cfg).expect("metrics").collision, "4 cells are");
    // The same cells on the ego's own mask do not count.
    for (r, c) in [(80, 64), (80, 65), (80, 63), (79, 64)] {
        s.ego_future_mask.set(0, r, c);
    }
    assert!(!scene_metrics(&s, &plan, &cfg).expect("metrics").collision);
}

#[test]
fn occupancy_table_matches_independent_pr_auc_and_hand_soft_iou() {
    let (_, mut s) = first_sample();
    s.observed = BitPlanes::new(15, 128, 128);
    s.occluded = BitPlanes::new(15, 128, 128);
    s.ego_future_mask = BitPlanes::new(5, 128, 128);
    s.observed.set(0, 0, 100);
    s.observed.set(0, 0, 101);
    let n = 128 * 128;
    let mut pred = vec![0.0f32; 4 * 5 * n];
    pred[100] = 1.0;
    pred[5000] = 0.5;
    let mut t = OccupancyTable::default();
    t.add(&s, &pred, true);
    let v = OccupancyRow::of(&t.classes[0]);
    assert_eq!(v.frames_counted, 1, "only t = 1 s has true vehicle occupancy");
    // soft-IoU = I / (T + P − I) = 1 / (2 + 1.5 − 1).
    let (soft_iou, auc) = (v.soft_iou.expect("one frame"), v.auc.expect("one frame"));
    assert!((soft_iou - 0.4).abs() < 1e-12, "{soft_iou}");
    // checks/lib/prauc.py (independent Keras PR-AUC) on the same 16384 cells.
    assert!((auc - 0.500_305_512_551_824_6).abs() < 1e-9, "{auc}");
    for c in 1..4 {
        assert_eq!(OccupancyRow::of(&t.classes[c]).frames_counted, 0);
    }
}

#[test]
fn one_pass_frame_sums_equal_the_metrics_accumulators() {
    // splitmix64 draws: sparse truth, predictions with exact 0, 1, tiny values and NaN.
    let mut z = 42u64;
    let mut next = move || {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut x = z;
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^ (x >> 31)
    };
    let n = 5000;
    let truth: Vec<u8> = (0..n).map(|_| u8::from(next() % 7 == 0)).collect();
    let pred: Vec<f32> = (0..n)
        .map(|_| match next() % 10 {
            0 => 0.0,
            1 => 1.0,
            2 => f32::NAN,
            3 => 1e-9,
            _ => (next() % 1_000_000) as f32 / 1e6,
        })
        .collect();
    let mut fast = FrameScore::default();
    fast.add(&truth, &pred);
    let t32: Vec<f32> = truth.iter().map(|&t| f32::from(t)).collect();
    let (mut auc, mut iou) = (PrAuc::default(), SoftIou::default());
    auc.add(&t32, &pred);
    iou.add(&t32, &pred);
    assert_eq!(fast.auc, auc);
    assert_eq!(fast.iou, iou);
    assert!(fast.nonempty);
}

#[test]
fn corrupt_record_and_scene_without_route_are_counted_skips() {
    let scs = read_scenarios(bundled(), ReaderOptions::default()).expect("bundled shard reads");
    let mut w = RecordWriter::new(Vec::new());
    w.write_scenario(&scs[0]).expect("write");
    let bad = w.write_scenario(&scs[1]).expect("write");
    let mut no_map = scs[2].clone();
    no_map.map_features.clear();
    w.write_scenario(&no_map).expect("write");
    let mut bytes = w.finish().expect("finish");
    bytes[bad as usize + 12 + 10] ^= 0xff; // inside the payload: a CRC mismatch
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("mixed.tfrecord");
    std::fs::write(&file, bytes).expect("write file");
    let r = refiner();
    let whole = evaluate(
        &input(vec![file.clone()]),
        &ConstantVelocity,
        &r,
        &options(ShardSpec::default(), 8, None),
    )
    .expect("run");
    let acc = &whole.partial.accumulator;
    assert_eq!(acc.scenes, 1);
    assert_eq!(acc.skipped.get("corrupt_record"), Some(&1));
    assert_eq!(acc.skipped.get("no_route"), Some(&1));
    // Sharded, the skips are counted once in total.
    let parts: Vec<Partial> = (0..2)
        .map(|i| {
            evaluate(
                &input(vec![file.clone()]),
                &ConstantVelocity,
                &r,
                &options(ShardSpec::new(i, 2).expect("shard"), 8, None),
            )
            .expect("shard")
            .partial
        })
        .collect();
    assert_eq!(merge_partials(&parts).expect("merge").0.accumulator, *acc);
    // A cached sample whose route is empty is left out of stage 2 with the same reason.
    let (_, mut s) = first_sample();
    s.route.x.clear();
    s.route.y.clear();
    let out = ConstantVelocity.predict(std::slice::from_ref(&s)).expect("predict");
    let b =
        build_refine_batch(std::slice::from_ref(&s), &out, &EvalConfig::default()).expect("batch");
    assert!(b.batch.is_empty() && b.scenes.is_empty());
    assert_eq!(b.skips, vec![(0, NO_ROUTE)]);
}

/// GPU transfer totals (set by hand here: no GPU in this binary) survive the partial file,
/// add up under merge, vanish when a part has none, and become per-scene figures in the
/// report's `gpu` section; a CPU run has no such section.
#[test]
fn transfers_survive_partial_files_and_merge_into_per_scene_figures() {
    let r = refiner();
    let dir = tempfile::tempdir().expect("tempdir");
    let bytes = |to_device, from_device| TransferBytes { to_device, from_device };
    let mut parts = Vec::new();
    for i in 0..2u64 {
        let o = options(ShardSpec::new(i as usize, 2).expect("shard"), 8, None);
        let mut p =
            evaluate(&input(vec![bundled()]), &ConstantVelocity, &r, &o).expect("run").partial;
        assert_eq!(p.transfers, None, "a CPU run counts no transfers");
        assert!(!report_json(&p).contains("\"gpu\""), "and reports none");
        p.transfers = Some(Transfers {
            stage1: bytes(1_000_003 + i, 500_001),
            stage2: bytes(9_000 + 7 * i, 480),
            stage2_device_batches: 2,
            stage2_host_batches: i,
        });
        let path = dir.path().join(format!("part-{i}.json"));
        p.write(&path).expect("write");
        let back = Partial::read(&path).expect("read");
        assert_eq!(back.transfers, p.transfers, "the partial file keeps them exactly");
        parts.push(back);
    }
    let (merged, _) = merge_partials(&parts).expect("merge");
    let want = Transfers {
        stage1: bytes(2_000_007, 1_000_002),
        stage2: bytes(18_007, 960),
        stage2_device_batches: 4,
        stage2_host_batches: 1,
    };
    assert_eq!(merged.transfers, Some(want));
    let report = EvalReport::new(&merged.accumulator, &merged.device, &merged.stage1)
        .with_transfers(merged.transfers.as_ref());
    assert_eq!(report.scenes, 24);
    let v: serde_json::Value = serde_json::from_str(&report.to_json()).expect("json");
    for (key, want) in [
        ("bytes_to_device_per_scene", 2_018_014.0 / 24.0),
        ("bytes_from_device_per_scene", 1_000_962.0 / 24.0),
        ("stage2_bytes_to_device_per_scene", 18_007.0 / 24.0),
        ("stage2_bytes_from_device_per_scene", 40.0),
    ] {
        // serde_json's default float parsing may be one ulp off what was printed.
        let got = v["gpu"][key].as_f64().unwrap_or_else(|| panic!("gpu.{key} missing"));
        assert!((got - want).abs() <= 1e-12 * want, "gpu.{key}: {got} vs {want}");
    }
    let g = report.gpu.as_ref().expect("gpu section");
    assert_eq!(g.stage2_bytes_to_device_per_scene, Some(18_007.0 / 24.0));
    assert_eq!(v["gpu"]["totals"]["stage2_device_batches"].as_u64(), Some(4));
    assert!(report.to_markdown().contains("GPU transfers per scene"));
    parts[0].transfers = None;
    assert_eq!(merge_partials(&parts).expect("merge").0.transfers, None, "a CPU part among them");
}

/// Constant velocity that fails on its `fail_on`-th batch (a crash mid-run).
struct Crashing {
    fail_on: usize,
    calls: Cell<usize>,
}

impl Stage1 for Crashing {
    fn name(&self) -> String {
        ConstantVelocity.name()
    }
    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        self.calls.set(self.calls.get() + 1);
        if self.calls.get() == self.fail_on {
            return Err(EvalError::stage1("crashing", "simulated crash"));
        }
        ConstantVelocity.predict(samples)
    }
}

#[test]
fn interrupted_run_keeps_its_partial_results_and_resumes_to_the_same_numbers() {
    let r = refiner();
    let dir = tempfile::tempdir().expect("tempdir");
    let o = options(ShardSpec::default(), 4, Some(dir.path().to_path_buf()));
    let crash = Crashing { fail_on: 3, calls: Cell::new(0) };
    assert!(evaluate(&input(vec![bundled()]), &crash, &r, &o).is_err());
    let path = dir.path().join(ShardSpec::default().file_name());
    let kept = Partial::read(&path).expect("the partial written before the crash survives");
    assert!(!kept.complete);
    assert_eq!(kept.items_done, 8, "two batches of 4 scenarios");
    assert_eq!(kept.accumulator.scenes, 8);
    assert!(!dir.path().join("part-00000-of-00001.json.tmp").exists());
    // The rerun continues after the 8 counted scenarios and ends with the uninterrupted numbers.
    let resumed = evaluate(&input(vec![bundled()]), &ConstantVelocity, &r, &o).expect("resume");
    assert_eq!(resumed.resumed_items, 8);
    let whole = evaluate(
        &input(vec![bundled()]),
        &ConstantVelocity,
        &r,
        &options(ShardSpec::default(), 8, None),
    )
    .expect("single run");
    assert_eq!(report_json(&resumed.partial), report_json(&whole.partial));
    let last = Partial::read(&path).expect("final partial");
    assert!(last.complete && last.items_done == 24);
    assert!(last.accumulator == resumed.partial.accumulator, "the file holds the final sums");
}

#[test]
fn stage1_output_from_flat_tensors_and_top_mode() {
    let (h, w) = (2, 3);
    let plans: Vec<f32> = (0..2 * 3 * 150).map(|i| i as f32).collect(); // B = 2, k = 3
    let scores = vec![0.1, 0.7, 0.7, f32::NAN, -1.0, -2.0];
    let out = Stage1Output::from_flat(3, h, w, vec![0.0; 2 * 4 * 5 * h * w], &plans, scores)
        .expect("whole plans");
    out.validate(2, h, w).expect("shapes");
    assert_eq!(out.top_mode(0), 1, "first of the tied maxima");
    assert_eq!(out.top_mode(1), 1, "NaN never wins");
    assert_eq!(
        out.chosen_plan(1, PlanSelection::TopScore)[2],
        [(4 * 150 + 6) as f32, (4 * 150 + 7) as f32, (4 * 150 + 8) as f32]
    );
    assert!(out.validate(3, h, w).is_err());
    assert!(Stage1Output::from_flat(3, h, w, vec![], &plans[1..], vec![]).is_err());
}

#[test]
fn shard_spec_from_arguments_and_environment() {
    assert_eq!(ShardSpec::parse("1/4").expect("valid"), ShardSpec { index: 1, count: 4 });
    for bad in ["4/4", "x/2", "1", "0/0"] {
        assert!(ShardSpec::parse(bad).is_err(), "{bad}");
    }
    let env = |pairs: &'static [(&'static str, &'static str)]| {
        move |k: &str| pairs.iter().find(|p| p.0 == k).map(|p| p.1.to_string())
    };
    let slurm = env(&[
        ("SLURM_ARRAY_TASK_ID", "3"),
        ("SLURM_ARRAY_TASK_MIN", "1"),
        ("SLURM_ARRAY_TASK_COUNT", "4"),
    ]);
    assert_eq!(
        ShardSpec::resolve(None, None, slurm).expect("slurm"),
        ShardSpec { index: 2, count: 4 }
    );
    assert!(
        ShardSpec::resolve(None, None, env(&[("JOB_COMPLETION_INDEX", "2")])).is_err(),
        "a Job index needs --num-shards"
    );
    assert_eq!(
        ShardSpec::resolve(None, Some(3), env(&[("JOB_COMPLETION_INDEX", "2")])).expect("job"),
        ShardSpec { index: 2, count: 3 }
    );
    assert_eq!(
        ShardSpec::resolve(Some("0/2"), None, env(&[("JOB_COMPLETION_INDEX", "1")]))
            .expect("flag wins"),
        ShardSpec { index: 0, count: 2 }
    );
    assert_eq!(ShardSpec::resolve(None, None, env(&[])).expect("none"), ShardSpec::default());
}

#[test]
fn a_sample_cache_gives_the_numbers_of_its_tfrecords() {
    let dir = tempfile::tempdir().expect("tempdir");
    let shard = dir.path().join("val.opgc");
    let report =
        build_shard(&bundled(), &shard, &FeatureConfig::opgp(), ReaderOptions::default(), |_| {})
            .expect("cache builds");
    assert_eq!(report.samples, 24);
    let r = refiner();
    let cache =
        EvalInput::Cache { path: dir.path().to_path_buf(), features: FeatureConfig::opgp() };
    let from_cache = evaluate(
        &cache,
        &ConstantVelocity,
        &r,
        &options(ShardSpec::new(1, 3).expect("shard"), 5, None),
    )
    .expect("cache run");
    let from_files = evaluate(
        &input(vec![bundled()]),
        &ConstantVelocity,
        &r,
        &options(ShardSpec::new(1, 3).expect("shard"), 8, None),
    )
    .expect("tfrecord run");
    assert_eq!(from_cache.partial.accumulator.scenes, 8);
    assert_eq!(report_json(&from_cache.partial), report_json(&from_files.partial));
}

/// The flow warp on hand-derived cases: origins are the current occupancy (t = 1 s) and the
/// previous unwarped frame (later), integer flows shift exactly (dx along columns, dy along
/// rows, `[2][5][H][W]`), the occluded channel is left alone; stage 2 gets the warped occupancy only when configured and the model has flow.
#[test]
fn flow_warp_multiplies_by_the_traced_origin() {
    let (_, s) = first_sample();
    let samples = std::slice::from_ref(&s);
    let (h, w) = (s.history.height, s.history.width);
    let n = h * w;
    let current = current_occupancy(&s);
    assert!(current[..n].iter().sum::<f32>() > 10.0, "the scene has vehicles now");
    // Frame t of class c holds the constant 0.9 − 0.1·t; the occluded class 0.5.
    let occ: Vec<f32> = (0..4 * 5)
        .flat_map(|ct| {
            std::iter::repeat_n(if ct / 5 == 3 { 0.5 } else { 0.9 - 0.1 * (ct % 5) as f32 }, n)
        })
        .collect();
    // Flow `[2][5][H][W]`: frame 0 points 3 columns right (dx = +3), frame 2 two rows down
    // (dy = +2), the others are still.
    let mut flow = vec![0.0f32; 2 * 5 * n];
    flow[..n].fill(3.0);
    flow[(5 + 2) * n..(5 + 3) * n].fill(2.0);
    let warped = flow_warped(&s, &occ, &flow);
    let at = |c: usize, t: usize, r: usize, col: usize| warped[(c * 5 + t) * n + r * w + col];
    let mut shifted = 0;
    for c in 0..3 {
        for r in 0..h {
            for col in 0..w {
                let origin = if col + 3 < w { current[c * n + r * w + col + 3] } else { 0.0 };
                assert!(
                    (at(c, 0, r, col) - 0.9 * origin).abs() < 1e-6,
                    "class {c} t 1 s ({r}, {col})"
                );
                shifted += usize::from(origin > 0.0);
                // Times the previous frame's unwarped value where the flow traces, zero off the grid.
                for t in 1..5 {
                    let inside = t != 2 || r + 2 < h;
                    let want = if inside {
                        (0.9 - 0.1 * t as f32) * (0.9 - 0.1 * (t - 1) as f32)
                    } else {
                        0.0
                    };
                    assert!(
                        (at(c, t, r, col) - want).abs() < 1e-6,
                        "class {c} frame {t} ({r}, {col})"
                    );
                }
            }
        }
    }
    assert!(shifted > 10);
    assert!(warped[15 * n..].iter().all(|&p| p == 0.5), "occluded untouched");
    // Stage 2's grid, from the definition: frame 0 is 255 wherever an agent is now; frames
    // 1..5 combine v = clamp(vehicle + occluded) kept at or above the threshold, plus the gain
    // times pedestrians and cyclists where present now, clamped, floored, ego cells cleared.
    let ego = s.history_ego.plane_u8(s.history_ego.planes - 1);
    let present: Vec<bool> =
        (0..3).map(|c| current[c * n..(c + 1) * n].iter().any(|&v| v > 0.0)).collect();
    let combine = |p: &[f32], cfg: &EvalConfig| -> Vec<u8> {
        let mut out = vec![0u8; 6 * n];
        for cell in 0..n {
            out[cell] = if (0..3).any(|c| current[c * n + cell] > 0.0) { 255 } else { 0 };
            for t in 0..5 {
                if ego[cell] != 0 {
                    continue;
                }
                let at = |c: usize| p[(c * 5 + t) * n + cell];
                let v = (at(0) + at(3)).min(1.0);
                let mut x = if v >= cfg.occupancy_threshold { v } else { 0.0 };
                for c in 1..3 {
                    if present[c] {
                        x += cfg.vru_gain * at(c);
                    }
                }
                let x = x.min(1.0);
                out[(t + 1) * n + cell] =
                    if x < cfg.occupancy_floor { 0 } else { (x * 255.0).round() as u8 };
            }
        }
        out
    };
    let plain =
        Stage1Output::from_flat(1, h, w, occ.clone(), &[0.0; 150], vec![1.0]).expect("output");
    let with_flow = plain.clone().with_flow(flow);
    with_flow.validate(1, h, w).expect("shapes with flow");
    let batch = |out: &Stage1Output, cfg: &EvalConfig| {
        build_refine_batch(samples, out, cfg).expect("batch").batch.occupancy
    };
    // Every value kept (threshold and floor 0, gain 1): the warped classes summed and clamped;
    // unwarped where the warp is off or the model has no flow.
    let keep_all = EvalConfig {
        occupancy_threshold: 0.0,
        occupancy_floor: 0.0,
        vru_gain: 1.0,
        ..EvalConfig::default()
    };
    assert_eq!(batch(&with_flow, &keep_all), combine(&warped, &keep_all));
    let no_warp = EvalConfig { flow_warp: false, ..keep_all.clone() };
    assert_eq!(batch(&with_flow, &no_warp), combine(&occ, &no_warp));
    assert_eq!(batch(&plain, &keep_all), combine(&occ, &keep_all));
    // The defaults (threshold 0.3, gain 10, floor 0.1): pedestrians and cyclists, where
    // present, saturate; some cells are dropped, some kept below 1.
    let d = EvalConfig::default();
    let got = batch(&with_flow, &d);
    assert_eq!(got, combine(&warped, &d));
    assert!(got[n..].contains(&0) && got[n..].contains(&255));
    // Table II scores the network's own output: the checked prediction is not warped.
    assert_eq!(predict_checked(&Fixed(with_flow), samples).expect("predict").occupancy, occ);
}

/// A stage 1 that returns one fixed output.
struct Fixed(Stage1Output);

impl Stage1 for Fixed {
    fn name(&self) -> String {
        "fixed".into()
    }
    fn predict(&self, _: &[Sample]) -> Result<Stage1Output, EvalError> {
        Ok(self.0.clone())
    }
}

/// The paper's central claim on the bundled smoke set with the bundled model and the default
/// configs: refinement collides less than the top-scoring network plan (measured 3 of 24
/// scenes → 1) and keeps the 5 s error within 25 % of it (4.66 → 3.37 m). A regression guard
/// on 24 scenes, not evidence: the benchmark split is (README).
#[test]
fn refinement_collides_less_than_vanilla_il_on_the_bundled_data() {
    let model = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL);
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let net = NetworkStage1::load(&model, burn::tensor::Device::ndarray())
        .expect("the bundled model loads");
    let run = evaluate(
        &input(vec![bundled()]),
        &net,
        &refiner(),
        &options(ShardSpec::default(), 8, None),
    )
    .expect("evaluate");
    let acc = &run.partial.accumulator;
    assert_eq!(acc.scenes, 24);
    let (il, op) = (PlanningRow::of(&acc.vanilla_il), PlanningRow::of(&acc.opgp));
    let rate = |r: &PlanningRow| r.collision_rate.expect("24 scenes");
    let l2 = |r: &PlanningRow| r.l2_5s.expect("24 scenes");
    assert!(rate(&op) < rate(&il), "collisions: OPGP {} vs Vanilla-IL {}", rate(&op), rate(&il));
    assert!(l2(&op) <= 1.25 * l2(&il), "L2 at 5 s: OPGP {} vs Vanilla-IL {}", l2(&op), l2(&il));
}

/// Constant velocity fanned into three modes: the plan scaled by 0 (standing), 1 and 1.1,
/// with probabilities 0.4, 0.3, 0.3. The top score is the standing plan; the expected L2 at
/// 5 s (ends 0, e and 1.1·e along one line: 0.3·e + 0.33·e, 0.4·e + 0.03·e, 0.44·e + 0.03·e)
/// is least for the unscaled one.
struct Fanned;

impl Stage1 for Fanned {
    fn name(&self) -> String {
        "fanned-cv".into()
    }
    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        let cv = ConstantVelocity.predict(samples)?;
        let scale = |p: &opgp::eval::stage1::Plan, f: f32| p.map(|[x, y, h]| [f * x, f * y, h]);
        let plans = cv.plans.iter().flat_map(|p| [scale(p, 0.0), *p, scale(p, 1.1)]).collect();
        let scores =
            cv.plans.iter().flat_map(|_| [0.4f32.ln(), 0.3f32.ln(), 0.3f32.ln()]).collect();
        Ok(Stage1Output { modes: 3, plans, scores, ..cv })
    }
}

/// Constant velocity standing still (the fanned model's top-scoring mode).
struct Standing;

impl Stage1 for Standing {
    fn name(&self) -> String {
        "standing".into()
    }
    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        let mut cv = ConstantVelocity.predict(samples)?;
        for p in &mut cv.plans {
            *p = p.map(|[_, _, h]| [0.0, 0.0, h]);
        }
        Ok(cv)
    }
}

#[test]
fn plan_selection_decides_which_mode_vanilla_il_and_stage_2_take() {
    let r = refiner();
    let run = |stage1: &dyn Stage1, rule: PlanSelection| {
        let mut o = options(ShardSpec::default(), 8, None);
        o.config.plan_selection = rule;
        evaluate(&input(vec![bundled()]), stage1, &r, &o).expect("run").partial.accumulator
    };
    let top = run(&Fanned, PlanSelection::TopScore);
    let expected = run(&Fanned, PlanSelection::MinExpectedFde);
    let standing = run(&Standing, PlanSelection::TopScore);
    let cv = run(&ConstantVelocity, PlanSelection::TopScore);
    // Vanilla-IL and OPGP (refined from the chosen plan) are exactly those of the
    // one-mode model whose plan the rule picks.
    assert!(top.vanilla_il == standing.vanilla_il && top.opgp == standing.opgp);
    assert!(expected.vanilla_il == cv.vanilla_il && expected.opgp == cv.opgp);
    assert!(top.vanilla_il != cv.vanilla_il, "the two plans must score differently");
    // The top-1 count is the top-scoring mode's under either rule; the chosen count follows
    // the rule.
    assert_eq!(top.top1_min_fde, expected.top1_min_fde);
    assert_eq!(top.chosen_min_fde, top.top1_min_fde);
    assert_ne!(expected.chosen_min_fde, expected.top1_min_fde);
}

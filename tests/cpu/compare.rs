//! `opgp eval --compare` against its independent reference: every row equals the row of a
//! plain `evaluate` run with that stage 1 and that one protocol or refiner change, on the same
//! scenes; the paired counts equal the plain run's; the occupancy-only network's Table II
//! equals the scores of its own occupancy output.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use opgp::eval::config::OccupancySource;
use opgp::eval::{
    CompareModels, CompareOptions, ConstantVelocity, EvalConfig, EvalInput, EvalOptions,
    EvalReport, NetworkStage1, OccupancyTable, Stage1, compare, evaluate,
};
use opgp::features::{FeatureConfig, Sample, scenario_samples};
use opgp::model::{Opgp, OpgpConfig, PlanHeadKind};
use opgp::refine::{Refiner, RefinerConfig};
use opgp::womd::tfrecord::{ReaderOptions, RecordWriter, read_scenarios};

use crate::common::rng::rng_lock;

/// The first `n` scenes of the bundled shard and, last, a copy of the first without its map
/// (no route: a counted skip), as a TFRecord file in `dir`.
fn scenes(dir: &Path, n: usize) -> PathBuf {
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets/data/val/synth-00000-of-00001.tfrecord");
    let all = read_scenarios(src, ReaderOptions::default()).expect("bundled shard");
    let mut w = RecordWriter::new(Vec::new());
    for s in all.iter().take(n) {
        w.write_scenario(s).expect("write");
    }
    let mut no_map = all[0].clone();
    no_map.map_features.clear();
    w.write_scenario(&no_map).expect("write");
    let path = dir.join("scenes.tfrecord");
    std::fs::write(&path, w.finish().expect("finish")).expect("write file");
    path
}

/// A run folder holding a freshly initialised tiny network with planning head `head`.
fn fresh_run(dir: &Path, name: &str, head: PlanHeadKind, seed: u64) -> PathBuf {
    let path = format!("{}/assets/configs/tiny.toml", env!("CARGO_MANIFEST_DIR"));
    let mut cfg = OpgpConfig::from_file(&path).expect("tiny config");
    cfg.plan.head = head;
    if head == PlanHeadKind::Dim {
        cfg.plan.modes = 1;
    }
    let run = dir.join(name);
    std::fs::create_dir_all(run.join("checkpoint")).expect("run folder");
    std::fs::write(run.join("config.toml"), cfg.to_toml_string().expect("toml")).expect("config");
    let device = Device::ndarray();
    device.seed(seed);
    Opgp::new(&cfg, &device)
        .expect("network")
        .save(run.join("checkpoint/model.bpk"))
        .expect("save");
    run
}

fn load(run: &Path) -> NetworkStage1 {
    NetworkStage1::load(run, Device::ndarray()).expect("load run")
}

/// The plain evaluation of `stage1` with `config` and `refiner`.
fn plain(
    input: &EvalInput,
    stage1: &dyn Stage1,
    config: EvalConfig,
    refiner: RefinerConfig,
) -> EvalReport {
    let refiner = Refiner::new(refiner, None).expect("refiner");
    let options = EvalOptions { batch_items: 3, config, ..EvalOptions::default() };
    let p = evaluate(input, stage1, &refiner, &options).expect("evaluate").partial;
    EvalReport::new(&p.accumulator, &p.device, &p.stage1)
}

/// Every row and key `shared/checks/L-baselines` reads from `{"compare": …}` (written out
/// here, not taken from `compare::ROWS`, so that a renamed row fails).
pub fn assert_check_keys(v: &serde_json::Value) {
    let c = &v["compare"];
    for row in [
        "vanilla_il",
        "dim",
        "dim_stage2",
        "opgp",
        "opgp_no_warp",
        "opgp_no_safety",
        "opgp_oracle",
        "constant_velocity",
    ] {
        for k in ["collision_rate", "l2_5s", "jerk"] {
            assert!(c["planning"][row][k].is_number(), "{row}.{k}");
            assert!(c["planning"][row]["ci95"][k].is_array(), "{row}.ci95.{k}");
        }
    }
    assert!(c["planning"]["log"]["jerk"].is_number());
    for row in ["opgp", "occupancy_only", "persistence"] {
        assert!(c["occupancy"][row]["vehicle"]["auc"].is_number(), "{row}");
    }
}

#[test]
fn every_compare_row_equals_its_plain_evaluation() {
    let _g = rng_lock();
    let dir = tempfile::tempdir().expect("tempdir");
    let file = scenes(dir.path(), 5);
    let input = EvalInput::TfRecord { files: vec![file.clone()], features: FeatureConfig::opgp() };
    let opgp = load(&fresh_run(dir.path(), "opgp", PlanHeadKind::Modes, 1));
    let dim = load(&fresh_run(dir.path(), "dim", PlanHeadKind::Dim, 2));
    let occ = load(&fresh_run(dir.path(), "occ", PlanHeadKind::None, 3));
    let models = CompareModels { opgp: &opgp, dim: &dim, occupancy_only: &occ };
    // Batches of 2 (the plain runs use 3): rows do not depend on where batches start.
    let options = CompareOptions { batch_items: 2, ..CompareOptions::default() };
    let mut seen = Vec::new();
    let report = compare(&input, &models, None, &options, &mut |n| seen.push(n)).expect("compare");
    assert_eq!(seen.last(), Some(&6), "progress counts the scenes read");
    let c = &report.compare;

    let (cfg, rcfg) = (EvalConfig::default(), RefinerConfig::default());
    let base = plain(&input, &opgp, cfg.clone(), rcfg.clone());
    assert_eq!(c.scenes, base.scenes);
    assert_eq!(c.skipped, base.skipped);
    assert_eq!(c.skipped.values().sum::<u64>(), 1, "the scene without a map");
    assert_eq!(c.planning.vanilla_il, base.planning.vanilla_il);
    assert_eq!(c.planning.opgp, base.planning.opgp);
    assert_eq!(c.planning.log, base.planning.log);
    assert_eq!(c.paired["opgp"], base.planning.paired);
    assert_eq!(c.occupancy.opgp, base.occupancy);

    let no_warp =
        plain(&input, &opgp, EvalConfig { flow_warp: false, ..cfg.clone() }, rcfg.clone());
    assert_eq!(c.planning.opgp_no_warp, no_warp.planning.opgp);
    let no_safety =
        plain(&input, &opgp, cfg.clone(), RefinerConfig { w_safety: 0.0, ..rcfg.clone() });
    assert_eq!(c.planning.opgp_no_safety, no_safety.planning.opgp);
    let oracle = plain(
        &input,
        &opgp,
        EvalConfig { occupancy_source: OccupancySource::Oracle, ..cfg.clone() },
        rcfg.clone(),
    );
    assert_eq!(c.planning.opgp_oracle, oracle.planning.opgp);
    // The arms are different runs (an untrained network's occupancy is not the log's).
    assert_ne!(c.planning.opgp_oracle, c.planning.opgp);

    let d = plain(&input, &dim, cfg.clone(), rcfg.clone());
    let mut dim_row = d.planning.vanilla_il.clone();
    // One mode: always the min-FDE one; not a DIM metric.
    (dim_row.top1_min_fde_rate, dim_row.chosen_min_fde_rate) = (None, None);
    assert_eq!(c.planning.dim, dim_row);
    assert_eq!(c.planning.dim_stage2, d.planning.opgp);

    let cv = plain(&input, &ConstantVelocity, cfg.clone(), rcfg);
    let mut cv_row = cv.planning.vanilla_il.clone();
    (cv_row.top1_min_fde_rate, cv_row.chosen_min_fde_rate) = (None, None);
    assert_eq!(c.planning.constant_velocity, cv_row);
    assert_eq!(c.planning.constant_velocity_stage2, cv.planning.opgp);

    // Discordant pairs against Vanilla-IL add up: row = Vanilla-IL − removed + added.
    let il = c.planning.vanilla_il.collisions;
    for (name, _, _, _) in opgp::eval::compare::ROWS.iter().skip(1) {
        let row = report.planning_row(name).expect("row");
        let t = &c.paired[*name];
        assert_eq!(row.collisions + t.collision.removed, il + t.collision.added, "{name}");
        assert!(t.collision.removed <= il && t.collision.added <= c.scenes - il, "{name}");
    }
    assert_eq!(c.occupancy.persistence, cv.occupancy);

    // The occupancy-only network, scored by hand on the same samples.
    let mut table = OccupancyTable::default();
    let scs = read_scenarios(&file, ReaderOptions::default()).expect("scenes");
    let samples: Vec<Sample> = scs[..5]
        .iter()
        .flat_map(|s| scenario_samples(s, &FeatureConfig::opgp()).expect("featurises").samples)
        .map(|(_, s)| s.expect("sample"))
        .collect();
    assert_eq!(samples.len() as u64, c.scenes, "every bundled scene has a route");
    let occ_out = occ.predict_occupancy(&samples).expect("occupancy");
    let n = occ_out.len() / samples.len();
    for (i, s) in samples.iter().enumerate() {
        table.add(s, &occ_out[i * n..(i + 1) * n], cfg.mask_ego_occupancy);
    }
    let rows = opgp::eval::report::occupancy_rows(&table);
    assert_eq!(c.occupancy.occupancy_only, rows);
    assert!(occ.predict(&samples).is_err(), "no planning head: predict is an error");

    // The JSON the acceptance check reads.
    let v: serde_json::Value = serde_json::from_str(&report.to_json()).expect("json");
    assert_check_keys(&v);
    let md = report.to_markdown();
    assert!(md.contains("DIM-OPGP + stage 2") && md.contains("occupancy only"), "{md}");

    // A sample cache of the same scenes: the same rows and skips (preprocess's included).
    let cache_dir = dir.path().join("cache");
    std::fs::create_dir_all(&cache_dir).expect("cache dir");
    opgp::cache::build_shard(
        &file,
        &cache_dir.join("scenes.opgc"),
        &FeatureConfig::opgp(),
        ReaderOptions::default(),
        |_| {},
    )
    .expect("cache builds");
    let cache = EvalInput::Cache { path: cache_dir, features: FeatureConfig::opgp() };
    let from_cache = compare(&cache, &models, None, &options, &mut |_| {}).expect("compare cache");
    let k = &from_cache.compare;
    assert_eq!(k.planning, c.planning);
    assert_eq!(k.paired, c.paired);
    assert_eq!(k.occupancy, c.occupancy);
    assert_eq!(k.skipped, c.skipped);

    // The base protocol must be the method itself: the ablations are the compare's job.
    let bad = CompareOptions {
        config: EvalConfig { flow_warp: false, ..EvalConfig::default() },
        ..options
    };
    let err = compare(&input, &models, None, &bad, &mut |_| {}).expect_err("ablated base");
    assert!(err.to_string().contains("flow_warp = true"), "{err}");
}

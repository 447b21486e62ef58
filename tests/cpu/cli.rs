//! The `opgp` binary end to end: exit codes, JSON contracts, one-line errors.

use crate::common::womd as common_womd;

use std::path::PathBuf;
use std::process::Command;

/// Runs the `opgp` binary: (success, stdout, stderr).
pub(crate) fn opgp(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_opgp")).args(args).output().expect("run opgp");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The JSON object on the last line of a `--json` run's stdout.
pub(crate) fn last_json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.trim().lines().last().expect("one JSON line")).expect("JSON")
}

#[test]
fn inspect_json_on_the_real_scenario() {
    let Some(real) = common_womd::real_scenario("inspect_json_on_the_real_scenario") else {
        return;
    };
    let (ok, stdout, stderr) = opgp(&["inspect", "--json", real.to_str().expect("utf-8 path")]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
    assert_eq!(v["scenario_id"], "637f20cafde22ff8");
    assert_eq!(
        v["tracks"],
        serde_json::json!({"vehicle": 70, "pedestrian": 10, "cyclist": 3, "other": 0})
    );
    assert_eq!(v["map_features"]["lane"], 199);
    assert_eq!(v["lane_states"], 1092);
}

#[test]
fn inspect_corrupt_input_fails_with_one_line_naming_file_and_offset() {
    let Some(real) = common_womd::real_scenario("inspect_corrupt_input") else { return };
    let good = std::fs::read(&real).expect("read");
    let mut bad = good.clone();
    bad[5000] ^= 0x40;
    let dir = tempfile::tempdir().expect("tempdir");
    let flip = dir.path().join("flip.tfrecord");
    std::fs::write(&flip, [good.as_slice(), bad.as_slice()].concat()).expect("write");
    let (ok, stdout, stderr) = opgp(&["inspect", "--json", flip.to_str().expect("utf-8")]);
    assert!(!ok);
    assert_eq!(stdout.lines().count(), 1, "the good record is still reported");
    let err_lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(err_lines.len(), 1, "{stderr}");
    assert!(
        err_lines[0].contains("flip.tfrecord")
            && err_lines[0].contains("952963")
            && err_lines[0].contains("CRC")
    );

    let mixed = dir.path().join("mixed.tfrecord");
    std::fs::write(&mixed, [good.as_slice(), bad.as_slice(), good.as_slice()].concat())
        .expect("write");
    let (ok, stdout, stderr) =
        opgp(&["inspect", "--json", "--skip-corrupt", mixed.to_str().expect("utf-8")]);
    assert!(ok, "{stderr}");
    assert_eq!(stdout.lines().count(), 2);
    assert!(stderr.contains("1 corrupt records skipped"), "{stderr}");
}

#[test]
fn inspect_missing_file_is_a_clear_error() {
    let (ok, _, stderr) = opgp(&["inspect", "/nonexistent/shard-*.tfrecord"]);
    assert!(!ok);
    assert!(stderr.starts_with("error: /nonexistent/shard-*.tfrecord: no such file"), "{stderr}");
}

#[test]
fn info_reports_adapters_and_backend() {
    let (ok, stdout, stderr) = opgp(&["info"]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("adapters found:") && stdout.contains("--device auto: network: burn-"),
        "{stdout}"
    );
    // Built without the `gpu-fast` feature (the default): no fusion, no autotune.
    let want = if cfg!(feature = "gpu-fast") { "on" } else { "off" };
    assert!(stdout.contains(&format!("burn fusion + autotune: {want}")), "{stdout}");
}

/// The median of a bench report's `runs_s`, which must hold `n` timed runs.
fn median_run(v: &serde_json::Value, n: usize) -> f64 {
    let mut runs: Vec<f64> =
        v["runs_s"].as_array().expect("runs").iter().filter_map(|x| x.as_f64()).collect();
    assert_eq!(runs.len(), n);
    runs.sort_by(f64::total_cmp);
    runs[n / 2]
}

/// `v[key]` is `want`, to float-parsing precision (serde_json's default float parsing may be
/// one ulp off what was printed).
fn assert_close(v: &serde_json::Value, key: &str, want: f64) {
    let got = v[key].as_f64().expect("a number");
    assert!((got - want).abs() <= 1e-12 * want.abs(), "{key}: {got} vs {want}");
}

#[test]
fn bench_forward_reports_one_json_object() {
    let cfg = format!("{}/assets/configs/tiny.toml", env!("CARGO_MANIFEST_DIR"));
    let (ok, stdout, stderr) = opgp(&[
        "bench",
        "forward",
        "--config",
        &cfg,
        "--device",
        "cpu",
        "--batch",
        "2",
        "--warmup",
        "0",
        "--repeats",
        "3",
        "--json",
    ]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    assert_eq!(v["device"], "cpu");
    assert_eq!(v["batch"], 2);
    assert_eq!(v["grid"], 128);
    let median = median_run(&v, 3);
    assert_close(&v, "seconds_per_batch", median);
    assert_close(&v, "samples_per_s", 2.0 / median);
    let (ok, _, stderr) = opgp(&["bench", "forward", "--batch", "0", "--device", "cpu"]);
    assert!(!ok && stderr.contains("--batch must be at least 1"), "{stderr}");
}

/// `opgp bench train`: one JSON object whose rates are the median step's, the default CPU
/// backend (flex, one replica per core, at most one per sample) and ndarray when
/// `OPGP_CPU_BACKEND` asks for it; an unknown backend is refused in one line.
#[test]
fn bench_train_reports_steps_and_samples_per_second() {
    let cfg = format!("{}/assets/configs/tiny.toml", env!("CARGO_MANIFEST_DIR"));
    let args = [
        "bench",
        "train",
        "--config",
        &cfg,
        "--device",
        "cpu",
        "--batch",
        "2",
        "--warmup",
        "0",
        "--repeats",
        "3",
        "--json",
    ];
    let run = |backend: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_opgp"));
        c.args(args);
        match backend {
            Some(b) => c.env(opgp::compute::CPU_BACKEND_ENV, b),
            None => c.env_remove(opgp::compute::CPU_BACKEND_ENV),
        };
        let out = c.output().expect("run opgp");
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), stderr)
    };
    for (backend, name) in [(None, "flex"), (Some("ndarray"), "ndarray")] {
        let (ok, stdout, stderr) = run(backend);
        assert!(ok, "{stderr}");
        let v = last_json(&stdout);
        assert_eq!(v["backend"], name);
        assert_eq!(v["batch"], 2);
        let replicas = v["replicas"].as_u64().expect("replicas");
        let cores = std::thread::available_parallelism().map(|n| n.get() as u64).unwrap_or(1);
        let want = if name == "flex" { cores.min(2) } else { 1 };
        assert_eq!(replicas, want, "{name}");
        let median = median_run(&v, 3);
        assert_close(&v, "seconds_per_step", median);
        assert_close(&v, "steps_per_s", 1.0 / median);
        assert_close(&v, "samples_per_s", 2.0 / median);
    }
    let (ok, _, stderr) = run(Some("cuda"));
    assert!(!ok && stderr.contains("expected flex or ndarray"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
}

/// The device script parses and refuses unknown arguments (it runs for real only on a GPU
/// machine; `--dry-run` exercises it on the software adapter, see docs/DEVELOPMENT.md).
#[test]
fn gpu_bench_script_parses() {
    let script = format!("{}/scripts/gpu-bench.sh", env!("CARGO_MANIFEST_DIR"));
    let syntax = Command::new("bash").args(["-n", &script]).output().expect("bash");
    assert!(syntax.status.success(), "{}", String::from_utf8_lossy(&syntax.stderr));
    let bad = Command::new("bash").args([&script, "--bogus"]).output().expect("bash");
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("usage:"));
}

/// The bundled synthetic validation shard.
fn bundled_shard() -> String {
    format!("{}/assets/data/val/synth-00000-of-00001.tfrecord", env!("CARGO_MANIFEST_DIR"))
}

/// `eval --json` on a cache made by `preprocess`: the documented JSON contract, report files,
/// and `--render-worst` pictures drawn from the cached samples; the same numbers as on the
/// TFRecord it came from.
#[test]
fn eval_on_a_cache_prints_the_tables_and_draws_the_most_changed_scenes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    let (ok, _, err) =
        opgp(&["preprocess", "--input", &bundled_shard(), "--out", cache.to_str().expect("utf-8")]);
    assert!(ok, "preprocess: {err}");
    let out = dir.path().join("eval");
    let (ok, json, err) = opgp(&[
        "eval",
        "--data",
        cache.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
        "--json",
        "--render-worst",
        "2",
    ]);
    assert!(ok, "eval: {err}");
    let v = last_json(&json);
    for method in ["vanilla_il", "opgp"] {
        for key in [
            "collision_rate",
            "off_route_rate",
            "red_light_rate",
            "jerk",
            "acc",
            "lat_acc",
            "l2_1s",
            "l2_3s",
            "l2_5s",
        ] {
            assert!(v["planning"][method][key].is_number(), "planning.{method}.{key} in {json}");
        }
    }
    for class in ["vehicle", "pedestrian", "cyclist", "occluded"] {
        assert!(
            v["occupancy"][class]["auc"].is_number()
                && v["occupancy"][class]["soft_iou"].is_number(),
            "occupancy.{class}"
        );
    }
    assert_eq!(v["scenes"], 24);
    assert!(out.join("report.md").is_file() && out.join("report.json").is_file());
    let pictures: Vec<_> = std::fs::read_dir(&out)
        .expect("out dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("worst-"))
        .collect();
    assert_eq!(pictures.len(), 2, "two pictures; stderr: {err}");
    for p in &pictures {
        let bytes = std::fs::read(p.path()).expect("png");
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }
    let from_records = dir.path().join("eval-records");
    let (ok, json2, err) = opgp(&[
        "eval",
        "--data",
        &bundled_shard(),
        "--out",
        from_records.to_str().expect("utf-8"),
        "--json",
    ]);
    assert!(ok, "eval on records: {err}");
    let w = last_json(&json2);
    assert_eq!(v["planning"], w["planning"]);
    assert_eq!(v["occupancy"], w["occupancy"]);
    // The other plan rule: the same top-scoring modes, other chosen ones, the same occupancy.
    let expected = dir.path().join("eval-expected");
    let (ok, json3, err) = opgp(&[
        "eval",
        "--data",
        cache.to_str().expect("utf-8"),
        "--out",
        expected.to_str().expect("utf-8"),
        "--json",
        "--plan-selection",
        "min_expected_fde",
    ]);
    assert!(ok, "eval --plan-selection: {err}");
    let x = last_json(&json3);
    let (il_v, il_x) = (&v["planning"]["vanilla_il"], &x["planning"]["vanilla_il"]);
    assert_eq!(il_v["chosen_min_fde_rate"], il_v["top1_min_fde_rate"], "top_score by default");
    assert_eq!(il_x["top1_min_fde_rate"], il_v["top1_min_fde_rate"]);
    assert_ne!(il_x["l2_5s"], il_v["l2_5s"], "the rule changes some scene's plan");
    assert_eq!(x["occupancy"], v["occupancy"]);
    let (ok, _, err) = opgp(&["eval", "--plan-selection", "best", "--data", &bundled_shard()]);
    assert!(!ok && err.contains("best") && err.contains("min_expected_fde"), "{err}");
}

/// A checkpoint that is not there is one clear line, not a panic.
#[test]
fn eval_with_a_missing_checkpoint_is_a_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("no-such-run");
    let (ok, _, err) = opgp(&[
        "eval",
        "--checkpoint",
        missing.to_str().expect("utf-8"),
        "--data",
        &bundled_shard(),
        "--out",
        dir.path().join("o").to_str().expect("utf-8"),
    ]);
    assert!(!ok);
    let line = err
        .lines()
        .find(|l| l.starts_with("error"))
        .unwrap_or_else(|| panic!("an error line in {err}"));
    assert!(line.contains("no-such-run"), "{line}");
    assert!(!err.contains("panicked"), "{err}");
}

/// `preprocess --anchor-stride 10` writes a sample at steps 10, 20, 30 and 40 of every
/// 91-step scene of the bundled shard (24 scenes), and records the stride in the cache's
/// config, so a cache built without it is another config.
#[test]
fn preprocess_with_an_anchor_stride_writes_four_samples_per_scene() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    let c = cache.to_str().expect("utf-8");
    let (ok, _, err) =
        opgp(&["preprocess", "--input", &bundled_shard(), "--out", c, "--anchor-stride", "10"]);
    assert!(ok, "preprocess: {err}");
    assert!(err.contains("24 scenarios read, 96 samples in the cache"), "{err}");
    let cfg = opgp::cache::folder_config(&cache).expect("manifest").expect("a config");
    assert_eq!(cfg.anchor_stride, 10);
    let r = opgp::cache::CacheReader::open(&cache, &cfg).expect("open");
    let steps: Vec<u32> = (0..4).map(|i| r.get(i).expect("sample").anchor_step).collect();
    assert_eq!(steps, vec![10, 20, 30, 40]);
    // Into the same folder without the stride: refused, not mixed.
    let (ok, _, err) = opgp(&["preprocess", "--input", &bundled_shard(), "--out", c]);
    assert!(!ok && err.contains("feature config hash"), "{err}");
}

/// Two inputs with the same file name (two `opgp synth` runs both write
/// `synth-00000-of-00001.tfrecord`) would map to one shard, and the second would be skipped
/// as "already done": refused in one line naming both, before anything is written.
#[test]
fn preprocess_refuses_two_inputs_with_the_same_file_name() {
    let dir = tempfile::tempdir().expect("tempdir");
    let shard = PathBuf::from(bundled_shard());
    let name = shard.file_name().expect("a file name");
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for d in [&a, &b] {
        std::fs::create_dir_all(d).expect("mkdir");
        std::fs::copy(&shard, d.join(name)).expect("copy");
    }
    let cache = dir.path().join("cache");
    let (ok, _, err) = opgp(&[
        "preprocess",
        "--input",
        a.join(name).to_str().expect("utf-8"),
        b.join(name).to_str().expect("utf-8"),
        "--out",
        cache.to_str().expect("utf-8"),
    ]);
    assert!(!ok, "{err}");
    let line = err.lines().find(|l| l.contains("would both be cached as")).unwrap_or_else(|| {
        panic!("a clash line in {err}");
    });
    assert!(line.contains("/a/") && line.contains("/b/"), "{line}");
    assert!(!err.contains("panicked"), "{err}");
    let written = std::fs::read_dir(&cache).map(|d| d.count()).unwrap_or(0);
    assert_eq!(written, 0, "nothing written into {}", cache.display());
}

/// An input regenerated under the same name after its shard was built (a second `opgp synth`
/// into the same folder) is refused on the rerun in one line naming the shard, instead of the
/// old shard being kept as "already done"; the shard is left as it was.
#[test]
fn preprocess_refuses_an_input_regenerated_since_its_shard() {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("in.tfrecord");
    std::fs::copy(bundled_shard(), &input).expect("copy");
    let cache = dir.path().join("cache");
    let args = [
        "preprocess",
        "--input",
        input.to_str().expect("utf-8"),
        "--out",
        cache.to_str().expect("utf-8"),
    ];
    let (ok, _, err) = opgp(&args);
    assert!(ok, "{err}");
    let (ok, out, err) = opgp(&args);
    assert!(ok && format!("{out}{err}").contains("(1 already done)"), "{out}{err}");
    let shard = cache.join("in.tfrecord.opgc");
    let before = std::fs::read(&shard).expect("shard");
    // The same name, other contents: the first half of the records.
    let whole = std::fs::read(&input).expect("read");
    let mut reader =
        opgp::womd::tfrecord::RecordReader::open(&input, Default::default()).expect("open");
    let mut scenes = Vec::new();
    while let Some(r) = reader.next_scenario() {
        scenes.push(r.expect("record").1);
    }
    drop(reader);
    let mut w = opgp::womd::tfrecord::RecordWriter::new(std::fs::File::create(&input).expect("f"));
    for s in &scenes[..scenes.len() / 2] {
        w.write_scenario(s).expect("write");
    }
    w.finish().expect("finish");
    assert_ne!(std::fs::read(&input).expect("read"), whole);
    let (ok, _, err) = opgp(&args);
    assert!(!ok, "a changed input must be refused: {err}");
    let line = err.lines().find(|l| l.contains("was built from another")).unwrap_or_else(|| {
        panic!("a source-changed line in {err}");
    });
    assert!(line.contains("in.tfrecord.opgc") && line.contains("delete the shard"), "{line}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(std::fs::read(&shard).expect("shard"), before, "the shard is untouched");
}

/// `eval --compare` with a baseline that is not there, or a network in the wrong slot, is one
/// clear line naming it.
#[test]
fn eval_compare_with_a_missing_or_wrong_baseline_is_a_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("o");
    let out = out.to_str().expect("utf-8");
    let shard = bundled_shard();
    let missing = dir.path().join("no-such-dim");
    let small = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/models/small");
    for (flag, value, want) in [
        ("--dim-checkpoint", missing.to_str().expect("utf-8"), "no-such-dim"),
        ("--occupancy-only-checkpoint", small, "plan.head = \"modes\", this needs \"none\""),
    ] {
        let (ok, _, err) =
            opgp(&["eval", "--compare", flag, value, "--data", &shard, "--out", out]);
        assert!(!ok, "{flag} {value}");
        let line = err
            .lines()
            .find(|l| l.starts_with("error"))
            .unwrap_or_else(|| panic!("an error line in {err}"));
        assert!(line.contains(want), "{line}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// `eval --compare --json` with the bundled networks on the bundled shard: every row and key
/// the acceptance check reads, report files beside, and its OPGP rows equal to a plain
/// `opgp eval` of the same scenes (the bundled networks are in the right slots).
#[test]
fn eval_compare_runs_the_bundled_baselines_and_matches_plain_eval() {
    let dir = tempfile::tempdir().expect("tempdir");
    let shard = bundled_shard();
    let out = dir.path().join("c");
    let (ok, stdout, err) = opgp(&[
        "eval",
        "--compare",
        "--json",
        "--data",
        &shard,
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    crate::compare::assert_check_keys(&v);
    let c = &v["compare"];
    assert!(c["models"]["dim"].as_str().is_some_and(|m| m.ends_with("assets/models/dim")));
    assert!(out.join("compare.json").is_file() && out.join("compare.md").is_file());

    let plain = dir.path().join("p");
    let (ok, stdout, err) =
        opgp(&["eval", "--json", "--data", &shard, "--out", plain.to_str().expect("utf-8")]);
    assert!(ok, "{err}");
    let p: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    assert_eq!(c["scenes"], p["scenes"]);
    assert_eq!(c["planning"]["opgp"], p["planning"]["opgp"]);
    assert_eq!(c["planning"]["vanilla_il"], p["planning"]["vanilla_il"]);
    assert_eq!(c["occupancy"]["opgp"], p["occupancy"]);
}

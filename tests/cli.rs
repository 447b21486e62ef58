//! The `opgp` binary end to end: exit codes, JSON contracts, one-line errors.

mod common_womd;

use std::process::Command;

fn opgp(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_opgp")).args(args).output().expect("run opgp");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn inspect_json_on_the_real_scenario() {
    let Some(real) = common_womd::real_scenario("inspect_json_on_the_real_scenario") else { return };
    let (ok, stdout, stderr) = opgp(&["inspect", "--json", real.to_str().expect("utf-8 path")]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
    assert_eq!(v["scenario_id"], "637f20cafde22ff8");
    assert_eq!(v["tracks"], serde_json::json!({"vehicle": 70, "pedestrian": 10, "cyclist": 3, "other": 0}));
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
    assert!(err_lines[0].contains("flip.tfrecord") && err_lines[0].contains("952963") && err_lines[0].contains("CRC"));

    let mixed = dir.path().join("mixed.tfrecord");
    std::fs::write(&mixed, [good.as_slice(), bad.as_slice(), good.as_slice()].concat()).expect("write");
    let (ok, stdout, stderr) = opgp(&["inspect", "--json", "--skip-corrupt", mixed.to_str().expect("utf-8")]);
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
    assert!(stdout.contains("adapters found:") && stdout.contains("--device auto: network: burn-"), "{stdout}");
}

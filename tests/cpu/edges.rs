//! The edges a new user meets (README "Bad input and interruptions"): an input with no scenes,
//! a folder as input, the bundled model from another folder, two writers of one output, write
//! failures at chosen byte counts (`prlimit --fsize`: every write past N bytes of a file fails
//! with EFBIG, as a full disk fails with ENOSPC), and SIGINT / SIGTERM mid-run. Each runs the
//! release binary and checks exit status, the one error line, the files left behind, and that
//! a rerun resumes to the numbers of an uninterrupted run.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use super::cli::{last_json, opgp};

fn bundled_shard() -> String {
    format!("{}/assets/data/val/synth-00000-of-00001.tfrecord", env!("CARGO_MANIFEST_DIR"))
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8")
}

/// Every file under `dir`, recursively, relative to it.
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.map(|e| e.expect("entry")) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).expect("under dir").to_path_buf());
            }
        }
    }
    out.sort();
    out
}

fn temporaries(dir: &Path) -> Vec<PathBuf> {
    files(dir).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect()
}

/// The lines of stderr that are not progress or notes: the error line(s).
fn error_lines(err: &str) -> Vec<&str> {
    err.lines().filter(|l| l.starts_with("error:")).collect()
}

/// `opgp eval --json` of the bundled shard into `out`; the report.
fn eval_json(out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["eval", "--json", "--data", &bundled_shard_static(), "--out", s(out)];
    args.extend_from_slice(extra);
    let (ok, json, err) = opgp(&args);
    assert!(ok, "eval {extra:?}: {err}");
    last_json(&json)
}

fn bundled_shard_static() -> &'static str {
    static SHARD: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    SHARD.get_or_init(bundled_shard)
}

/// No scenes is an error naming the input and `--allow-empty`, with no report written; with
/// `--allow-empty` the report has `null` (JSON) and `–` (Markdown) for every rate and mean,
/// never 0. The same for a merge of parts with no scenes.
#[test]
fn no_scenes_is_an_error_and_allow_empty_reports_nulls() {
    let dir = tempfile::tempdir().expect("tempdir");
    let empty = dir.path().join("empty.tfrecord");
    std::fs::write(&empty, b"").expect("write");
    let out = dir.path().join("e0");
    let (ok, _, err) = opgp(&["eval", "--data", s(&empty), "--out", s(&out)]);
    assert!(!ok, "an empty input exited 0: {err}");
    let lines = error_lines(&err);
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].contains("no scenes in") && lines[0].contains("--allow-empty"), "{err}");
    assert!(lines[0].contains("empty.tfrecord"), "names the input: {err}");
    assert!(!out.join("report.json").exists(), "no report of zero scenes without the flag");

    let (ok, json, err) =
        opgp(&["eval", "--data", s(&empty), "--out", s(&out), "--json", "--allow-empty"]);
    assert!(ok, "--allow-empty: {err}");
    let v = last_json(&json);
    assert_eq!(v["scenes"], 0);
    for method in ["vanilla_il", "opgp"] {
        for key in ["collision_rate", "collision_rate_box", "off_route_rate", "jerk", "l2_5s"] {
            assert!(v["planning"][method][key].is_null(), "planning.{method}.{key}: {json}");
        }
        assert!(v["planning"][method]["ci95"].as_object().is_some_and(|m| m.is_empty()));
    }
    assert!(v["planning"]["log"]["jerk"].is_null());
    for class in ["vehicle", "pedestrian", "cyclist", "occluded"] {
        assert!(v["occupancy"][class]["auc"].is_null(), "occupancy.{class}.auc: {json}");
        assert!(v["occupancy"][class]["soft_iou"].is_null());
    }
    assert!(v["refine"]["mean_iterations"].is_null());
    let md = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    let opgp_row = md.lines().find(|l| l.starts_with("| OPGP (this run)")).expect("OPGP row");
    assert!(opgp_row.contains('–') && !opgp_row.contains("0.000"), "{opgp_row}");

    // merge: the part of the empty run holds no scenes.
    let (ok, _, err) = opgp(&["merge", s(&out)]);
    assert!(!ok && error_lines(&err).len() == 1 && err.contains("--allow-empty"), "{err}");
    let (ok, json, err) = opgp(&["merge", s(&out), "--json", "--allow-empty"]);
    assert!(ok, "{err}");
    assert!(last_json(&json)["planning"]["opgp"]["collision_rate"].is_null());
}

/// A folder given as data means its `*.tfrecord*` files (sorted): the bundled shard copied into
/// a folder beside a README gives the numbers of the file itself; a folder without TFRecord
/// files is a clear error, for `eval` and `preprocess` alike.
#[test]
fn a_folder_as_data_means_its_tfrecord_files() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).expect("mkdir");
    std::fs::copy(bundled_shard(), data.join("val.tfrecord-00000-of-00001")).expect("copy");
    std::fs::write(data.join("README.txt"), "not a record").expect("write");
    let (ok, json, err) =
        opgp(&["eval", "--json", "--data", s(&data), "--out", s(&dir.path().join("o1"))]);
    assert!(ok, "{err}");
    let from_folder = last_json(&json);
    let from_file = eval_json(&dir.path().join("o2"), &[]);
    assert_eq!(from_folder["scenes"], 24);
    assert_eq!(from_folder["planning"], from_file["planning"]);

    let none = dir.path().join("none");
    std::fs::create_dir_all(&none).expect("mkdir");
    std::fs::write(none.join("notes.txt"), "x").expect("write");
    for args in [
        vec!["eval", "--data", s(&none), "--out", s(&dir.path().join("o3"))],
        vec!["preprocess", "--input", s(&none), "--out", s(&dir.path().join("c"))],
    ] {
        let (ok, _, err) = opgp(&args);
        assert!(!ok, "{args:?} exited 0");
        let lines = error_lines(&err);
        assert!(lines.len() == 1 && lines[0].contains("no TFRecord files"), "{args:?}: {err}");
        assert!(lines[0].contains(s(&none)), "names the folder: {err}");
    }
    // preprocess of the folder: the cache of its one file.
    let cache = dir.path().join("cache");
    let (ok, _, err) = opgp(&["preprocess", "--input", s(&data), "--out", s(&cache)]);
    assert!(ok, "{err}");
    assert!(cache.join("val.tfrecord-00000-of-00001.opgc").is_file(), "{:?}", files(&cache));
}

/// From another folder `opgp eval` still finds the bundled model (resolved from the crate's
/// folder at build time) and gives the numbers it gives in the repository; constant velocity
/// only with `--baseline cv`.
#[test]
fn eval_from_another_folder_uses_the_bundled_model() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_opgp"))
        .current_dir(dir.path())
        .args(["eval", "--json", "--data", &bundled_shard(), "--out", "o"])
        .output()
        .expect("run opgp");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.to_lowercase().contains("constant-velocity"), "fell back: {err}");
    let elsewhere = last_json(&String::from_utf8_lossy(&out.stdout));
    let here = eval_json(&dir.path().join("here"), &[]);
    for v in [&elsewhere, &here] {
        let name = v["stage1"].as_str().expect("stage1");
        assert!(name.ends_with("assets/models/small"), "the bundled network: {name}");
    }
    assert_eq!(elsewhere["planning"]["opgp"], here["planning"]["opgp"]);
    let cv = eval_json(&dir.path().join("cv"), &["--baseline", "cv"]);
    assert_ne!(cv["stage1"], here["stage1"], "--baseline cv is another stage 1");
}

/// One writer per output: while a process holds the lock of `eval --out DIR` (shard 0/1),
/// a second eval into DIR is refused in one line naming DIR and the holder's pid, and writes
/// nothing; another shard of DIR, and a reader of a cache being written, are not blocked; once
/// the holder is gone the same command runs.
#[test]
fn a_second_writer_is_refused_naming_the_folder_and_the_holders_pid() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("runs").join("x");
    let held = opgp::out_lock::lock(&out, "eval-part-00000-of-00001").expect("lock");
    let pid = std::process::id().to_string();
    let (ok, _, err) = opgp(&["eval", "--data", &bundled_shard(), "--out", s(&out)]);
    assert!(!ok, "a second writer ran: {err}");
    let lines = error_lines(&err);
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].contains(s(&out)) && lines[0].contains(&pid), "{err}");
    assert!(lines[0].contains("in use"), "{err}");
    assert!(!out.join("part-00000-of-00001.json").exists(), "the refused writer wrote");
    // Another shard of the same folder is another writer.
    let (ok, _, err) =
        opgp(&["eval", "--data", &bundled_shard(), "--out", s(&out), "--shard", "1/2"]);
    assert!(ok, "shard 1/2 beside a held 0/1: {err}");
    drop(held);
    let (ok, _, err) = opgp(&["eval", "--data", &bundled_shard(), "--out", s(&out)]);
    assert!(ok, "after the holder let go: {err}");

    // A cache is read while its writer's lock is held; preprocess, train and merge lock too.
    let cache = dir.path().join("cache");
    let (ok, _, err) = opgp(&["preprocess", "--input", &bundled_shard(), "--out", s(&cache)]);
    assert!(ok, "{err}");
    let writer = opgp::out_lock::lock(&cache, "preprocess-0-of-1").expect("lock");
    let (ok, _, err) =
        opgp(&["eval", "--data", s(&cache), "--out", s(&dir.path().join("from-cache"))]);
    assert!(ok, "a reader was blocked: {err}");
    let (ok, _, err) = opgp(&["preprocess", "--input", &bundled_shard(), "--out", s(&cache)]);
    assert!(!ok && err.contains(&pid) && err.contains(s(&cache)), "{err}");
    drop(writer);
    let run = dir.path().join("run");
    let _trainer = opgp::out_lock::lock(&run, "train").expect("lock");
    let config = format!("{}/assets/configs/small.toml", env!("CARGO_MANIFEST_DIR"));
    let (ok, _, err) =
        opgp(&["train", "--config", &config, "--cache", s(&cache), "--out", s(&run)]);
    assert!(!ok && err.contains(&pid) && err.contains("in use"), "{err}");
    let merged = dir.path().join("merged");
    let _merger = opgp::out_lock::lock(&merged, "merge").expect("lock");
    let (ok, _, err) = opgp(&["merge", s(&out), "--out", s(&merged.join("m.json"))]);
    assert!(!ok && err.contains(&pid), "{err}");
}

/// `opgp ARGS` with every file write past `bytes` bytes failing (EFBIG: `prlimit --fsize`,
/// with SIGXFSZ ignored so the write returns the error instead of killing the process).
fn opgp_limited(bytes: u64, args: &[&str]) -> (bool, String) {
    let out = Command::new("sh")
        .arg("-c")
        .arg(format!("trap '' XFSZ; exec prlimit --fsize={bytes} \"$@\""))
        .arg("sh")
        .arg(env!("CARGO_BIN_EXE_opgp"))
        .args(args)
        .output()
        .expect("run prlimit");
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn have_prlimit() -> bool {
    Command::new("prlimit").arg("--version").output().is_ok_and(|o| o.status.success())
}

/// A failed write at chosen byte counts: exit non-zero, one error line with the OS error
/// once, no temp file left, nothing finished overwritten; the rerun resumes (the cache keeps
/// its finished shards, eval its partial result) to the numbers of a clean run.
#[test]
fn write_failures_leave_no_temp_files_and_resume() {
    if !have_prlimit() {
        eprintln!("skipped: no prlimit (util-linux)");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let inputs = dir.path().join("in");
    std::fs::create_dir_all(&inputs).expect("mkdir");
    // b is a's records twice (TFRecord files concatenate): its shard is the larger one, so a
    // limit between the two sizes finishes a and fails b.
    let records = std::fs::read(bundled_shard()).expect("read");
    std::fs::write(inputs.join("a.tfrecord"), &records).expect("write");
    std::fs::write(inputs.join("b.tfrecord"), [records.as_slice(), &records].concat())
        .expect("write");
    let clean = dir.path().join("clean");
    let (ok, _, err) = opgp(&["preprocess", "--input", s(&inputs), "--out", s(&clean)]);
    assert!(ok, "{err}");
    let shard_len = std::fs::metadata(clean.join("a.tfrecord.opgc")).expect("shard").len();
    for limit in [1_000, shard_len / 2, shard_len + 4_096] {
        let cache = dir.path().join(format!("cache-{limit}"));
        let (ok, err) =
            opgp_limited(limit, &["preprocess", "--input", s(&inputs), "--out", s(&cache)]);
        assert!(!ok, "limit {limit}: exited 0");
        let lines = error_lines(&err);
        assert_eq!(lines.len(), 1, "limit {limit}: {err}");
        assert_eq!(lines[0].matches("File too large").count(), 1, "OS error once: {err}");
        assert!(temporaries(&cache).is_empty(), "limit {limit}: {:?}", temporaries(&cache));
        let finished = cache.join("a.tfrecord.opgc").exists();
        assert_eq!(finished, limit > shard_len, "limit {limit}: only a shard that fits is kept");
        let (ok, _, err) = opgp(&["preprocess", "--input", s(&inputs), "--out", s(&cache)]);
        assert!(ok, "rerun after limit {limit}: {err}");
        let resumed = if finished { "(1 already done)" } else { "(0 already done)" };
        assert!(err.contains(resumed), "limit {limit}: {err}");
        for shard in ["a.tfrecord.opgc", "b.tfrecord.opgc"] {
            let (x, y) = (std::fs::read(cache.join(shard)), std::fs::read(clean.join(shard)));
            assert!(x.expect("shard") == y.expect("shard"), "limit {limit}: {shard} differs");
        }
    }
    // eval: the partial result (about 24 KB) fails at once or after some batches.
    let reference = eval_json(&dir.path().join("e-clean"), &[]);
    let part_len =
        std::fs::metadata(dir.path().join("e-clean/part-00000-of-00001.json")).expect("part").len();
    for limit in [500, part_len - 2_000] {
        let out = dir.path().join(format!("e-{limit}"));
        let args = ["eval", "--data", bundled_shard_static(), "--out", s(&out), "--batch", "2"];
        let (ok, err) = opgp_limited(limit, &args);
        assert!(!ok, "eval limit {limit}: exited 0");
        let lines = error_lines(&err);
        assert_eq!(lines.len(), 1, "limit {limit}: {err}");
        assert_eq!(lines[0].matches("File too large").count(), 1, "OS error once: {err}");
        assert!(temporaries(&out).is_empty(), "limit {limit}: {:?}", temporaries(&out));
        let resumed = eval_json(&out, &["--batch", "2"]);
        assert_eq!(resumed["planning"], reference["planning"], "limit {limit}");
        assert_eq!(resumed["occupancy"], reference["occupancy"], "limit {limit}");
    }
}

/// Starts `args`, waits until `ready` holds (or it exits), sends `signal` (`INT`, `TERM`);
/// its exit code and stderr.
fn signalled(args: &[&str], signal: &str, ready: impl Fn() -> bool) -> (Option<i32>, String) {
    let child = Command::new(env!("CARGO_BIN_EXE_opgp"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start opgp");
    let t = Instant::now();
    while !ready() && t.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let status = Command::new("kill")
        .args([&format!("-{signal}"), &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(status.success(), "kill -{signal}");
    let out = child.wait_with_output().expect("wait");
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Ctrl-C during eval (with its closed loop): the batch in progress is finished and saved, one
/// line says so, exit 130; the rerun resumes after the saved items to exactly the numbers of an
/// uninterrupted run. SIGTERM during preprocess: exit 143, no temp file, the finished shards
/// kept, the rerun gives the clean cache's bytes.
#[test]
fn sigint_and_sigterm_save_the_batch_and_the_rerun_resumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let reference = eval_json(&dir.path().join("clean"), &["--closed-loop", "--batch", "2"]);
    let out = dir.path().join("x");
    let part = out.join("part-00000-of-00001.json");
    let args = [
        "eval",
        "--data",
        bundled_shard_static(),
        "--out",
        s(&out),
        "--closed-loop",
        "--batch",
        "2",
    ];
    let (code, err) = signalled(&args, "INT", || part.exists());
    assert_eq!(code, Some(130), "{err}");
    let note: Vec<&str> = err.lines().filter(|l| l.contains("interrupted by SIGINT")).collect();
    assert_eq!(note.len(), 1, "{err}");
    assert!(note[0].contains("resume"), "{err}");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&part).expect("part")).expect("json");
    let done = saved["items_done"].as_u64().expect("items_done");
    assert!(!saved["complete"].as_bool().expect("complete") && done > 0 && done < 24, "{done}");
    assert!(temporaries(&out).is_empty());
    let (ok, json, err) = opgp(&args.iter().copied().chain(["--json"]).collect::<Vec<_>>());
    assert!(ok, "{err}");
    assert!(err.contains(&format!("({done} resumed items)")), "{err}");
    let resumed = last_json(&json);
    for key in ["planning", "occupancy", "closed_loop", "scenes"] {
        assert_eq!(resumed[key], reference[key], "{key} after the resume");
    }

    let inputs = dir.path().join("in");
    std::fs::create_dir_all(&inputs).expect("mkdir");
    for i in 0..8 {
        std::fs::copy(bundled_shard(), inputs.join(format!("s{i}.tfrecord"))).expect("copy");
    }
    let clean = dir.path().join("clean-cache");
    let (ok, _, err) = opgp(&["preprocess", "--input", s(&inputs), "--out", s(&clean)]);
    assert!(ok, "{err}");
    let cache = dir.path().join("cache");
    let first = cache.join("s0.tfrecord.opgc");
    let (code, err) = signalled(
        &["preprocess", "--input", s(&inputs), "--out", s(&cache), "--jobs", "1"],
        "TERM",
        || first.exists(),
    );
    assert_eq!(code, Some(143), "{err}");
    assert_eq!(err.lines().filter(|l| l.contains("interrupted by SIGTERM")).count(), 1, "{err}");
    assert!(temporaries(&cache).is_empty(), "{:?}", temporaries(&cache));
    let kept = files(&cache).iter().filter(|p| p.to_string_lossy().ends_with(".opgc")).count();
    assert!((1..8).contains(&kept), "{kept} finished shards kept");
    let (ok, _, err) = opgp(&["preprocess", "--input", s(&inputs), "--out", s(&cache)]);
    assert!(ok, "{err}");
    assert!(err.contains(&format!("({kept} already done)")), "{err}");
    for i in 0..8 {
        let name = format!("s{i}.tfrecord.opgc");
        let same = std::fs::read(cache.join(&name)).ok() == std::fs::read(clean.join(&name)).ok();
        assert!(same, "{name} differs from the clean build");
    }
}

/// `timings.vm_hwm_kib` of eval's JSON report: the process's peak resident memory, a
/// plausible number of KiB (more than the binary's 10 MB, less than 16 GB).
#[test]
fn eval_reports_its_peak_memory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let v = eval_json(&dir.path().join("o"), &["--baseline", "cv"]);
    let kib = v["timings"]["vm_hwm_kib"].as_u64().expect("timings.vm_hwm_kib");
    assert!((10_000..16_000_000).contains(&kib), "{kib} KiB");
}

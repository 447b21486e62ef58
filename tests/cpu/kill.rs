//! `kill -9` at random points: `opgp preprocess`, `opgp eval` and `opgp train` (the binary)
//! are killed several times mid-run and rerun; after every kill each file under its final name
//! is complete (it opens, parses, decodes), and the run finished at the end gives exactly the
//! bytes of an uninterrupted run (train: bit-identical weights and loss curve; only the
//! wall-clock fields of its metrics differ, and the checkpoint files' bytes, which hold burn's
//! parameter ids, drawn at random per process). No temporary file is left behind.
//!
//! Kill times are drawn uniformly over the uninterrupted run's duration from a seeded
//! generator (`OPGP_KILL_SEED` changes the seed); the process is killed with SIGKILL
//! (`Child::kill`), so no destructor or signal handler runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::rng as common_rng;

use opgp::cache::{CacheReader, FailuresFile, shard_files};
use opgp::eval::Partial;
use opgp::features::FeatureConfig;
use rand::{Rng, SeedableRng};

/// Kills per command.
const KILLS: usize = 4;

fn opgp() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_opgp"));
    c.stdout(Stdio::null()).stderr(Stdio::null());
    c
}

fn rng(salt: u64) -> rand_chacha::ChaCha8Rng {
    let seed = std::env::var("OPGP_KILL_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(9);
    rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ salt)
}

/// Runs `cmd` to the end; its duration.
fn full_run(cmd: &mut Command) -> Duration {
    let t = Instant::now();
    let status = cmd.status().expect("start opgp");
    assert!(status.success(), "uninterrupted run failed: {cmd:?}");
    t.elapsed()
}

/// Starts `cmd`, kills it with SIGKILL after `after` unless it finished first; true when it
/// was killed.
fn killed_run(cmd: &mut Command, after: Duration) -> bool {
    let mut child = cmd.spawn().expect("start opgp");
    let t = Instant::now();
    while t.elapsed() < after {
        if let Some(status) = child.try_wait().expect("poll") {
            assert!(status.success(), "run failed before the kill: {cmd:?}");
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().expect("SIGKILL");
    child.wait().expect("reap");
    true
}

/// Every file under `dir` (recursively), path relative to `dir` → bytes.
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read dir").map(|e| e.expect("entry")) {
            let p = e.path();
            if opgp::out_lock::is_lock_file(&p) {
                continue; // holds the writer's pid: not an output
            }
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).expect("under dir").to_path_buf();
                out.insert(rel, std::fs::read(&p).expect("read"));
            }
        }
    }
    out
}

fn temporaries(dir: &Path) -> Vec<PathBuf> {
    files(dir)
        .into_keys()
        .filter(|p| {
            p.components().any(|c| {
                let c = c.as_os_str().to_string_lossy();
                c.ends_with(".tmp") || c.ends_with(".old") || c.ends_with(".partial")
            })
        })
        .collect()
}

fn kill_points(rng: &mut impl Rng, full: Duration) -> Vec<Duration> {
    (0..KILLS).map(|_| full.mul_f64(rng.random_range(0.0..1.0))).collect()
}

fn synth(dir: &Path, scenes: &str, shards: &str) -> Vec<String> {
    let status = opgp()
        .args(["synth", "--out"])
        .arg(dir)
        .args(["--scenarios", scenes, "--seed", "4242", "--shards", shards])
        .status()
        .expect("synth");
    assert!(status.success());
    let mut v: Vec<String> =
        files(dir).into_keys().map(|p| dir.join(p).to_string_lossy().into_owned()).collect();
    v.sort();
    v
}

/// A cache folder's files are whole: every shard opens and every record decodes and fits the
/// config; every failures file and the manifest parse.
fn cache_is_whole(dir: &Path) {
    if !dir.exists() {
        return;
    }
    let cfg = FeatureConfig::opgp();
    for shard in shard_files(dir).expect("list shards") {
        let r = CacheReader::open(&shard, &cfg).expect("a shard under its final name opens");
        for i in 0..r.len() {
            r.get(i).expect("and every record decodes");
        }
    }
    for p in files(dir).into_keys() {
        let full = dir.join(&p);
        let name = p.to_string_lossy();
        if name.ends_with(".failures.json") {
            FailuresFile::read(&full).expect("failures file parses");
        } else if name == "features.json" {
            let text = std::fs::read_to_string(&full).expect("read");
            serde_json::from_str::<serde_json::Value>(&text).expect("manifest parses");
        }
    }
}

#[test]
fn preprocess_killed_and_rerun_gives_the_uninterrupted_bytes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let inputs = synth(&dir.path().join("in"), "60", "5");
    let run = |out: &Path| {
        let mut c = opgp();
        c.arg("preprocess").arg("--input").args(&inputs).arg("--out").arg(out);
        c.args(["--jobs", "1"]);
        c
    };
    let (full, cut) = (dir.path().join("full"), dir.path().join("cut"));
    let t = full_run(&mut run(&full));
    let mut kills = 0;
    for after in kill_points(&mut rng(1), t) {
        kills += usize::from(killed_run(&mut run(&cut), after));
        cache_is_whole(&cut);
    }
    full_run(&mut run(&cut));
    assert!(kills > 0, "no run was killed");
    assert_eq!(files(&cut), files(&full), "resumed cache differs from the uninterrupted one");
    assert_eq!(temporaries(&cut), Vec::<PathBuf>::new());
}

#[test]
fn eval_killed_and_rerun_gives_the_uninterrupted_report() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets/data/val/synth-00000-of-00001.tfrecord");
    let model = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(opgp::eval::BUNDLED_MODEL);
    let run = |out: &Path| {
        let mut c = opgp();
        c.arg("eval").arg("--checkpoint").arg(&model).arg("--data").arg(&data);
        c.arg("--out").arg(out).args(["--batch", "2", "--device", "cpu", "--jobs", "1"]);
        c
    };
    let (full, cut) = (dir.path().join("full"), dir.path().join("cut"));
    let t = full_run(&mut run(&full));
    let mut kills = 0;
    for after in kill_points(&mut rng(2), t) {
        kills += usize::from(killed_run(&mut run(&cut), after));
        // Whatever is there under a final name is whole.
        if cut.exists() {
            for p in files(&cut).into_keys() {
                let full = cut.join(&p);
                match full.extension().and_then(|e| e.to_str()) {
                    Some("json") if p.starts_with("part-") => {
                        Partial::read(&full).expect("partial result parses");
                    }
                    Some("json") => {
                        let text = std::fs::read_to_string(&full).expect("read");
                        serde_json::from_str::<serde_json::Value>(&text).expect("report parses");
                    }
                    _ => {}
                }
            }
        }
    }
    full_run(&mut run(&cut));
    assert!(kills > 0, "no run was killed");
    // Byte for byte but for `timings`, which measures the process (peak memory).
    let report = |d: &Path| {
        let text = std::fs::read_to_string(d.join("report.json")).expect("report.json");
        let mut v: serde_json::Value = serde_json::from_str(&text).expect("report parses");
        let t = v.as_object_mut().and_then(|o| o.remove("timings"));
        assert!(t.is_some_and(|t| t["vm_hwm_kib"].is_u64()), "timings.vm_hwm_kib in {text}");
        serde_json::to_vec(&v).expect("json")
    };
    assert_eq!(report(&cut), report(&full), "resumed report differs from the uninterrupted one");
    let md = |d: &Path| std::fs::read(d.join("report.md")).expect("report.md");
    assert_eq!(md(&cut), md(&full));
    assert_eq!(temporaries(&cut), Vec::<PathBuf>::new());
}

/// Every weight of `model`, in visiting order.
fn flat_weights(model: &opgp::model::Opgp) -> Vec<f32> {
    use burn::module::{Module, ModuleVisitor, Param};
    struct Flat(Vec<f32>);
    impl ModuleVisitor for Flat {
        fn visit_float<const D: usize>(&mut self, param: &Param<burn::tensor::Tensor<D>>) {
            self.0.extend(param.val().into_data().try_to_vec::<f32>().expect("f32 weights"));
        }
    }
    let mut v = Flat(Vec::new());
    model.visit(&mut v);
    v.0
}

/// The loss curve without its wall-clock fields.
fn curve(run: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics.jsonl");
    text.lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).expect("one JSON row");
            if let Some(o) = v.as_object_mut() {
                o.remove("seconds");
                o.remove("train_samples_per_s");
            }
            v
        })
        .collect()
}

/// A sample cache of 10 synthetic scenes (seed 1) in `dir/cache`, made by the binary, for the
/// training tests.
fn training_cache(dir: &Path) -> PathBuf {
    let inputs = synth(&dir.join("in"), "10", "1");
    let cache = dir.join("cache");
    let status = opgp()
        .arg("preprocess")
        .arg("--input")
        .args(&inputs)
        .arg("--out")
        .arg(&cache)
        .status()
        .expect("preprocess");
    assert!(status.success());
    cache
}

#[test]
fn train_killed_and_resumed_gives_the_uninterrupted_weights() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = training_cache(dir.path());
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/configs/tiny.toml");
    let run = |out: &Path, resume: bool| {
        let mut c = opgp();
        c.arg("train").arg("--config").arg(&config).arg("--cache").arg(&cache);
        c.arg("--out").arg(out).args(["--epochs", "3", "--device", "cpu"]);
        if resume {
            c.arg("--resume");
        }
        c
    };
    let (full, cut) = (dir.path().join("full"), dir.path().join("cut"));
    let t = full_run(&mut run(&full, false));
    let mut kills = 0;
    for after in kill_points(&mut rng(3), t) {
        kills += usize::from(killed_run(&mut run(&cut, true), after));
        // A checkpoint under its final name loads; the logs parse.
        if cut.join("checkpoint").join("state.json").exists() {
            let _rng = common_rng::rng_lock();
            opgp::train::load_run(&cut, &burn::tensor::Device::ndarray())
                .expect("the checkpoint under its final name loads");
        }
        if cut.join("metrics.jsonl").exists() {
            curve(&cut);
        }
    }
    full_run(&mut run(&cut, true));
    assert!(kills > 0, "no run was killed");
    assert_eq!(curve(&cut), curve(&full), "resumed loss curve differs");
    let _rng = common_rng::rng_lock();
    let weights = |run: &Path| {
        let (model, _) = opgp::train::load_run(run, &burn::tensor::Device::ndarray())
            .expect("final checkpoint loads");
        flat_weights(&model)
    };
    let (a, b) = (weights(&cut), weights(&full));
    assert!(a.len() > 1000, "{} weights", a.len());
    assert!(
        a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()) && a.len() == b.len(),
        "resumed weights differ from the uninterrupted ones"
    );
    assert_eq!(temporaries(&cut), Vec::<PathBuf>::new());
}

/// Ctrl-C during `opgp train` (after its first epoch's checkpoint): exit 130 and one line; the
/// checkpoint of the last finished epoch is what is on disk (saved atomically at the epoch's
/// end), and `--resume` redoes the interrupted epoch to the uninterrupted run's loss curve and
/// bit-identical weights.
#[test]
fn train_interrupted_by_sigint_resumes_to_the_uninterrupted_weights() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = training_cache(dir.path());
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/configs/tiny.toml");
    let run = |out: &Path| {
        let mut c = opgp();
        c.arg("train").arg("--config").arg(&config).arg("--cache").arg(&cache);
        c.arg("--out").arg(out).args(["--epochs", "4", "--device", "cpu", "--resume"]);
        c
    };
    let (full, cut) = (dir.path().join("full"), dir.path().join("cut"));
    full_run(&mut run(&full));
    let child = run(&cut).stderr(Stdio::piped()).spawn().expect("start opgp");
    let state = cut.join("checkpoint").join("state.json");
    let t = Instant::now();
    while !state.exists() && t.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let sent = Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    assert!(sent.expect("kill").success());
    let out = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert_eq!(err.lines().filter(|l| l.contains("interrupted by SIGINT")).count(), 1, "{err}");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).expect("state")).expect("json");
    let epochs = saved["epochs_done"].as_u64().expect("epochs_done");
    assert!((1..4).contains(&epochs), "{epochs} epochs saved");
    full_run(&mut run(&cut));
    assert_eq!(curve(&cut), curve(&full), "resumed loss curve differs");
    let _rng = common_rng::rng_lock();
    let weights = |run: &Path| {
        let (model, _) = opgp::train::load_run(run, &burn::tensor::Device::ndarray())
            .expect("final checkpoint loads");
        flat_weights(&model)
    };
    let (a, b) = (weights(&cut), weights(&full));
    assert!(a.len() > 1000 && a.len() == b.len(), "{} weights", a.len());
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "weights differ");
    assert_eq!(temporaries(&cut), Vec::<PathBuf>::new());
}

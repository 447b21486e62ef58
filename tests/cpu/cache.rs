//! Sample cache: exact round trip, random access, refusal of another config, atomic writes,
//! corruption detection, and the size per sample.

use crate::common::scenes as support;

use opgp::cache::{CacheError, CacheReader, ShardWriter, decode_sample, encode_sample};
use opgp::features::{FeatureConfig, Sample, build_sample};
use support::*;

fn samples() -> Vec<Sample> {
    let cfg = FeatureConfig::opgp();
    let mk = |id: i32, x: f64, y: f64, t: i32| {
        track(
            id,
            t,
            (0..91).map(|s| state(x + 0.3 * s as f64, y, 0.0, 4.0, 2.0, 3.0, 0.0)).collect(),
        )
    };
    let mut out: Vec<Sample> = (0..3)
        .map(|i| {
            let mut sc = straight_scene(
                5.0 + i as f64,
                vec![mk(1, 12.0, 3.5, 1), mk(2, -6.0, -3.0, 2), mk(3, 20.0, 6.0, 3)],
            );
            sc.scenario_id = Some(format!("hand_made_{i}"));
            build_sample(&sc, &cfg, 10).expect("sample")
        })
        .collect();
    if let Some(real) = real_scenario() {
        out.push(build_sample(&real, &cfg, 10).expect("real sample"));
    }
    out
}

#[test]
fn codec_round_trip_is_exact() {
    for s in samples() {
        let bytes = encode_sample(&s);
        let back = decode_sample(&bytes).expect("decode");
        assert_eq!(back, s, "sample {} changed through the codec", s.scenario_id);
        // Truncated records are errors, never panics.
        assert!(decode_sample(&bytes[..bytes.len() - 3]).is_err());
        assert!(decode_sample(&bytes[..bytes.len() / 2]).is_err());
    }
}

#[test]
fn shard_write_read_random_access() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = FeatureConfig::opgp();
    let all = samples();
    let (a, b) = all.split_at(2);
    for (name, part) in [("a.opgc", a), ("b.opgc", b)] {
        let mut w = ShardWriter::create(&dir.path().join(name), &cfg).expect("create");
        for s in part {
            w.push(s).expect("push");
        }
        // Until finished only the temp file exists.
        assert!(!dir.path().join(name).exists());
        w.finish().expect("finish");
        assert!(dir.path().join(name).exists() && !dir.path().join(format!("{name}.tmp")).exists());
    }
    let r = CacheReader::open(dir.path(), &cfg).expect("open");
    assert_eq!(r.len(), all.len());
    for i in (0..all.len()).rev() {
        assert_eq!(r.get(i).expect("get"), all[i]);
        // The id alone, read from the head of the record.
        assert_eq!(r.scenario_id(i).expect("id"), all[i].scenario_id);
    }
    assert!(matches!(r.scenario_id(all.len()), Err(CacheError::OutOfRange { .. })));
    assert!(matches!(r.get(all.len()), Err(CacheError::OutOfRange { .. })));
}

#[test]
fn other_config_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = FeatureConfig::opgp();
    let mut w = ShardWriter::create(&dir.path().join("x.opgc"), &cfg).expect("create");
    w.push(&samples()[0]).expect("push");
    w.finish().expect("finish");
    let err = CacheReader::open(dir.path(), &FeatureConfig::challenge()).err().expect("refused");
    let msg = err.to_string();
    assert!(
        matches!(err, CacheError::ConfigMismatch { .. }) && msg.contains("feature config hash"),
        "{msg}"
    );
}

#[test]
fn interrupted_write_leaves_no_shard() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = FeatureConfig::opgp();
    {
        let mut w = ShardWriter::create(&dir.path().join("y.opgc"), &cfg).expect("create");
        w.push(&samples()[0]).expect("push");
        // Dropped without finish(): as if the process died.
    }
    let r = CacheReader::open(dir.path(), &cfg).expect("open");
    assert_eq!(r.len(), 0);
}

#[test]
fn corruption_is_detected() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = FeatureConfig::opgp();
    let p = dir.path().join("z.opgc");
    let mut w = ShardWriter::create(&p, &cfg).expect("create");
    let s = &samples()[0];
    w.push(s).expect("push");
    w.finish().expect("finish");
    let mut bytes = std::fs::read(&p).expect("read");
    let json_len = u64::from_le_bytes(bytes[40..48].try_into().expect("8 bytes")) as usize;
    bytes[48 + json_len + 10] ^= 0x55;
    std::fs::write(&p, &bytes).expect("write");
    let r = CacheReader::open(dir.path(), &cfg).expect("open");
    let e = r.get(0).expect_err("corrupt record");
    assert!(e.to_string().contains("CRC"), "{e}");
    std::fs::write(&p, b"not a cache").expect("write");
    assert!(matches!(CacheReader::open(dir.path(), &cfg), Err(CacheError::Corrupt { .. })));
}

#[test]
fn real_sample_fits_the_budget() {
    let Some(real) = real_scenario() else { return };
    let s = build_sample(&real, &FeatureConfig::opgp(), 10).expect("sample");
    let n = encode_sample(&s).len();
    assert!(n <= 200_000, "{n} bytes per sample (goal: at most 200 KB)");
}

#[test]
fn config_hash_is_stable_and_sensitive() {
    let a = FeatureConfig::opgp();
    let mut b = a.clone();
    assert_eq!(a.hash(), b.hash());
    b.route.spacing_m = 0.2;
    assert_ne!(a.hash(), b.hash());
    let text = toml::to_string(&a).expect("toml");
    let back: FeatureConfig = toml::from_str(&text).expect("parse");
    assert_eq!(back.hash(), a.hash());
}

/// `build_shard`: bad scenarios are counted by reason, not fatal; a rerun resumes.
#[test]
fn build_shard_counts_failures_and_resumes() {
    use opgp::cache::{build_shard, shard_path};
    use opgp::womd::tfrecord::RecordWriter;
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("part.tfrecord");
    let good = straight_scene(6.0, vec![]);
    let mut no_sdc_state = straight_scene(6.0, vec![]);
    no_sdc_state.scenario_id = Some("sdc_invalid".into());
    no_sdc_state.tracks[0].states[10] = missing();
    let mut short = straight_scene(6.0, vec![]);
    short.scenario_id = Some("short".into());
    short.tracks[0].states.truncate(30);
    let mut w = RecordWriter::new(std::fs::File::create(&input).expect("create"));
    for s in [&good, &no_sdc_state, &short, &good] {
        w.write_scenario(s).expect("write");
    }
    w.finish().expect("finish");
    let out = dir.path().join("cache");
    std::fs::create_dir_all(&out).expect("mkdir");
    let dest = shard_path(&out, &input);
    let cfg = FeatureConfig::opgp();
    let rep = build_shard(&input, &dest, &cfg, Default::default(), |_| {}).expect("build");
    assert_eq!((rep.scenarios, rep.samples, rep.resumed), (4, 2, false));
    let counts = rep.failure_counts();
    assert_eq!(counts.get("sdc_invalid"), Some(&1), "{counts:?}");
    assert_eq!(counts.get("short_scenario"), Some(&1), "{counts:?}");
    let again = build_shard(&input, &dest, &cfg, Default::default(), |_| {}).expect("resume");
    assert!(again.resumed && again.samples == 2 && again.scenarios == 0);
    let other = build_shard(&input, &dest, &FeatureConfig::challenge(), Default::default(), |_| {});
    assert!(matches!(other, Err(CacheError::ConfigMismatch { .. })));
    let r = CacheReader::open(&out, &cfg).expect("open");
    assert_eq!(r.get(1).expect("get").scenario_id, "hand_made");
}

/// A rerun keeps a finished shard only while its input is the same file: an input regenerated
/// under the same name is refused (naming both lengths and checksums), a shard without its
/// source file (built before there were any) is rebuilt, and the source file's checksum is the
/// input's CRC-32C computed here independently.
#[test]
fn build_shard_refuses_an_input_changed_since() {
    use opgp::cache::{ShardSource, build_shard, shard_path, source_path};
    use opgp::womd::tfrecord::RecordWriter;
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("part.tfrecord");
    let write = |speeds: &[f64]| {
        let mut w = RecordWriter::new(std::fs::File::create(&input).expect("create"));
        for &v in speeds {
            w.write_scenario(&straight_scene(v, vec![])).expect("write");
        }
        w.finish().expect("finish");
    };
    write(&[6.0]);
    let out = dir.path().join("cache");
    std::fs::create_dir_all(&out).expect("mkdir");
    let (dest, cfg) = (shard_path(&out, &input), FeatureConfig::opgp());
    let build = || build_shard(&input, &dest, &cfg, Default::default(), |_| {});
    assert!(!build().expect("build").resumed);
    let bytes = std::fs::read(&input).expect("read");
    let recorded = ShardSource::read(&source_path(&dest)).expect("read").expect("written");
    let expected = ShardSource {
        file_name: "part.tfrecord".into(),
        bytes: bytes.len() as u64,
        crc32c: crc32c::crc32c(&bytes),
    };
    assert_eq!(recorded, expected);
    assert!(build().expect("same input").resumed);

    write(&[6.0, 8.0]); // regenerated: same name, two scenes
    let before = std::fs::read(&dest).expect("shard");
    match build() {
        Err(e @ CacheError::SourceChanged { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(&format!("{} bytes", bytes.len())), "{msg}");
            assert!(msg.contains(&format!("{:08x}", expected.crc32c)), "{msg}");
            assert!(msg.contains("delete the shard"), "{msg}");
        }
        other => panic!("a changed input must be refused, got {other:?}"),
    }
    assert_eq!(std::fs::read(&dest).expect("shard"), before, "the refused shard is untouched");
    let kept = ShardSource::read(&source_path(&dest)).expect("read").expect("still there");
    assert_eq!(kept, expected, "and so is its source file");

    std::fs::remove_file(source_path(&dest)).expect("rm source");
    let rebuilt = build().expect("rebuild");
    assert_eq!((rebuilt.resumed, rebuilt.scenarios, rebuilt.samples), (false, 2, 2));
    assert!(build().expect("resume").resumed);
}

/// Later anchor steps of a long scene (like the 20 s training split) become extra samples.
#[test]
fn extra_anchor_steps() {
    let mut cfg = FeatureConfig::opgp();
    cfg.anchor_stride = 10;
    let sc = straight_scene(6.0, vec![]);
    // 91 steps: anchors 10, 20, 30, 40 leave 50 future steps.
    assert_eq!(opgp::features::anchor_steps(&sc, &cfg), vec![10, 20, 30, 40]);
    let s = build_sample(&sc, &cfg, 40).expect("sample at step 40");
    assert_eq!(s.anchor_step, 40);
    assert!(s.agents.states[10 * 5].abs() < 1e-4, "the SDC is at the origin of its own frame");
}

proptest::proptest! {
    /// Any bit pattern and any sparse flow survive the codec unchanged.
    #[test]
    fn grids_round_trip(bits in proptest::collection::vec(proptest::prelude::any::<u8>(), 2 * 16 * 16 / 8), flow in proptest::collection::vec(-200.0f32..200.0, 2 * 16 * 16 * 2)) {
        static BASE: std::sync::OnceLock<Sample> = std::sync::OnceLock::new();
        let mut s = BASE.get_or_init(|| samples().swap_remove(0)).clone();
        s.observed = opgp::features::BitPlanes { planes: 2, height: 16, width: 16, bits };
        s.flow = opgp::features::FlowPlanes::from_dense(2, 16, 16, &flow);
        let back = decode_sample(&encode_sample(&s)).expect("decode");
        proptest::prop_assert_eq!(back, s);
    }
}

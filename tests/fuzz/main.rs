//! Property test: mutated TFRecord files never panic the reader and never make it allocate
//! without bound. Each input yields typed errors or valid Scenarios.
//!
//! A counting global allocator records the peak live heap while each input is read; it must
//! stay within a small multiple of the input size. (This binary has a single test so that the
//! allocator sees only this reader.)

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Cursor;
use std::sync::atomic::{AtomicIsize, Ordering};

use opgp::womd::proto::{
    LaneCenter, MapFeature, MapPoint, ObjectState, Scenario, Track, map_feature::FeatureData,
};
use opgp::womd::tfrecord::{ReaderOptions, RecordReader, RecordWriter};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use prost::Message;

struct Counting;
static LIVE: AtomicIsize = AtomicIsize::new(0);
static PEAK: AtomicIsize = AtomicIsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let now =
            LIVE.fetch_add(layout.size() as isize, Ordering::Relaxed) + layout.size() as isize;
        PEAK.fetch_max(now, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let delta = new_size as isize - layout.size() as isize;
        let now = LIVE.fetch_add(delta, Ordering::Relaxed) + delta;
        PEAK.fetch_max(now, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Three small but varied scenarios, framed as one file (~2 KB).
fn seed_file() -> Vec<u8> {
    let mut w = RecordWriter::new(Vec::new());
    for i in 0..3 {
        let states = (0..11)
            .map(|k| ObjectState {
                center_x: Some(f64::from(k) * 1.5),
                center_y: Some(f64::from(i)),
                length: Some(4.0),
                width: Some(1.8),
                heading: Some(0.1),
                velocity_x: Some(15.0),
                valid: Some(k % 3 != 0),
                ..Default::default()
            })
            .collect();
        let lane = LaneCenter {
            speed_limit_mph: Some(30.0),
            polyline: (0..8).map(|k| MapPoint::new(f64::from(k), 0.0, 0.0)).collect(),
            entry_lanes: vec![1, 2],
            exit_lanes: vec![3],
            ..Default::default()
        };
        let s = Scenario {
            timestamps_seconds: (0..11).map(|k| f64::from(k) * 0.1).collect(),
            tracks: vec![Track { id: Some(i), object_type: Some(1), states }],
            scenario_id: Some(format!("{i:016x}")),
            sdc_track_index: Some(0),
            current_time_index: Some(10),
            map_features: vec![MapFeature {
                id: Some(5),
                feature_data: Some(FeatureData::Lane(lane)),
            }],
            ..Default::default()
        };
        w.write_scenario(&s).expect("write to memory");
    }
    w.finish().expect("finish")
}

#[derive(Clone, Debug)]
enum Mutation {
    FlipBit(usize, u8),
    Truncate(usize),
    SetLength(usize, u64),
    Overwrite(usize, Vec<u8>),
    Insert(usize, Vec<u8>),
    Random(Vec<u8>),
}

fn mutation() -> impl Strategy<Value = Vec<Mutation>> {
    let one = prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(i, b)| Mutation::FlipBit(i, b)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), prop_oneof![any::<u64>(), 0u64..4096, Just(u64::MAX)])
            .prop_map(|(i, l)| Mutation::SetLength(i, l)),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(i, b)| Mutation::Overwrite(i, b)),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..64))
            .prop_map(|(i, b)| Mutation::Insert(i, b)),
        proptest::collection::vec(any::<u8>(), 0..256).prop_map(Mutation::Random),
    ];
    proptest::collection::vec(one, 1..4)
}

fn apply(base: &[u8], muts: &[Mutation]) -> Vec<u8> {
    let mut b = base.to_vec();
    for m in muts {
        let n = b.len().max(1);
        match m {
            Mutation::FlipBit(i, bit) => {
                if !b.is_empty() {
                    b[i % n] ^= 1 << bit;
                }
            }
            Mutation::Truncate(i) => b.truncate(i % n),
            Mutation::SetLength(i, len) => {
                // Rewrite a length field, sometimes with a matching CRC so the reader trusts it.
                let at = (i % n) & !7;
                if at + 12 <= b.len() {
                    let bytes = len.to_le_bytes();
                    b[at..at + 8].copy_from_slice(&bytes);
                    if i % 2 == 0 {
                        let crc = opgp::womd::tfrecord::masked_crc(&bytes);
                        b[at + 8..at + 12].copy_from_slice(&crc.to_le_bytes());
                    }
                }
            }
            Mutation::Overwrite(i, bytes) => {
                for (k, v) in bytes.iter().enumerate() {
                    let j = (i + k) % n;
                    if j < b.len() {
                        b[j] = *v;
                    }
                }
            }
            Mutation::Insert(i, bytes) => {
                let at = i % (b.len() + 1);
                b.splice(at..at, bytes.iter().copied());
            }
            Mutation::Random(bytes) => b = bytes.clone(),
        }
    }
    b
}

/// Drains a reader; returns (scenarios, errors). Every error must be typed and displayable,
/// and every decoded scenario a real value: re-encoding and decoding gives it back.
fn drain<R: std::io::Read>(mut r: RecordReader<R>) -> (usize, usize) {
    let (mut ok, mut errs) = (0, 0);
    while let Some(item) = r.next_scenario() {
        match item {
            Ok((_, s)) => {
                let again = Scenario::decode(s.encode_to_vec().as_slice()).expect("re-decode");
                assert_eq!(again, s);
                ok += 1;
            }
            Err(e) => {
                assert!(!e.to_string().is_empty());
                errs += 1;
            }
        }
    }
    (ok, errs + r.skipped().len())
}

/// Reads `bytes` through a real file (sized source) or from memory (unsized stream).
fn read_all(bytes: Vec<u8>, skip: bool, sized: bool) -> (usize, usize) {
    let opts = ReaderOptions { skip_corrupt: skip, ..ReaderOptions::default() };
    if sized {
        let dir = std::env::temp_dir().join(format!("opgp-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("tmp dir");
        let path = dir.join("f.tfrecord");
        std::fs::write(&path, &bytes).expect("write");
        drain(RecordReader::open(&path, opts).expect("open"))
    } else {
        drain(RecordReader::new(Cursor::new(bytes), "mem", opts))
    }
}

#[test]
fn mutated_records_give_typed_errors_or_valid_scenarios_with_bounded_memory() {
    let base = seed_file();
    let cases: u32 =
        std::env::var("OPGP_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let config = Config { cases, failure_persistence: None, ..Config::default() };
    let rng = TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]);
    let mut runner = TestRunner::new_with_rng(config, rng);
    // `run` takes an `Fn`: tally through cells.
    let decoded = std::cell::Cell::new(0usize);
    let errors = std::cell::Cell::new(0usize);
    let worst_ratio = std::cell::Cell::new(0.0f64);
    let worst_peak = std::cell::Cell::new(0isize);
    let started = std::time::Instant::now();
    runner
        .run(&(mutation(), any::<bool>(), 0u8..8), |(muts, skip, mode)| {
            let input = apply(&base, &muts);
            let input_len = input.len();
            let before = LIVE.load(Ordering::Relaxed);
            PEAK.store(before, Ordering::Relaxed);
            // 1 in 8 inputs through a real file (sized source), the rest through memory.
            let (ok, errs) = read_all(input, skip, mode == 0);
            let peak = PEAK.load(Ordering::Relaxed) - before;
            // The input itself (held twice: the Vec and the reader's buffer), a decoded copy,
            // its re-encoding, and a 1 MiB read chunk: bounded by the input, not by any
            // length the input claims.
            let bound = 8 * input_len as isize + (4 << 20);
            prop_assert!(peak <= bound, "peak heap {} B for a {} B input", peak, input_len);
            worst_ratio.set(worst_ratio.get().max(peak as f64 / input_len.max(1) as f64));
            worst_peak.set(worst_peak.get().max(peak));
            decoded.set(decoded.get() + ok);
            errors.set(errors.get() + errs);
            Ok(())
        })
        .expect("property holds");
    let (decoded, errors) = (decoded.get(), errors.get());
    // Reported, not asserted: the README quotes these numbers for the 1,000,000-case run.
    eprintln!(
        "{cases} mutated inputs: {decoded} scenarios decoded, {errors} typed errors, peak heap {} B (worst peak / input {:.1}), {:.1} s",
        worst_peak.get(),
        worst_ratio.get(),
        started.elapsed().as_secs_f64()
    );
    // Both outcomes must occur, or the mutations are not exercising the reader.
    assert!(
        decoded > cases as usize / 10 && errors > cases as usize / 10,
        "decoded {decoded}, errors {errors}"
    );
}

//! TFRecord framing + Scenario decode throughput (MB/s) on the real WOMD scenario
//! (`../shared/womd`), or, where it is absent, on a synthetic file of scenarios.
//!
//! `cargo bench --bench tfrecord`; `OPGP_BENCH_SMOKE=1` shortens it for CI.

use std::hint::black_box;
use std::io::Cursor;
use std::path::PathBuf;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use opgp::womd::proto::{ObjectState, Scenario, Track};
use opgp::womd::tfrecord::{ReaderOptions, RecordReader, RecordWriter};
use prost::Message;

fn input() -> (String, Vec<u8>) {
    let real = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/womd/waymo-open-dataset/motion_data_one_scenario.tfrecord");
    if let Ok(bytes) = std::fs::read(&real) {
        return ("real_womd".into(), bytes);
    }
    eprintln!("real WOMD scenario not found at {}: benchmarking a synthetic file", real.display());
    let mut w = RecordWriter::new(Vec::new());
    for i in 0..20 {
        let states =
            vec![ObjectState { center_x: Some(1.0), valid: Some(true), ..Default::default() }; 91];
        let s = Scenario {
            scenario_id: Some(format!("{i:016x}")),
            tracks: (0..80)
                .map(|id| Track { id: Some(id), object_type: Some(1), states: states.clone() })
                .collect(),
            ..Default::default()
        };
        w.write_scenario(&s).expect("write");
    }
    ("synthetic".into(), w.finish().expect("finish"))
}

fn tfrecord(c: &mut Criterion) {
    let (name, bytes) = input();
    let smoke = std::env::var_os("OPGP_BENCH_SMOKE").is_some();
    let mut g = c.benchmark_group("tfrecord");
    g.throughput(Throughput::Bytes(bytes.len() as u64));
    if smoke {
        g.sample_size(10)
            .measurement_time(Duration::from_millis(500))
            .warm_up_time(Duration::from_millis(100));
    }
    g.bench_function(format!("frame_crc/{name}"), |b| {
        b.iter(|| {
            let r =
                RecordReader::new(Cursor::new(bytes.as_slice()), "bench", ReaderOptions::default());
            black_box(r.map(|rec| rec.expect("valid").payload.len()).sum::<usize>())
        })
    });
    g.bench_function(format!("frame_crc_decode/{name}"), |b| {
        b.iter(|| {
            let mut r =
                RecordReader::new(Cursor::new(bytes.as_slice()), "bench", ReaderOptions::default());
            let mut tracks = 0;
            while let Some(item) = r.next_scenario() {
                tracks += item.expect("valid").1.tracks.len();
            }
            black_box(tracks)
        })
    });
    let payloads: Vec<Vec<u8>> =
        RecordReader::new(Cursor::new(bytes.as_slice()), "bench", ReaderOptions::default())
            .map(|r| r.expect("valid").payload)
            .collect();
    g.bench_function(format!("decode_only/{name}"), |b| {
        b.iter(|| {
            black_box(
                payloads
                    .iter()
                    .map(|p| Scenario::decode(p.as_slice()).expect("valid").tracks.len())
                    .sum::<usize>(),
            )
        })
    });
    g.finish();
}

criterion_group!(benches, tfrecord);
criterion_main!(benches);

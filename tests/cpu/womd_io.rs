//! WOMD protobuf and TFRecord I/O against the real scenario and hand-built bytes.

use crate::common::womd as common_womd;

use std::io::Cursor;

use opgp::womd::ScenarioSummary;
use opgp::womd::proto::{
    LaneCenter, MapFeature, ObjectState, Scenario, Track, lane_center::LaneType,
    map_feature::FeatureData, track::ObjectType,
};
use opgp::womd::tfrecord::{
    ReaderOptions, RecordReader, RecordWriter, TfRecordError, expand_paths, masked_crc,
    read_scenarios,
};
use prost::Message;
use prost::encoding::{WireType, encode_key, encode_varint};

fn real_bytes(test: &str) -> Option<Vec<u8>> {
    common_womd::real_scenario(test).map(|p| std::fs::read(p).expect("read real scenario"))
}

#[test]
fn real_scenario_summary_matches_official_counts() {
    let Some(path) = common_womd::real_scenario("real_scenario_summary") else { return };
    let scenarios = read_scenarios(&path, ReaderOptions::default()).expect("decode");
    assert_eq!(scenarios.len(), 1);
    let s = ScenarioSummary::of(&scenarios[0]);
    assert_eq!(s.scenario_id, "637f20cafde22ff8");
    assert_eq!((s.num_steps, s.current_time_index, s.sdc_track_index), (91, 10, 82));
    assert_eq!(
        (s.tracks.vehicle, s.tracks.pedestrian, s.tracks.cyclist, s.tracks.other),
        (70, 10, 3, 0)
    );
    assert_eq!(s.valid_states, 4596);
    let m = s.map_features;
    assert_eq!(
        (m.lane, m.road_line, m.road_edge, m.stop_sign, m.crosswalk, m.speed_bump, m.driveway),
        (199, 59, 28, 8, 4, 3, 0)
    );
    assert_eq!((s.dynamic_map_states, s.lane_states), (91, 1092));
    // Facts from the data's README: the SDC is track id 2406, 5.286 x 2.332 m.
    let sdc = &scenarios[0].tracks[82];
    assert_eq!(sdc.id(), 2406);
    assert!(
        (sdc.states[10].length() - 5.286).abs() < 1e-3
            && (sdc.states[10].width() - 2.332).abs() < 1e-3
    );
    let json = serde_json::to_value(&s).expect("json");
    let keys: Vec<&str> = json.as_object().expect("object").keys().map(String::as_str).collect();
    let mut want = [
        "scenario_id",
        "num_steps",
        "current_time_index",
        "sdc_track_index",
        "tracks",
        "valid_states",
        "map_features",
        "dynamic_map_states",
        "lane_states",
    ];
    let mut got = keys.clone();
    got.sort_unstable();
    want.sort_unstable();
    assert_eq!(got, want);
}

#[test]
fn real_scenario_reencodes_byte_identically() {
    let Some(bytes) = real_bytes("real_scenario_reencodes") else { return };
    let mut r = RecordReader::new(Cursor::new(bytes.clone()), "real", ReaderOptions::default());
    let record = r.next_record().expect("one record").expect("valid");
    let scenario = Scenario::decode(record.payload.as_slice()).expect("decode");
    // Fields are declared in field-number order, as the official serialiser writes them, and
    // every proto2 optional keeps its presence: the payload comes back byte for byte.
    assert_eq!(scenario.encode_to_vec(), record.payload);
    let mut w = RecordWriter::new(Vec::new());
    w.write_scenario(&scenario).expect("write");
    let out = w.finish().expect("finish");
    assert_eq!(out, bytes, "our TFRecord framing reproduces the file");
    let back = read_scenarios_from(&out);
    assert_eq!(back, vec![scenario]);
}

fn read_scenarios_from(bytes: &[u8]) -> Vec<Scenario> {
    let mut r = RecordReader::new(Cursor::new(bytes.to_vec()), "mem", ReaderOptions::default());
    let mut v = Vec::new();
    while let Some(item) = r.next_scenario() {
        v.push(item.expect("valid").1);
    }
    v
}

#[test]
fn flipped_payload_byte_is_a_crc_error_at_the_record_offset() {
    let Some(good) = real_bytes("flipped_payload_byte") else { return };
    let mut bad = good.clone();
    bad[5000] ^= 0x40;
    let mut file = good.clone();
    file.extend_from_slice(&bad);
    let mut r = RecordReader::new(Cursor::new(file), "two.tfrecord", ReaderOptions::default());
    assert!(r.next_scenario().expect("first").is_ok());
    let err = r.next_scenario().expect("second").expect_err("corrupt");
    match &err {
        TfRecordError::PayloadCrc { offset, payload_start, payload_end, .. } => {
            assert_eq!(*offset, 952_963);
            assert_eq!((*payload_start, *payload_end), (952_975, 952_975 + 952_947));
        }
        other => panic!("expected PayloadCrc, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("two.tfrecord") && msg.contains("CRC") && msg.contains("952963"), "{msg}");
    assert!(r.next_scenario().is_none(), "the stream stops after an error without skip_corrupt");
}

#[test]
fn truncated_file_fails_clearly() {
    let Some(good) = real_bytes("truncated_file") else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("trunc.tfrecord");
    std::fs::write(&path, &good[..400_000]).expect("write");
    let err = read_scenarios(&path, ReaderOptions::default()).expect_err("truncated");
    match err {
        TfRecordError::Truncated { offset: 0, needed: 952_963, available: 400_000, .. } => {}
        other => panic!("expected Truncated, got {other:?}"),
    }
    // The same through an unsized stream: the claimed length cannot be checked up front, and
    // the reader still only holds what arrived.
    let mut r = RecordReader::new(
        Cursor::new(good[..400_000].to_vec()),
        "stream",
        ReaderOptions::default(),
    );
    assert!(matches!(r.next_record(), Some(Err(TfRecordError::Truncated { offset: 0, .. }))));
}

#[test]
fn skip_corrupt_counts_bad_records_and_goes_on() {
    let Some(good) = real_bytes("skip_corrupt") else { return };
    let mut bad = good.clone();
    bad[5000] ^= 0x40;
    // good, payload-corrupt, header-corrupt (length CRC), good, then a truncated tail.
    let mut header_bad = good.clone();
    header_bad[3] ^= 0x01;
    let mut file = Vec::new();
    for part in [&good, &bad, &header_bad, &good] {
        file.extend_from_slice(part);
    }
    file.extend_from_slice(&good[..1000]);
    let opts = ReaderOptions { skip_corrupt: true, ..ReaderOptions::default() };
    let mut r = RecordReader::new(Cursor::new(file), "mixed", opts);
    let mut offsets = Vec::new();
    while let Some(item) = r.next_scenario() {
        offsets.push(item.expect("only good records come out").0);
    }
    assert_eq!(offsets, vec![0, 3 * 952_963]);
    let kinds: Vec<&str> = r
        .skipped()
        .iter()
        .map(|e| match e {
            TfRecordError::PayloadCrc { .. } => "payload",
            TfRecordError::LengthCrc { .. } => "length",
            TfRecordError::Truncated { .. } => "truncated",
            _ => "other",
        })
        .collect();
    assert_eq!(kinds, vec!["payload", "length", "truncated"]);
}

#[test]
fn a_record_that_is_not_a_scenario_is_a_decode_error() {
    let mut w = RecordWriter::new(Vec::new());
    // Field 2 (tracks) with wire type 0: not valid for a message field.
    w.write_record(&[0x10, 0x01]).expect("write");
    let bytes = w.finish().expect("finish");
    let mut r = RecordReader::new(Cursor::new(bytes), "junk", ReaderOptions::default());
    match r.next_scenario() {
        Some(Err(TfRecordError::Decode { offset: 0, .. })) => {}
        other => panic!("expected Decode, got {other:?}"),
    }
}

#[test]
fn crc_mask_matches_the_tensorflow_definition() {
    // CRC-32C("123456789") = 0xE3069283 (the standard check value); mask by hand.
    let c: u32 = 0xE306_9283;
    #[allow(
        clippy::manual_rotate,
        reason = "TensorFlow's definition, written out as the reference"
    )]
    let want = ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8);
    assert_eq!(masked_crc(b"123456789"), want);
}

/// A small scenario with every kind of repeated field.
fn small_scenario() -> Scenario {
    let st = |x: f64, valid: bool| ObjectState {
        center_x: Some(x),
        center_y: Some(-x),
        center_z: Some(0.5),
        length: Some(4.5),
        width: Some(2.0),
        height: Some(1.6),
        heading: Some(0.25),
        velocity_x: Some(3.0),
        velocity_y: Some(0.0),
        valid: Some(valid),
    };
    Scenario {
        timestamps_seconds: vec![0.0, 0.1, 0.2],
        tracks: vec![Track {
            id: Some(7),
            object_type: Some(ObjectType::TypeVehicle as i32),
            states: vec![st(1.0, true), st(2.0, false), st(3.0, true)],
        }],
        objects_of_interest: vec![7],
        scenario_id: Some("00ff".into()),
        sdc_track_index: Some(0),
        current_time_index: Some(1),
        map_features: vec![MapFeature {
            id: Some(11),
            feature_data: Some(FeatureData::Lane(LaneCenter {
                speed_limit_mph: Some(25.0),
                r#type: Some(LaneType::TypeSurfaceStreet as i32),
                entry_lanes: vec![1, 2, 300],
                exit_lanes: vec![4],
                ..Default::default()
            })),
        }],
        ..Default::default()
    }
}

fn key(tag: u32, wt: WireType, buf: &mut Vec<u8>) {
    encode_key(tag, wt, buf);
}

fn len_delim(tag: u32, body: &[u8], buf: &mut Vec<u8>) {
    key(tag, WireType::LengthDelimited, buf);
    encode_varint(body.len() as u64, buf);
    buf.extend_from_slice(body);
}

#[test]
fn repeated_scalars_decode_packed_and_unpacked() {
    // timestamps_seconds (double, schema unpacked) written packed.
    let mut packed = Vec::new();
    let body: Vec<u8> = [0.0f64, 0.1, 0.2].iter().flat_map(|v| v.to_le_bytes()).collect();
    len_delim(1, &body, &mut packed);
    // ... and unpacked.
    let mut unpacked = Vec::new();
    for v in [0.0f64, 0.1, 0.2] {
        key(1, WireType::SixtyFourBit, &mut unpacked);
        unpacked.extend_from_slice(&v.to_le_bytes());
    }
    let a = Scenario::decode(packed.as_slice()).expect("packed");
    let b = Scenario::decode(unpacked.as_slice()).expect("unpacked");
    assert_eq!(a.timestamps_seconds, vec![0.0, 0.1, 0.2]);
    assert_eq!(a, b);

    // entry_lanes (int64, schema packed) written unpacked, with a packed run mixed in.
    let mut lane = Vec::new();
    for v in [1u64, 2] {
        key(9, WireType::Varint, &mut lane);
        encode_varint(v, &mut lane);
    }
    let mut run = Vec::new();
    encode_varint(300, &mut run);
    len_delim(9, &run, &mut lane);
    let l = LaneCenter::decode(lane.as_slice()).expect("lane");
    assert_eq!(l.entry_lanes, vec![1, 2, 300]);
}

#[test]
fn unknown_fields_are_skipped_and_order_does_not_matter() {
    let want = small_scenario();
    let track = want.tracks[0].encode_to_vec();
    let feature = want.map_features[0].encode_to_vec();
    // Fields in reverse order, with unknown fields of every wire type between them (including
    // fields 12 and 13, lidar and camera data, which we do not model).
    let mut buf = Vec::new();
    key(10, WireType::Varint, &mut buf);
    encode_varint(1, &mut buf); // current_time_index
    len_delim(13, b"camera tokens we do not model", &mut buf);
    len_delim(8, &feature, &mut buf);
    key(99, WireType::Varint, &mut buf);
    encode_varint(123_456, &mut buf);
    key(6, WireType::Varint, &mut buf);
    encode_varint(0, &mut buf); // sdc_track_index
    key(98, WireType::ThirtyTwoBit, &mut buf);
    buf.extend_from_slice(&[1, 2, 3, 4]);
    len_delim(5, b"00ff", &mut buf);
    key(4, WireType::Varint, &mut buf);
    encode_varint(7, &mut buf); // objects_of_interest, unpacked
    len_delim(12, &[0x08, 0x01], &mut buf); // lidar: unknown here
    len_delim(2, &track, &mut buf);
    key(97, WireType::SixtyFourBit, &mut buf);
    buf.extend_from_slice(&[0; 8]);
    for v in [0.0f64, 0.1, 0.2] {
        key(1, WireType::SixtyFourBit, &mut buf);
        buf.extend_from_slice(&v.to_le_bytes());
    }
    let got = Scenario::decode(buf.as_slice()).expect("decode");
    assert_eq!(got, want);
}

#[test]
fn writer_and_reader_round_trip_many_records() {
    let mut w = RecordWriter::new(Vec::new());
    let mut want = Vec::new();
    for i in 0..50 {
        let mut s = small_scenario();
        s.scenario_id = Some(format!("{i:016x}"));
        s.tracks[0].states.truncate(i % 4);
        assert_eq!(w.bytes_written(), w.write_scenario(&s).expect("write"));
        want.push(s);
    }
    let bytes = w.finish().expect("finish");
    assert_eq!(read_scenarios_from(&bytes), want);
}

#[test]
fn globs_expand_sorted_and_a_pattern_matching_nothing_is_an_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    for name in ["b.tfrecord", "a.tfrecord", "c.txt"] {
        std::fs::write(dir.path().join(name), b"").expect("write");
    }
    let pat = format!("{}/*.tfrecord", dir.path().display());
    let got = expand_paths(&[pat]).expect("expand");
    let names: Vec<_> =
        got.iter().map(|p| p.file_name().expect("name").to_string_lossy().into_owned()).collect();
    assert_eq!(names, vec!["a.tfrecord", "b.tfrecord"]);
    let missing = format!("{}/nothing-*.tfrecord", dir.path().display());
    assert!(matches!(expand_paths(&[missing]), Err(TfRecordError::Pattern { .. })));
}

#[test]
fn a_huge_claimed_length_is_refused_before_allocating() {
    // A valid header claiming 2^40 bytes.
    let len = (1u64 << 40).to_le_bytes();
    let mut bytes = len.to_vec();
    bytes.extend_from_slice(&masked_crc(&len).to_le_bytes());
    bytes.extend_from_slice(&[0; 32]);
    let mut r = RecordReader::new(Cursor::new(bytes), "huge", ReaderOptions::default());
    assert!(
        matches!(r.next_record(), Some(Err(TfRecordError::TooLarge { length, .. })) if length == 1 << 40)
    );
}

/// gzip-compressed bytes of `data` as one member (`flate2`, default level).
fn gzip(data: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(data).expect("gzip");
    e.finish().expect("gzip")
}

/// Three small scenarios (ids differ) as one uncompressed TFRecord file's bytes.
fn three_records() -> (Vec<Scenario>, Vec<u8>) {
    let scenes: Vec<Scenario> = (0..3)
        .map(|i| Scenario { scenario_id: Some(format!("gz-{i}")), ..small_scenario() })
        .collect();
    let mut w = RecordWriter::new(Vec::new());
    for s in &scenes {
        w.write_scenario(s).expect("write");
    }
    (scenes, w.finish().expect("finish"))
}

/// TensorFlow's GZIP TFRecords: the same scenarios and record offsets as the uncompressed
/// file, whether the file is one gzip member or several (as `cat a.gz b.gz` makes), told
/// apart by the bytes, not the name.
#[test]
fn gzip_tfrecords_read_like_the_uncompressed_file() {
    let (scenes, plain) = three_records();
    let dir = tempfile::tempdir().expect("tempdir");
    let offsets = |p: &std::path::Path| -> Vec<(u64, String)> {
        let mut r = RecordReader::open(p, ReaderOptions::default()).expect("open");
        std::iter::from_fn(|| r.next_scenario())
            .map(|x| x.expect("record"))
            .map(|(o, s)| (o, s.scenario_id().to_string()))
            .collect()
    };
    let plain_path = dir.path().join("a.tfrecord");
    std::fs::write(&plain_path, &plain).expect("write");
    let want = offsets(&plain_path);
    assert_eq!(want.len(), 3);
    assert_eq!(want[2].1, "gz-2");
    let one = dir.path().join("one.tfrecord.gz");
    std::fs::write(&one, gzip(&plain)).expect("write");
    assert_eq!(offsets(&one), want);
    // Two members, cut inside the second record: the reader joins them.
    let cut = want[1].0 as usize + 7;
    let mut two = gzip(&plain[..cut]);
    two.extend(gzip(&plain[cut..]));
    let named_plain = dir.path().join("two.tfrecord"); // no .gz: the bytes decide
    std::fs::write(&named_plain, two).expect("write");
    assert_eq!(offsets(&named_plain), want);
    assert_eq!(
        read_scenarios(&one, ReaderOptions::default()).expect("read"),
        scenes,
        "read_scenarios decodes the gzip file"
    );
}

/// A corrupt record inside a gzip file is the same CRC error as in the uncompressed file,
/// at the same (decompressed) offset; a damaged gzip stream is an I/O error naming the file;
/// an uncompressed file whose first bytes spell gzip's magic (a first record 559,903 bytes
/// long, 0x088b1f) is still read as a TFRecord, since its header's CRC holds.
#[test]
fn gzip_errors_and_a_tfrecord_that_looks_like_gzip() {
    let (_, mut plain) = three_records();
    let dir = tempfile::tempdir().expect("tempdir");
    let len = plain.len();
    plain[len - 10] ^= 0x20; // a payload byte of the last record
    let first_err = |p: &std::path::Path| {
        let mut r = RecordReader::open(p, ReaderOptions::default()).expect("open");
        std::iter::from_fn(|| r.next_scenario()).find_map(Result::err).expect("an error")
    };
    let (a, b) = (dir.path().join("bad.tfrecord"), dir.path().join("bad.tfrecord.gz"));
    std::fs::write(&a, &plain).expect("write");
    std::fs::write(&b, gzip(&plain)).expect("write");
    match (first_err(&a), first_err(&b)) {
        (
            TfRecordError::PayloadCrc { offset: x, .. },
            TfRecordError::PayloadCrc { offset: y, .. },
        ) => assert_eq!(x, y),
        other => panic!("expected two payload CRC errors, got {other:?}"),
    }
    let mut broken = gzip(&plain);
    let n = broken.len();
    broken.truncate(n / 2);
    broken.extend_from_slice(&[0xff; 64]);
    let c = dir.path().join("broken.tfrecord.gz");
    std::fs::write(&c, broken).expect("write");
    let msg = first_err(&c).to_string();
    assert!(msg.contains("broken.tfrecord.gz"), "{msg}");
    // 0x088b1f = 559,903: the length's first three bytes are 1f 8b 08.
    let payload = vec![0u8; 0x08_8b1f];
    let mut w = RecordWriter::new(Vec::new());
    w.write_record(&payload).expect("write");
    let bytes = w.finish().expect("finish");
    assert_eq!(&bytes[..3], &[0x1f, 0x8b, 0x08]);
    let d = dir.path().join("looks-gzip.tfrecord");
    std::fs::write(&d, bytes).expect("write");
    let mut r = RecordReader::open(&d, ReaderOptions::default()).expect("open");
    let rec = r.next().expect("one record").expect("a valid record");
    assert_eq!(rec.payload.len(), 0x08_8b1f);
    assert!(r.next().is_none());
}

//! `metrics::occupancy` against the official values in `../shared/womd/reference/
//! reference_values.json`: the unit-test grids, the synthetic full-metrics case and three fixed
//! predictions on the real scenario (truth from the official grids), all within 1e-5; and
//! accumulators that merge exactly across shards.

use crate::common::womd as common_womd;

use std::path::PathBuf;

use opgp::metrics::occupancy::{OccupancyAccumulator, PrAuc, SoftIou, WaypointGrids, bucket};

fn reference() -> Option<(PathBuf, serde_json::Value)> {
    let dir = common_womd::womd_dir("official occupancy reference values")?;
    // Present but unreadable is a failure, not a skip.
    let text = std::fs::read_to_string(dir.join("reference/reference_values.json"))
        .expect("read reference_values.json");
    Some((dir.join("reference"), serde_json::from_str(&text).expect("parse reference_values.json")))
}

fn close(got: f64, want: f64, what: &str) {
    assert!((got - want).abs() <= 1e-5, "{what}: got {got}, official {want}");
}

/// The official unit-test grids: [2, 100, 100] with 10 x 10 patches.
fn unit_case(name: &str) -> (Vec<f32>, Vec<f32>) {
    let n = 2 * 100 * 100;
    let patch = |r0: usize, r1: usize| -> Vec<f32> {
        (0..n)
            .map(|i| {
                let (r, c) = ((i % 10000) / 100, i % 100);
                if (r0..r1).contains(&r) && (10..20).contains(&c) { 1.0 } else { 0.0 }
            })
            .collect()
    };
    let t = patch(10, 20);
    match name {
        "both_zeros" => (vec![0.0; n], vec![0.0; n]),
        "both_ones" => (vec![1.0; n], vec![1.0; n]),
        "gt0_pred1" => (vec![0.0; n], vec![1.0; n]),
        "gt_patch10x10_pred0" => (t, vec![0.0; n]),
        "disjoint_patches" => (t, patch(30, 40)),
        "half_overlap" => (t, patch(15, 25)),
        "linear_transform" => {
            let p = t.iter().map(|v| v / 2.0 + 0.25).collect();
            (t, p)
        }
        other => panic!("unknown case {other}"),
    }
}

#[test]
fn bucket_matches_keras() {
    assert_eq!(bucket(0.0), 0);
    assert_eq!(bucket(1.0), 98);
    assert_eq!(bucket(0.5), 49); // ceil(49.5) - 1
    assert_eq!(bucket(-3.0), 0);
    assert_eq!(bucket(2.0 / 99.0), 1);
}

#[test]
fn official_unit_cases() {
    let Some((_, refv)) = reference() else { return };
    let cases = refv["metric_unit_cases"].as_object().expect("metric_unit_cases");
    assert_eq!(cases.len(), 7);
    for (name, v) in cases {
        let (t, p) = unit_case(name);
        let (mut a, mut i) = (PrAuc::default(), SoftIou::default());
        a.add(&t, &p);
        i.add(&t, &p);
        close(a.value(), v["official_pr_auc"].as_f64().unwrap_or(f64::NAN), &format!("{name} auc"));
        close(
            i.value(),
            v["official_soft_iou"].as_f64().unwrap_or(f64::NAN),
            &format!("{name} iou"),
        );
    }
}

#[test]
fn flow_epe_345() {
    let mut acc = OccupancyAccumulator::new(1);
    let z = vec![0.0; 4];
    let tf = vec![3.0, -4.0, 3.0, -4.0, 3.0, -4.0, 3.0, -4.0];
    let zf = vec![0.0; 8];
    let one = vec![1.0; 4];
    let t = WaypointGrids { observed: &one, occluded: &z, flow: &tf, flow_origin: &one };
    let p = WaypointGrids { observed: &one, occluded: &z, flow: &zf, flow_origin: &z };
    acc.add(&[t], &[p], 2, 2);
    close(acc.finish().flow_epe, 5.0, "epe");
}

/// The official synthetic case: [4, 256, 256] boxes 100:120 (truth) vs 110:130 (prediction),
/// occluded = 0.2 x the same boxes, flow origin = truth box, true flow 0.5, predicted 3.5.
#[test]
fn synthetic_full_metrics() {
    let Some((_, refv)) = reference() else { return };
    let v = &refv["synthetic_full_metrics"];
    let (h, w) = (256, 256);
    let boxed = |lo: usize, val: f32| -> Vec<f32> {
        (0..h * w)
            .map(|i| {
                if (lo..lo + 20).contains(&(i / w)) && (lo..lo + 20).contains(&(i % w)) {
                    val
                } else {
                    0.0
                }
            })
            .collect()
    };
    let (to, po) = (boxed(100, 1.0), boxed(110, 1.0));
    let (tc, pc) = (boxed(100, 0.2), boxed(110, 0.2));
    let (tf, pf) = (vec![0.5; h * w * 2], vec![3.5; h * w * 2]);
    let mut acc = OccupancyAccumulator::new(8);
    for _ in 0..4 {
        let t: Vec<_> = (0..8)
            .map(|_| WaypointGrids { observed: &to, occluded: &tc, flow: &tf, flow_origin: &to })
            .collect();
        let p: Vec<_> = (0..8)
            .map(|_| WaypointGrids { observed: &po, occluded: &pc, flow: &pf, flow_origin: &po })
            .collect();
        acc.add(&t, &p, h, w);
    }
    let m = acc.finish();
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    close(m.observed_auc, f("vehicles_observed_auc"), "observed auc");
    close(m.observed_iou, f("vehicles_observed_iou"), "observed iou");
    close(m.occluded_auc, f("vehicles_occluded_auc"), "occluded auc");
    close(m.occluded_iou, f("vehicles_occluded_iou"), "occluded iou");
    close(m.flow_epe, f("vehicles_flow_epe"), "epe");
    close(m.flow_warped_occupancy_auc, f("vehicles_flow_warped_occupancy_auc"), "warped auc");
    close(m.flow_warped_occupancy_iou, f("vehicles_flow_warped_occupancy_iou"), "warped iou");
    assert_eq!(m.num_waypoints_with_flow, 8);
}

/// Official vehicle grids of the real scenario: per waypoint (observed, occluded, origin, flow).
struct RealTruth {
    h: usize,
    obs: Vec<Vec<f32>>,
    occ: Vec<Vec<f32>>,
    origin: Vec<Vec<f32>>,
    flow: Vec<Vec<f32>>,
    current: Vec<f32>,
}

fn load_real(dir: &std::path::Path, tag: &str) -> RealTruth {
    let (h, k_n) = (256, 8);
    let hw = h * h;
    let pre = format!("scenario_637f20cafde22ff8__{tag}");
    let occ =
        std::fs::read(dir.join(format!("{pre}_vehicles_occupancy_u8.bin"))).expect("occupancy bin");
    let plane = |k: usize, ch: usize| -> Vec<f32> {
        occ[(k * 3 + ch) * hw..(k * 3 + ch + 1) * hw].iter().map(|&b| f32::from(b)).collect()
    };
    let mut flow = vec![vec![0.0f32; hw * 2]; k_n];
    let csv = std::fs::read_to_string(dir.join(format!("{pre}_vehicles_flow_sparse.csv")))
        .expect("flow csv");
    for line in csv.lines().skip(1) {
        let f: Vec<f64> = line.split(',').map(|x| x.parse().expect("number")).collect();
        let (k, r, c) = (f[0] as usize, f[1] as usize, f[2] as usize);
        flow[k][2 * (r * h + c)] = f[3] as f32;
        flow[k][2 * (r * h + c) + 1] = f[4] as f32;
    }
    let cur = std::fs::read(dir.join(format!("{pre}_current_occupancy_veh_ped_cyc_u8.bin")))
        .expect("current bin");
    RealTruth {
        h,
        obs: (0..k_n).map(|k| plane(k, 0)).collect(),
        occ: (0..k_n).map(|k| plane(k, 1)).collect(),
        origin: (0..k_n).map(|k| plane(k, 2)).collect(),
        flow,
        current: cur[..hw].iter().map(|&b| f32::from(b)).collect(),
    }
}

#[test]
fn real_fixed_predictions() {
    let Some((dir, refv)) = reference() else { return };
    // Only the challenge config ships grids; the cumulative one is checked through our own
    // rasteriser in tests/features.rs.
    for tag in ["challenge_cumulative_false"] {
        let rt = load_real(&dir, tag);
        let hw = rt.h * rt.h;
        let (zero, half, zf) = (vec![0.0; hw], vec![0.5; hw], vec![0.0; hw * 2]);
        let truth: Vec<WaypointGrids> = (0..8)
            .map(|k| WaypointGrids {
                observed: &rt.obs[k],
                occluded: &rt.occ[k],
                flow: &rt.flow[k],
                flow_origin: &rt.origin[k],
            })
            .collect();
        let preds: [(&str, Vec<WaypointGrids>); 3] = [
            ("pred_equals_gt", truth.clone()),
            (
                "static_current_occupancy_zero_flow",
                (0..8)
                    .map(|_| WaypointGrids {
                        observed: &rt.current,
                        occluded: &zero,
                        flow: &zf,
                        flow_origin: &zero,
                    })
                    .collect(),
            ),
            (
                "uniform_half_zero_flow",
                (0..8)
                    .map(|_| WaypointGrids {
                        observed: &half,
                        occluded: &half,
                        flow: &zf,
                        flow_origin: &zero,
                    })
                    .collect(),
            ),
        ];
        for (name, pred) in &preds {
            let mut acc = OccupancyAccumulator::new(8);
            acc.add(&truth, pred, rt.h, rt.h);
            let m = acc.finish();
            let v = &refv["real"]["scenario_637f20cafde22ff8"][tag]["metrics"][*name];
            let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            let what = |m: &str| format!("{tag} {name} {m}");
            close(m.observed_auc, f("vehicles_observed_auc"), &what("observed auc"));
            close(m.observed_iou, f("vehicles_observed_iou"), &what("observed iou"));
            close(m.occluded_auc, f("vehicles_occluded_auc"), &what("occluded auc"));
            close(m.occluded_iou, f("vehicles_occluded_iou"), &what("occluded iou"));
            close(m.flow_epe, f("vehicles_flow_epe"), &what("epe"));
            close(
                m.flow_warped_occupancy_auc,
                f("vehicles_flow_warped_occupancy_auc"),
                &what("warped auc"),
            );
            close(
                m.flow_warped_occupancy_iou,
                f("vehicles_flow_warped_occupancy_iou"),
                &what("warped iou"),
            );
            assert_eq!(
                m.num_waypoints_with_observed_occupancy as u64,
                v["num_waypoints_with_observed_occupancy"].as_u64().unwrap_or(99)
            );
            assert_eq!(
                m.num_waypoints_with_occluded_occupancy as u64,
                v["num_waypoints_with_occluded_occupancy"].as_u64().unwrap_or(99)
            );
            assert_eq!(
                m.num_waypoints_with_flow as u64,
                v["num_waypoints_with_flow"].as_u64().unwrap_or(99)
            );
        }
        // Per-waypoint AUC / IoU of the static prediction.
        let per = refv["real"]["scenario_637f20cafde22ff8"][tag]["metrics"]["static_per_waypoint_observed"].as_array().expect("per waypoint");
        for e in per {
            let k = e["k"].as_u64().unwrap_or(0) as usize;
            let (mut a, mut i) = (PrAuc::default(), SoftIou::default());
            a.add(&rt.obs[k], &rt.current);
            i.add(&rt.obs[k], &rt.current);
            close(
                a.value(),
                e["official_auc"].as_f64().unwrap_or(f64::NAN),
                &format!("{tag} static k={k} auc"),
            );
            close(
                i.value(),
                e["official_iou"].as_f64().unwrap_or(f64::NAN),
                &format!("{tag} static k={k} iou"),
            );
        }
    }
}

/// Splitting the scenes of a run into shards and merging gives exactly the single-run state.
#[test]
fn accumulators_merge_exactly() {
    let (h, w) = (16, 16);
    let hw = h * w;
    // Deterministic pseudo-random scenes (an LCG; the values only need to be irregular).
    let mut s: u64 = 12345;
    let mut next = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let scenes: Vec<[Vec<f32>; 8]> = (0..6)
        .map(|_| {
            let mut g = || (0..hw).map(|_| next()).collect::<Vec<f32>>();
            let bin = |v: Vec<f32>| {
                v.into_iter().map(|x| if x > 0.8 { 1.0 } else { 0.0 }).collect::<Vec<f32>>()
            };
            let fl = |v: Vec<f32>, v2: Vec<f32>| {
                v.iter()
                    .zip(&v2)
                    .flat_map(|(a, b)| [a * 6.0 - 3.0, b * 6.0 - 3.0])
                    .collect::<Vec<f32>>()
            };
            [bin(g()), bin(g()), fl(g(), g()), bin(g()), g(), g(), fl(g(), g()), vec![0.0; hw]]
        })
        .collect();
    let add = |acc: &mut OccupancyAccumulator, sc: &[Vec<f32>; 8]| {
        let t =
            WaypointGrids { observed: &sc[0], occluded: &sc[1], flow: &sc[2], flow_origin: &sc[3] };
        let p =
            WaypointGrids { observed: &sc[4], occluded: &sc[5], flow: &sc[6], flow_origin: &sc[7] };
        acc.add(&[t, t], &[p, p], h, w);
    };
    let mut all = OccupancyAccumulator::new(2);
    scenes.iter().for_each(|sc| add(&mut all, sc));
    let (mut a, mut b) = (OccupancyAccumulator::new(2), OccupancyAccumulator::new(2));
    scenes.iter().step_by(2).for_each(|sc| add(&mut a, sc));
    scenes.iter().skip(1).step_by(2).for_each(|sc| add(&mut b, sc));
    b.merge(&a);
    assert_eq!(b, all, "merged shard state differs from the single run");
    assert_eq!(b.finish(), all.finish());
    assert!(all.finish().observed_auc > 0.0);
}

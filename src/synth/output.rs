//! Turns a simulated scene into a WOMD `Scenario`: removes any agent whose box ever overlapped
//! a vehicle (a rare failure of the driving model; real logs never contain overlaps), "senses"
//! the log (sensor range, line-of-sight occlusion, random dropouts), chooses
//! `tracks_to_predict`, and writes everything in a random world frame.

use glam::DVec2;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::SynthConfig;
use super::agents::Kind;
use super::geom::{Obb, wrap};
use super::map::Transform;
use super::scene::Scene;
use super::sim::Pose;
use crate::womd::proto::{
    ObjectState, RequiredPrediction, Scenario, Track, required_prediction::DifficultyLevel,
};

/// Boxes closer than this count as overlapping when pruning (margin for f32 rounding), m.
const PRUNE_SLACK: f64 = -0.02;

/// Builds the scenario proto.
pub fn assemble(
    scene: &Scene,
    poses: &[Vec<Pose>],
    rng: &mut ChaCha8Rng,
    cfg: &SynthConfig,
    id: String,
) -> Scenario {
    let n = scene.specs.len();
    let steps = cfg.steps;
    let removed = prune_overlaps(scene, poses);
    let sdc = scene.sdc;
    let mut valid = vec![vec![true; steps]; n];
    for i in 0..n {
        if i == sdc {
            continue;
        }
        for t in 0..steps {
            let (a, b) = (poses[sdc][t].c, poses[i][t].c);
            if a.distance(b) > cfg.sensor_range
                || (scene.occlusion && blocked(&scene.map.occluders, a, b))
            {
                valid[i][t] = false;
            }
        }
        if rng.random_bool(cfg.dropout_prob) {
            for _ in 0..rng.random_range(1..=2) {
                let len = rng.random_range(1..=cfg.dropout_max.max(1));
                let start = rng.random_range(0..steps);
                // Leave the current step and its neighbours alone: tracks to predict need them.
                let cur = cfg.current_index;
                if start + len + 1 >= cur && start <= cur + 1 {
                    continue;
                }
                for v in valid[i].iter_mut().skip(start).take(len) {
                    *v = false;
                }
            }
        }
    }
    let mut keep: Vec<usize> =
        (0..n).filter(|&i| !removed[i] && valid[i].iter().filter(|&&v| v).count() >= 2).collect();
    keep.shuffle(rng);
    let mut next_id: i32 = rng.random_range(1..3000);
    let ids: Vec<i32> = keep
        .iter()
        .map(|_| {
            next_id += rng.random_range(1..12);
            next_id
        })
        .collect();
    let tf = Transform {
        rot: rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        offset: DVec2::new(rng.random_range(-8000.0..8000.0), rng.random_range(-8000.0..8000.0)),
    };
    let tracks: Vec<Track> = keep
        .iter()
        .zip(&ids)
        .map(|(&i, &tid)| {
            let sp = &scene.specs[i];
            let [l, w, h] = sp.dims;
            let states = (0..steps)
                .map(|t| {
                    if !valid[i][t] {
                        return ObjectState { valid: Some(false), ..Default::default() };
                    }
                    let p = &poses[i][t];
                    let c = tf.apply(p.c);
                    let v = tf.vector(p.vel);
                    ObjectState {
                        center_x: Some(c.x),
                        center_y: Some(c.y),
                        center_z: Some(h / 2.0),
                        length: Some(l as f32),
                        width: Some(w as f32),
                        height: Some(h as f32),
                        heading: Some(tf.heading(wrap(p.h)) as f32),
                        velocity_x: Some(v.x as f32),
                        velocity_y: Some(v.y as f32),
                        valid: Some(true),
                    }
                })
                .collect();
            Track { id: Some(tid), object_type: Some(sp.kind.object_type() as i32), states }
        })
        .collect();
    let sdc_index = keep.iter().position(|&i| i == sdc).unwrap_or(0);
    // Tracks to predict: the staged agent first, then the nearest valid movers around the SDC.
    let cur = cfg.current_index;
    let sdc_at = poses[sdc][cur].c;
    let mut cand: Vec<(f64, usize)> = keep
        .iter()
        .enumerate()
        .filter(|&(_, &i)| {
            let fut = valid[i][cur + 1..].iter().filter(|&&v| v).count();
            i != sdc && !scene.specs[i].parked && valid[i][cur] && fut * 2 >= steps - cur - 1
        })
        .map(|(k, &i)| (poses[i][cur].c.distance(sdc_at), k))
        .collect();
    cand.sort_by(|a, b| a.0.total_cmp(&b.0));
    // WOMD always names someone to predict: keep the nearest one even beyond the radius.
    let nearest = cand.first().copied();
    cand.retain(|&(d, _)| d <= cfg.predict_radius);
    if cand.is_empty() {
        cand.extend(nearest);
    }
    let staged = scene.interaction.and_then(|s| keep.iter().position(|&i| i == s));
    let mut chosen: Vec<usize> =
        staged.filter(|k| cand.iter().any(|c| c.1 == *k)).into_iter().collect();
    for &(_, k) in &cand {
        if chosen.len() >= cfg.max_predict {
            break;
        }
        if !chosen.contains(&k) {
            chosen.push(k);
        }
    }
    let tracks_to_predict = chosen
        .iter()
        .map(|&k| RequiredPrediction {
            track_index: Some(k as i32),
            difficulty: Some(if Some(k) == staged {
                DifficultyLevel::Level2
            } else {
                DifficultyLevel::Level1
            } as i32),
        })
        .collect();
    let objects_of_interest = staged.map(|k| vec![ids[sdc_index], ids[k]]).unwrap_or_default();
    let warm = cfg.sim.warmup_steps;
    Scenario {
        timestamps_seconds: (0..steps).map(|t| t as f64 / 10.0 * (cfg.sim.dt / 0.1)).collect(),
        tracks,
        objects_of_interest,
        scenario_id: Some(id),
        sdc_track_index: Some(sdc_index as i32),
        dynamic_map_states: (0..steps)
            .map(|t| scene.map.lane_states((warm + t) as f64 * cfg.sim.dt, &tf))
            .collect(),
        map_features: scene.map.features(&tf),
        current_time_index: Some(cur as i32),
        tracks_to_predict,
    }
}

/// Agents to drop so that no two boxes ever overlap: of each overlapping pair, the less
/// important one (the SDC, then the staged agent, then vehicles are kept first; ties drop the
/// later agent).
fn prune_overlaps(scene: &Scene, poses: &[Vec<Pose>]) -> Vec<bool> {
    let n = scene.specs.len();
    let mut removed = vec![false; n];
    let rank = |i: usize| -> u8 {
        if i == scene.sdc {
            3
        } else if Some(i) == scene.interaction {
            2
        } else {
            u8::from(scene.specs[i].kind == Kind::Vehicle)
        }
    };
    // Bounds of each whole trajectory, so far-apart pairs cost one comparison.
    let bounds: Vec<(DVec2, DVec2)> = (0..n)
        .map(|i| {
            let [l, w, _] = scene.specs[i].dims;
            let r = DVec2::splat(0.5 * (l * l + w * w).sqrt());
            poses[i].iter().fold((DVec2::INFINITY, DVec2::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.c - r), hi.max(p.c + r))
            })
        })
        .collect();
    let obb = |i: usize, t: usize| Obb {
        c: poses[i][t].c,
        h: poses[i][t].h,
        l: scene.specs[i].dims[0],
        w: scene.specs[i].dims[1],
    };
    for i in 0..n {
        for j in i + 1..n {
            let (a, b) = (bounds[i], bounds[j]);
            if removed[i]
                || removed[j]
                || a.1.x < b.0.x
                || b.1.x < a.0.x
                || a.1.y < b.0.y
                || b.1.y < a.0.y
            {
                continue;
            }
            let steps =
                if scene.specs[i].parked && scene.specs[j].parked { 1 } else { poses[i].len() };
            if (0..steps).any(|t| obb(i, t).overlaps(&obb(j, t), PRUNE_SLACK)) {
                removed[if rank(i) > rank(j) {
                    j
                } else if rank(j) > rank(i) {
                    i
                } else {
                    j
                }] = true;
            }
        }
    }
    removed
}

/// True when the sight line `a`–`b` crosses one of the (convex) occluders.
fn blocked(occluders: &[[DVec2; 4]], a: DVec2, b: DVec2) -> bool {
    let cross = |o: DVec2, p: DVec2, q: DVec2| (p - o).perp_dot(q - o);
    occluders.iter().any(|poly| {
        (0..4).any(|k| {
            let (p, q) = (poly[k], poly[(k + 1) % 4]);
            let d1 = cross(p, q, a);
            let d2 = cross(p, q, b);
            let d3 = cross(a, b, p);
            let d4 = cross(a, b, q);
            d1 * d2 < 0.0 && d3 * d4 < 0.0
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sight_lines() {
        let wall = [[
            DVec2::new(1.0, -1.0),
            DVec2::new(2.0, -1.0),
            DVec2::new(2.0, 1.0),
            DVec2::new(1.0, 1.0),
        ]];
        assert!(blocked(&wall, DVec2::ZERO, DVec2::new(3.0, 0.0)));
        assert!(!blocked(&wall, DVec2::ZERO, DVec2::new(3.0, 3.0)));
        assert!(!blocked(&wall, DVec2::ZERO, DVec2::new(0.5, 0.0)));
    }
}

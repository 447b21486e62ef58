//! The logged future boxes of every other agent, for the box collision rule of Table I
//! (`collision_rate_box`: the ego box against every valid logged agent box, all classes, at
//! every 0.1 s step of the 5 s horizon).
//!
//! Kept: every track but the SDC with at least one valid state among the `F` future steps
//! whose centre lies within [`FutureBoxes::RANGE_M`] of the SDC's current position (a plan
//! cannot reach farther in 5 s) and whose size is finite and positive. Per agent its length
//! and width (at its first valid future step) and its class; per step its pose (x, y, heading
//! in the ego frame) and validity.
//!
//! Poses are quantised when the sample is built (x, y to 1/64 m, heading to 2π/65536), so the
//! cache stores them as i16 and reads back exactly the values the features produced.

use std::f64::consts::PI;

use super::frame::EgoFrame;
use crate::womd::proto::{Scenario, track::ObjectType};

/// Other agents' logged boxes over the future steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FutureBoxes {
    /// Future steps F (50).
    pub steps: usize,
    /// `[A][2]` length and width, m.
    pub size: Vec<[f32; 2]>,
    /// `[A]` class: 0 vehicle, 1 pedestrian, 2 cyclist, 3 other.
    pub class: Vec<u8>,
    /// `[A][F]` (x, y, heading) in the ego frame (m, m, rad), quantised; 0 where invalid.
    pub pose: Vec<[f32; 3]>,
    /// `[A][F]`, 1 where the logged state is valid.
    pub valid: Vec<u8>,
}

impl FutureBoxes {
    /// Agents farther than this from the SDC's current position at every future step are left
    /// out, metres (also keeps the quantised coordinates inside i16).
    pub const RANGE_M: f64 = 200.0;
    /// Position quantum, metres (1/64 m: exact in f32 and in i16 up to ±512 m).
    pub const POSITION_STEP_M: f32 = 1.0 / 64.0;
    /// Heading quantum, radians.
    pub const HEADING_STEP_RAD: f32 = (2.0 * PI / 65_536.0) as f32;

    /// Agents A.
    pub fn len(&self) -> usize {
        self.size.len()
    }

    /// True when no agent was kept.
    pub fn is_empty(&self) -> bool {
        self.size.is_empty()
    }

    /// Agent `a`'s pose at step `k`, if valid.
    pub fn at(&self, a: usize, k: usize) -> Option<[f32; 3]> {
        let i = a * self.steps + k;
        (self.valid.get(i) == Some(&1)).then(|| self.pose[i])
    }

    /// The i16 code of a quantised position.
    pub fn position_code(v: f32) -> i16 {
        (v / Self::POSITION_STEP_M).round().clamp(-32_768.0, 32_767.0) as i16
    }

    /// The i16 code of a quantised heading.
    pub fn heading_code(v: f32) -> i16 {
        (v / Self::HEADING_STEP_RAD).round().clamp(-32_768.0, 32_767.0) as i16
    }

    /// Position of an i16 code.
    pub fn position_of(code: i16) -> f32 {
        f32::from(code) * Self::POSITION_STEP_M
    }

    /// Heading of an i16 code.
    pub fn heading_of(code: i16) -> f32 {
        f32::from(code) * Self::HEADING_STEP_RAD
    }
}

fn class_slot(t: ObjectType) -> u8 {
    match t {
        ObjectType::TypeVehicle => 0,
        ObjectType::TypePedestrian => 1,
        ObjectType::TypeCyclist => 2,
        _ => 3,
    }
}

/// The future boxes of every agent but `sdc` over steps `anchor + 1 ..= anchor + f_n`.
pub fn future_boxes(
    scenario: &Scenario,
    frame: &EgoFrame,
    sdc: usize,
    anchor: usize,
    f_n: usize,
) -> FutureBoxes {
    let mut out = FutureBoxes { steps: f_n, ..FutureBoxes::default() };
    let quantise = |x: f64, y: f64, h: f64| {
        let (ex, ey) = frame.to_ego(x, y);
        let eh = frame.heading_to_ego(h);
        [
            FutureBoxes::position_of(FutureBoxes::position_code(ex as f32)),
            FutureBoxes::position_of(FutureBoxes::position_code(ey as f32)),
            FutureBoxes::heading_of(FutureBoxes::heading_code(eh as f32)),
        ]
    };
    for (i, track) in scenario.tracks.iter().enumerate() {
        if i == sdc {
            continue;
        }
        let mut pose = vec![[0.0f32; 3]; f_n];
        let mut valid = vec![0u8; f_n];
        let mut size = None;
        let mut near = false;
        for k in 0..f_n {
            let Some(s) = track.states.get(anchor + 1 + k).filter(|s| s.valid()) else {
                continue;
            };
            let (x, y, h) = (s.center_x(), s.center_y(), f64::from(s.heading()));
            if !(x.is_finite() && y.is_finite() && h.is_finite()) {
                continue;
            }
            let (ex, ey) = frame.to_ego(x, y);
            if ex.hypot(ey) > FutureBoxes::RANGE_M {
                continue;
            }
            near = true;
            size.get_or_insert([s.length(), s.width()]);
            pose[k] = quantise(x, y, h);
            valid[k] = 1;
        }
        let Some([l, w]) = size.filter(|_| near) else { continue };
        if !(l.is_finite() && w.is_finite() && l > 0.0 && w > 0.0) {
            continue;
        }
        out.size.push([l, w]);
        out.class.push(class_slot(track.object_type()));
        out.pose.extend(pose);
        out.valid.extend(valid);
    }
    out
}

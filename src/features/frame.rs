//! The ego frame: the SDC's pose at the anchor (current) step.
//!
//! Two views of the same frame:
//! - **ego metric frame** (vectors, plans, route): x forward, y left, metres, f64 arithmetic
//!   then stored as f32; headings relative to the SDC heading, wrapped to [-π, π).
//! - **Waymo grid frame** (rasters): what the official occupancy-flow renderer does, in f32:
//!   subtract the SDC's current (x, y), rotate by a = π/2 − yaw so the SDC faces "up", then
//!   col = round(x·ppm) + sdc_col, row = round(−y·ppm) + sdc_row (round half to even).
//!   In ego terms: row = sdc_row − round(x_ego·ppm), col = sdc_col − round(y_ego·ppm).

use crate::womd::proto::{ObjectState, Scenario};

use super::FeatureError;

/// Wraps an angle to [-π, π).
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r >= std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// The SDC pose at the anchor step, in world coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoFrame {
    /// World x of the SDC, m.
    pub x: f64,
    /// World y of the SDC, m.
    pub y: f64,
    /// World z of the SDC, m.
    pub z: f64,
    /// Heading, rad.
    pub heading: f64,
    /// The same pose cast to f32, as Waymo's renderer sees it (its inputs are float32).
    pub x32: f32,
    /// See `x32`.
    pub y32: f32,
    /// Grid rotation a = π/2 − yaw, f32.
    pub grid_angle: f32,
    /// cos(a), f32.
    pub grid_cos: f32,
    /// sin(a), f32.
    pub grid_sin: f32,
}

impl EgoFrame {
    /// The frame of a state (normally the SDC at the anchor step).
    pub fn from_state(s: &ObjectState) -> Self {
        let x32 = s.center_x() as f32;
        let y32 = s.center_y() as f32;
        // TF evaluates `math.pi / 2 - sdc_yaw` with a float32 tensor: the constant is cast first.
        let grid_angle = std::f32::consts::FRAC_PI_2 - s.heading();
        Self {
            x: s.center_x(),
            y: s.center_y(),
            z: s.center_z(),
            heading: f64::from(s.heading()),
            x32,
            y32,
            grid_angle,
            grid_cos: grid_angle.cos(),
            grid_sin: grid_angle.sin(),
        }
    }

    /// The SDC's frame at step `step`: errors when the SDC is missing or invalid there.
    pub fn of_scenario(scenario: &Scenario, step: usize) -> Result<Self, FeatureError> {
        let sdc = sdc_index(scenario)?;
        let st = scenario.tracks[sdc].states.get(step).ok_or(FeatureError::SdcInvalid(step))?;
        if !st.valid() {
            return Err(FeatureError::SdcInvalid(step));
        }
        Ok(Self::from_state(st))
    }

    /// World point → ego metric frame (x forward, y left), f64.
    pub fn to_ego(&self, wx: f64, wy: f64) -> (f64, f64) {
        let (s, c) = self.heading.sin_cos();
        let dx = wx - self.x;
        let dy = wy - self.y;
        (c * dx + s * dy, -s * dx + c * dy)
    }

    /// World vector (velocity) → ego frame.
    pub fn rotate_to_ego(&self, vx: f64, vy: f64) -> (f64, f64) {
        let (s, c) = self.heading.sin_cos();
        (c * vx + s * vy, -s * vx + c * vy)
    }

    /// World heading → ego frame, wrapped to [-π, π).
    pub fn heading_to_ego(&self, h: f64) -> f64 {
        wrap_angle(h - self.heading)
    }

    /// Ego frame point → world.
    pub fn to_world(&self, ex: f64, ey: f64) -> (f64, f64) {
        let (s, c) = self.heading.sin_cos();
        (self.x + c * ex - s * ey, self.y + s * ex + c * ey)
    }

    /// World point → Waymo grid frame (f32, metres, SDC at the origin facing +y), exactly as the
    /// official renderer computes it from float32 inputs.
    #[inline]
    pub fn to_grid_frame(&self, wx: f32, wy: f32) -> (f32, f32) {
        let x = wx - self.x32;
        let y = wy - self.y32;
        (x * self.grid_cos - y * self.grid_sin, x * self.grid_sin + y * self.grid_cos)
    }
}

/// Index of the SDC track, checked.
pub fn sdc_index(scenario: &Scenario) -> Result<usize, FeatureError> {
    let i = scenario.sdc_track_index;
    match i {
        Some(v) if v >= 0 && (v as usize) < scenario.tracks.len() => Ok(v as usize),
        _ => Err(FeatureError::NoSdc(i)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_frame_axes() {
        // SDC at (10, 5) heading +y (π/2): a point 2 m further along +y is 2 m ahead.
        let st = ObjectState {
            center_x: Some(10.0),
            center_y: Some(5.0),
            heading: Some(std::f32::consts::FRAC_PI_2),
            valid: Some(true),
            ..Default::default()
        };
        let f = EgoFrame::from_state(&st);
        let (x, y) = f.to_ego(10.0, 7.0);
        assert!((x - 2.0).abs() < 1e-6 && y.abs() < 1e-6);
        // A point at world -x (left of a car facing +y) has y_ego = +3.
        let (x, y) = f.to_ego(7.0, 5.0);
        assert!(x.abs() < 1e-6 && (y - 3.0).abs() < 1e-6);
        let (gx, gy) = f.to_grid_frame(7.0, 5.0);
        // Grid frame: left of the SDC is -x (towards column 0), ahead is +y.
        assert!((gx + 3.0).abs() < 1e-5 && gy.abs() < 1e-5);
        assert!((wrap_angle(3.5) - (3.5 - std::f64::consts::TAU)).abs() < 1e-12);
    }
}

//! Reference-line geometry: stations, tangents, normals and curvature of the ego's route, and
//! the Cartesian ↔ Frenet conversions used before and after the optimisation.
//!
//! Conventions (ego frame, x forward, y left): station i lies at arc length s_i = i·Δs from the
//! ego's projection onto the route, so the ego starts at s = 0; the normal n = (−t_y, t_x)
//! points left, so d > 0 is left of the route (as in the released code). Beyond the route's
//! ends the line continues straight along the end tangents, so a route shorter than
//! S·Δs (100 m by default) still gives S stations, and points behind the start project to s < 0.

use crate::shapes::N_STEPS;

/// Why a route cannot be turned into a reference line.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrenetError {
    /// Fewer than two distinct finite points.
    #[error("route needs at least two distinct finite points, got {0}")]
    Degenerate(usize),
}

/// A route resampled at constant arc-length spacing.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceLine {
    /// Station spacing Δs, metres.
    pub ds: f32,
    /// Station positions r_i (ego frame, metres).
    pub points: Vec<[f32; 2]>,
    /// Unit tangents t_i: [`station_tangent`] of the neighbouring stations.
    pub tangents: Vec<[f32; 2]>,
    /// The samples one station before the first and one after the last: the neighbours the
    /// end tangents are computed from (the GPU path uploads the points with these and
    /// computes the tangents on the device, `shaders/reference_line.wgsl`).
    pub ends: [[f32; 2]; 2],
}

/// The unit tangent at a station from its two neighbouring samples, `(next − prev) / |…|`, or
/// (1, 0) where they coincide. Mirrored in `shaders/reference_line.wgsl` (same f32 operations
/// in the same order).
#[inline]
pub fn station_tangent(prev: [f32; 2], next: [f32; 2]) -> [f32; 2] {
    let v = sub(next, prev);
    let n = dot(v, v).sqrt();
    if n > 0.0 { [v[0] / n, v[1] / n] } else { [1.0, 0.0] }
}

/// Half-window of the local search of [`ReferenceLine::project_plan`] around where a plan
/// step's length would put it, stations (1.2 m).
pub const LOCAL_WINDOW: usize = 12;

/// Half-window of [`ReferenceLine::curvature`], stations.
pub const CURV_WINDOW: usize = 5;

/// A point in Frenet coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrenetPoint {
    /// Arc length from the ego's projection, metres.
    pub s: f32,
    /// Signed lateral offset, metres (left positive).
    pub d: f32,
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn dot(a: [f32; 2], b: [f32; 2]) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}

impl ReferenceLine {
    /// Resamples `route` (a polyline in the ego frame) at `ds` metres into `n_stations` stations,
    /// starting at the projection of `origin` (the ego position) onto the polyline.
    pub fn from_polyline(
        route: &[[f32; 2]],
        origin: [f32; 2],
        n_stations: usize,
        ds: f32,
    ) -> Result<Self, FrenetError> {
        // Drop non-finite and repeated points: zero-length segments have no direction.
        let mut pts: Vec<[f32; 2]> = Vec::with_capacity(route.len());
        for p in route {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Err(FrenetError::Degenerate(0));
            }
            if pts.last().is_none_or(|q: &[f32; 2]| {
                let v = sub(*p, *q);
                dot(v, v) > 1e-12
            }) {
                pts.push(*p);
            }
        }
        if pts.len() < 2 || n_stations < 2 || ds.is_nan() || ds <= 0.0 {
            return Err(FrenetError::Degenerate(pts.len()));
        }
        // Cumulative arc length (f64: routes are long and the sums are reused 1000 times).
        let mut cum = Vec::with_capacity(pts.len());
        cum.push(0.0f64);
        for w in pts.windows(2) {
            let v = sub(w[1], w[0]);
            cum.push(cum[cum.len() - 1] + f64::from(dot(v, v)).sqrt());
        }
        let s_origin = project_polyline(&pts, &cum, origin);
        // The stations, and one more either end, lie at increasing arc lengths
        // s_origin + (j − 1)·Δs, so one cursor walks the segments (the end segments extended
        // straight): O(stations + points) instead of a search per point. Tangents are central
        // differences of the neighbouring stations, so the ends are not special.
        let mut seg = 0usize;
        // The current segment's start, direction and 1/length (f64), refreshed when the cursor
        // moves on: the samples are dense (20 per metre), the segments much longer.
        let segment = |k: usize| {
            let (a, b) = (pts[k], pts[k + 1]);
            let (ax, ay) = (f64::from(a[0]), f64::from(a[1]));
            let (dx, dy) = (f64::from(b[0] - a[0]), f64::from(b[1] - a[1]));
            (ax, ay, dx, dy, cum[k], 1.0 / (cum[k + 1] - cum[k]))
        };
        let mut cur = segment(0);
        let mut at = |arc: f64| -> [f32; 2] {
            if seg + 2 < pts.len() && cum[seg + 1] <= arc {
                while seg + 2 < pts.len() && cum[seg + 1] <= arc {
                    seg += 1;
                }
                cur = segment(seg);
            }
            let (ax, ay, dx, dy, c0, inv) = cur;
            let t = (arc - c0) * inv;
            [(ax + t * dx) as f32, (ay + t * dy) as f32]
        };
        let step = f64::from(ds);
        let samples: Vec<[f32; 2]> =
            (0..n_stations + 2).map(|j| at(s_origin + (j as f64 - 1.0) * step)).collect();
        let points: Vec<[f32; 2]> = samples[1..=n_stations].to_vec();
        let tangents: Vec<[f32; 2]> =
            samples.windows(3).map(|w| station_tangent(w[0], w[2])).collect();
        let ends = [samples[0], samples[n_stations + 1]];
        Ok(Self { ds, points, tangents, ends })
    }

    /// Signed curvature κ at station `i` (1/m, left turn positive), from the heading change
    /// over ±[`CURV_WINDOW`] stations (±0.5 m): a polyline coarser than Δs has
    /// piecewise-constant tangents, and a one-station difference would see its vertices as
    /// spikes. Computed on demand: only the poses of the 50 plan steps need it.
    pub fn curvature(&self, i: usize) -> f32 {
        let n = self.len();
        let a = i.saturating_sub(CURV_WINDOW).min(n - 1);
        let b = (i + CURV_WINDOW).min(n - 1);
        if a == b {
            return 0.0;
        }
        let (ta, tb) = (self.tangents[a], self.tangents[b]);
        let turn = (ta[0] * tb[1] - ta[1] * tb[0]).atan2(dot(ta, tb));
        turn / ((b - a) as f32 * self.ds)
    }

    /// Stations S.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Never true (a reference line has at least two stations); for clippy's `len` rule.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The S + 2 samples the line is made of: [`Self::ends`]`[0]`, the stations, `ends[1]`
    /// (what the GPU path uploads; the tangents follow from them).
    pub fn samples(&self) -> impl Iterator<Item = [f32; 2]> + '_ {
        std::iter::once(self.ends[0]).chain(self.points.iter().copied()).chain([self.ends[1]])
    }

    /// Per station (x, y, t_x, t_y): the layout of the `frenet_gather` geometry buffer.
    pub fn geometry(&self) -> impl Iterator<Item = [f32; 4]> + '_ {
        self.points.iter().zip(&self.tangents).map(|(p, t)| [p[0], p[1], t[0], t[1]])
    }

    /// Fractional station index of arc length `s` and the two stations around it (clamped).
    fn locate(&self, s: f32) -> (usize, f32) {
        let x = s / self.ds;
        let last = self.len() - 2;
        let i = if x <= 0.0 { 0 } else { (x.floor() as usize).min(last) };
        (i, x - i as f32)
    }

    /// Position, unit tangent and curvature at arc length `s` (linear between stations,
    /// straight extrapolation beyond the ends).
    pub fn frame_at(&self, s: f32) -> ([f32; 2], [f32; 2], f32) {
        let (i, f) = self.locate(s);
        let (p0, p1) = (self.points[i], self.points[i + 1]);
        let p = [p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1])];
        let fc = f.clamp(0.0, 1.0);
        let (t0, t1) = (self.tangents[i], self.tangents[i + 1]);
        let t = [t0[0] + fc * (t1[0] - t0[0]), t0[1] + fc * (t1[1] - t0[1])];
        let n = dot(t, t).sqrt().max(1e-12);
        let (k0, k1) = (self.curvature(i), self.curvature(i + 1));
        let k = k0 + fc * (k1 - k0);
        (p, [t[0] / n, t[1] / n], k)
    }

    /// Cartesian → Frenet: the nearest point of the station polyline (extended straight beyond
    /// the ends); d is signed by the left normal.
    pub fn project(&self, p: [f32; 2]) -> FrenetPoint {
        // Coarse pass over every COARSE-th station, then the exact segment search around the
        // best one. Exact unless the route comes back within ~COARSE·Δs of itself.
        const COARSE: usize = 8;
        let n = self.len();
        let mut best_i = 0;
        let mut best_d = f32::INFINITY;
        for i in (0..n).step_by(COARSE).chain(std::iter::once(n - 1)) {
            let e = sub(p, self.points[i]);
            let d2 = dot(e, e);
            if d2 < best_d {
                best_d = d2;
                best_i = i;
            }
        }
        let lo = best_i.saturating_sub(2 * COARSE);
        let hi = (best_i + 2 * COARSE).min(n - 1);
        self.project_range(p, lo, hi)
    }

    /// Nearest point over segments lo..hi (segment i joins stations i and i + 1).
    fn project_range(&self, p: [f32; 2], lo: usize, hi: usize) -> FrenetPoint {
        self.project_range_seg(p, lo, hi).0
    }

    /// [`Self::project_range`] and the segment of the nearest point.
    fn project_range_seg(&self, p: [f32; 2], lo: usize, hi: usize) -> (FrenetPoint, usize) {
        let n = self.len();
        let mut best = (f32::INFINITY, 0.0f32, 0.0f32, lo);
        for i in lo..hi.min(n - 1) {
            let a = self.points[i];
            let v = sub(self.points[i + 1], a);
            let w = sub(p, a);
            let len2 = dot(v, v).max(1e-12);
            let mut t = dot(w, v) / len2;
            if i > 0 {
                t = t.max(0.0);
            }
            if i < n - 2 {
                t = t.min(1.0);
            }
            let q = [a[0] + t * v[0], a[1] + t * v[1]];
            let e = sub(p, q);
            let dist2 = dot(e, e);
            if dist2 < best.0 {
                let cross = v[0] * w[1] - v[1] * w[0];
                let d = dist2.sqrt().copysign(cross);
                best = (dist2, (i as f32 + t) * self.ds, d, i);
            }
        }
        (FrenetPoint { s: best.1, d: best.2 }, best.3)
    }

    /// Frenet → Cartesian position r(s) + d·n(s).
    pub fn to_cartesian(&self, s: f32, d: f32) -> [f32; 2] {
        let (p, t, _) = self.frame_at(s);
        [p[0] - d * t[1], p[1] + d * t[0]]
    }

    /// Frenet state → pose (x, y, heading). Heading = route tangent + atan2(ḋ, ṡ·(1 − κd)):
    /// the exact kinematic relation, which reduces to the DESIGN.md atan(ḋ/ṡ) on straight routes.
    /// Below 0.1 m/s the direction is undefined and the route tangent alone is used.
    pub fn pose(&self, s: f32, d: f32, s_dot: f32, d_dot: f32) -> [f32; 3] {
        let (p, t, k) = self.frame_at(s);
        let base = t[1].atan2(t[0]);
        let along = s_dot * (1.0 - k * d);
        let rel = if along.hypot(d_dot) < 0.1 { 0.0 } else { d_dot.atan2(along.max(0.0)) };
        [p[0] - d * t[1], p[1] + d * t[0], wrap_angle(base + rel)]
    }

    /// Frenet states (s, d, ṡ, ḋ) of the current ego pose: position (0, 0), heading 0 in the ego
    /// frame, moving at `speed` with acceleration `accel` along its heading. Returns
    /// (s0, d0, ṡ, ḋ, s̈).
    pub fn ego_state(&self, speed: f32, accel: f32) -> (f32, f32, f32, f32, f32) {
        let fp = self.project([0.0, 0.0]);
        let (_, t, k) = self.frame_at(fp.s);
        // Ego heading is 0 in its own frame, so the relative angle is −(route heading).
        let rel = -t[1].atan2(t[0]);
        let scale = 1.0 / (1.0 - k * fp.d).max(0.1);
        (fp.s, fp.d, speed * rel.cos() * scale, speed * rel.sin(), accel * rel.cos() * scale)
    }

    /// Projects the 50 plan points; returns (ŝ_k, d̂_k). Consecutive plan points are close
    /// along the route, so each point is first searched within ±[`LOCAL_WINDOW`] stations of
    /// where the previous projection plus the step's length puts it (never starting past the
    /// previous projection); only when the nearest segment lies at the window's edge (the
    /// point may be nearer elsewhere) does the global search of [`Self::project`] run.
    pub fn project_plan(&self, plan: &[[f32; 3]; N_STEPS]) -> [[f32; 2]; N_STEPS] {
        let mut out = [[0.0; 2]; N_STEPS];
        let mut hint: Option<usize> = None;
        let mut prev = [0.0f32, 0.0];
        for (o, p) in out.iter_mut().zip(plan) {
            let q = [p[0], p[1]];
            let local = hint.and_then(|h| {
                // Centred where the step's length along the route would put it.
                let step = sub(q, prev);
                let guess = h + (dot(step, step).sqrt() / self.ds) as usize;
                let lo = guess.saturating_sub(LOCAL_WINDOW).min(h);
                let hi = (guess + LOCAL_WINDOW).min(self.len() - 1);
                let (fp, seg) = self.project_range_seg(q, lo, hi);
                (seg > lo && seg + 1 < hi).then_some((fp, seg))
            });
            let (fp, seg) = local.unwrap_or_else(|| {
                let fp = self.project(q);
                (fp, (fp.s / self.ds).floor().clamp(0.0, (self.len() - 1) as f32) as usize)
            });
            hint = Some(seg);
            prev = q;
            *o = [fp.s, fp.d];
        }
        out
    }
}

/// Arc length of the nearest point of a polyline with cumulative lengths `cum` (end segments
/// extended straight).
fn project_polyline(pts: &[[f32; 2]], cum: &[f64], p: [f32; 2]) -> f64 {
    let n = pts.len();
    let mut best = (f32::INFINITY, 0.0f64);
    for i in 0..n - 1 {
        let a = pts[i];
        let v = sub(pts[i + 1], a);
        let w = sub(p, a);
        let mut t = dot(w, v) / dot(v, v);
        if i > 0 {
            t = t.max(0.0);
        }
        if i < n - 2 {
            t = t.min(1.0);
        }
        let e = sub(p, [a[0] + t * v[0], a[1] + t * v[1]]);
        let dist2 = dot(e, e);
        if dist2 < best.0 {
            best = (dist2, cum[i] + f64::from(t) * (cum[i + 1] - cum[i]));
        }
    }
    best.1
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut x = (a + std::f32::consts::PI).rem_euclid(two_pi) - std::f32::consts::PI;
    if x <= -std::f32::consts::PI {
        x += two_pi;
    }
    x
}

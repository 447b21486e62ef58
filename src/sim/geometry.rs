//! Plane geometry of the simulator: arc-length polylines (agent paths, the ego's plan, the
//! route), projection onto them, segment intersection and angle helpers. Everything is f64 in
//! a scene-local frame (world coordinates minus the SDC's start position), so that f32 boxes
//! ([`crate::metrics::planning::Box2`]) stay precise.

/// A polyline parametrised by arc length. Zero-length segments are allowed (a logged agent
/// that stands still repeats its position): they have no direction and are skipped by
/// projection.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Polyline {
    /// Vertices.
    pub pts: Vec<[f64; 2]>,
    /// Cumulative arc length at each vertex (0 at the first).
    pub s: Vec<f64>,
}

/// Where a point projects onto a polyline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Arc length of the nearest point.
    pub s: f64,
    /// Distance to it.
    pub distance: f64,
}

impl Polyline {
    /// The polyline through `pts`.
    pub fn new(pts: Vec<[f64; 2]>) -> Self {
        let mut s = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        for (i, p) in pts.iter().enumerate() {
            if i > 0 {
                acc += dist(pts[i - 1], *p);
            }
            s.push(acc);
        }
        Self { pts, s }
    }

    /// Total length, m.
    pub fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Unit direction of the first segment with length (from the start, or from the end when
    /// `from_end`); (1, 0) when every segment is degenerate.
    fn end_direction(&self, from_end: bool) -> [f64; 2] {
        let n = self.pts.len();
        let pick = |i: usize| {
            let d = sub(self.pts[i + 1], self.pts[i]);
            let l = norm(d);
            (l > 1e-9).then(|| [d[0] / l, d[1] / l])
        };
        let found = if from_end {
            (0..n.saturating_sub(1)).rev().find_map(pick)
        } else {
            (0..n.saturating_sub(1)).find_map(pick)
        };
        found.unwrap_or([1.0, 0.0])
    }

    /// Index i of the segment [i, i+1] holding arc length `s` (clamped to the ends): the last
    /// segment whose start is at or before `s`, so a vertex's own arc length maps to the
    /// segment that starts there.
    pub fn segment_at(&self, s: f64) -> usize {
        let n = self.pts.len();
        if n < 2 {
            return 0;
        }
        let i = self.s.partition_point(|&v| v <= s);
        i.saturating_sub(1).min(n - 2)
    }

    /// Point and unit tangent at arc length `s`; before the start and past the end the line
    /// continues straight along its end directions.
    pub fn at(&self, s: f64) -> ([f64; 2], [f64; 2]) {
        let n = self.pts.len();
        if n == 0 {
            return ([0.0, 0.0], [1.0, 0.0]);
        }
        if n == 1 || s <= 0.0 {
            let d = self.end_direction(false);
            return (add(self.pts[0], scale(d, s.min(0.0))), d);
        }
        let len = self.length();
        if s >= len {
            let d = self.end_direction(true);
            return (add(self.pts[n - 1], scale(d, s - len)), d);
        }
        let i = self.segment_at(s);
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let l = self.s[i + 1] - self.s[i];
        if l <= 1e-12 {
            return (a, self.end_direction(false));
        }
        let t = (s - self.s[i]) / l;
        let d = sub(b, a);
        ([a[0] + t * d[0], a[1] + t * d[1]], [d[0] / l, d[1] / l])
    }

    /// Nearest point to `p` over the segments that overlap the arc-length window
    /// `[lo, hi]` (all of them when `window` is None); None for a polyline without length.
    /// Ties go to the earlier segment.
    pub fn project(&self, p: [f64; 2], window: Option<(f64, f64)>) -> Option<Projection> {
        let n = self.pts.len();
        if n == 1 {
            return Some(Projection { s: 0.0, distance: dist(p, self.pts[0]) });
        }
        let mut best: Option<Projection> = None;
        for i in 0..n.saturating_sub(1) {
            if let Some((lo, hi)) = window
                && (self.s[i + 1] < lo || self.s[i] > hi)
            {
                continue;
            }
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let d = sub(b, a);
            let l2 = d[0] * d[0] + d[1] * d[1];
            let t = if l2 <= 1e-24 {
                0.0
            } else {
                (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / l2).clamp(0.0, 1.0)
            };
            let q = [a[0] + t * d[0], a[1] + t * d[1]];
            let dd = dist(p, q);
            if best.is_none_or(|b| dd < b.distance) {
                best = Some(Projection { s: self.s[i] + t * l2.sqrt(), distance: dd });
            }
        }
        best
    }

    /// Distance from `p` to the nearest point of the polyline (∞ when empty).
    pub fn distance(&self, p: [f64; 2]) -> f64 {
        self.project(p, None).map_or(f64::INFINITY, |q| q.distance)
    }
}

/// a − b.
pub fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

/// a + b.
pub fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}

/// k·a.
pub fn scale(a: [f64; 2], k: f64) -> [f64; 2] {
    [a[0] * k, a[1] * k]
}

/// |a|.
pub fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}

/// |a − b|.
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    norm(sub(a, b))
}

/// a × b (z of the 3-D cross product).
pub fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Angle in (−π, π].
pub fn wrap(a: f64) -> f64 {
    crate::features::frame::wrap_angle(a)
}

/// The angle a + t·(b − a) along the shorter way round.
pub fn lerp_angle(a: f64, b: f64, t: f64) -> f64 {
    wrap(a + t * wrap(b - a))
}

/// Whether segments [a, b] and [c, d] share a point (touching and collinear overlap count).
pub fn segments_intersect(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> bool {
    let o = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| cross(sub(q, p), sub(r, p));
    let on = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
        r[0] >= p[0].min(q[0])
            && r[0] <= p[0].max(q[0])
            && r[1] >= p[1].min(q[1])
            && r[1] <= p[1].max(q[1])
    };
    let (d1, d2, d3, d4) = (o(c, d, a), o(c, d, b), o(a, b, c), o(a, b, d));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on(c, d, a))
        || (d2 == 0.0 && on(c, d, b))
        || (d3 == 0.0 && on(a, b, c))
        || (d4 == 0.0 && on(a, b, d))
}

/// Corners of the box of `length` × `width` centred at `c` with `heading`, counter-clockwise
/// from front-left.
pub fn box_corners(c: [f64; 2], heading: f64, length: f64, width: f64) -> [[f64; 2]; 4] {
    let (s, co) = heading.sin_cos();
    let (l, w) = (0.5 * length, 0.5 * width);
    [[l, w], [-l, w], [-l, -w], [l, -w]]
        .map(|[a, b]| [c[0] + a * co - b * s, c[1] + a * s + b * co])
}

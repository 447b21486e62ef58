//! Plane geometry for the generator, in f64: arc-length parametrised polylines ([`Path`]),
//! curve builders (arcs, offsets, Hermite blends) and the separating-axis box test.

use glam::DVec2;

/// Unit vector at angle `h` (rad, CCW from +x).
pub fn dir(h: f64) -> DVec2 {
    DVec2::new(h.cos(), h.sin())
}

/// Left normal of a direction.
pub fn left(v: DVec2) -> DVec2 {
    DVec2::new(-v.y, v.x)
}

/// Wraps an angle to [-π, π).
pub fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut x = (a + std::f64::consts::PI) % t;
    if x < 0.0 {
        x += t;
    }
    x - std::f64::consts::PI
}

/// A polyline parametrised by arc length. Headings are stored per vertex (unwrapped, averaged
/// over the two adjacent segments) and interpolated, so a pose moving along a sampled curve
/// turns smoothly instead of jumping at every vertex. Beyond either end the path continues
/// straight along its end tangent, so an agent that drives off its route never fails.
#[derive(Clone, Debug)]
pub struct Path {
    pts: Vec<DVec2>,
    s: Vec<f64>,
    hd: Vec<f64>,
    /// Bounding boxes of runs of `CHUNK` segments, for [`Path::project_near`].
    boxes: Vec<(DVec2, DVec2)>,
}

/// Segments per bounding box.
const CHUNK: usize = 8;

fn chunk_boxes(pts: &[DVec2]) -> Vec<(DVec2, DVec2)> {
    let segs = pts.len().saturating_sub(1);
    (0..segs.div_ceil(CHUNK))
        .map(|c| {
            let run = &pts[c * CHUNK..(c * CHUNK + CHUNK + 1).min(pts.len())];
            run.iter()
                .fold((DVec2::INFINITY, DVec2::NEG_INFINITY), |(lo, hi), &p| (lo.min(p), hi.max(p)))
        })
        .collect()
}

impl Path {
    /// Builds a path; consecutive duplicate points are dropped. Fewer than two distinct points
    /// give a degenerate path facing +x.
    pub fn new(points: &[DVec2]) -> Self {
        let mut pts: Vec<DVec2> = Vec::with_capacity(points.len());
        for &p in points {
            if pts.last().is_none_or(|q: &DVec2| q.distance_squared(p) > 1e-12) {
                pts.push(p);
            }
        }
        if pts.len() == 1 {
            let p = pts[0];
            pts.push(p + DVec2::X * 1e-3);
        }
        if pts.is_empty() {
            pts = vec![DVec2::ZERO, DVec2::X * 1e-3];
        }
        let mut s = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        s.push(0.0);
        for w in pts.windows(2) {
            acc += w[0].distance(w[1]);
            s.push(acc);
        }
        let seg: Vec<f64> = pts.windows(2).map(|w| (w[1] - w[0]).to_angle()).collect();
        let mut hd = Vec::with_capacity(pts.len());
        hd.push(seg[0]);
        for i in 1..pts.len() {
            let a = seg[i - 1];
            let b = if i < seg.len() { seg[i] } else { a };
            let prev = hd[i - 1];
            let a = prev + wrap(a - prev);
            hd.push(a + 0.5 * wrap(b - a));
        }
        let boxes = chunk_boxes(&pts);
        Self { pts, s, hd, boxes }
    }

    /// Joins paths end to start (each starting where the previous one ends, as lanes linked in
    /// the lane graph do), reusing their arc lengths and headings instead of recomputing them.
    pub fn concat(parts: &[&Path]) -> Self {
        let mut out = Path { pts: Vec::new(), s: Vec::new(), hd: Vec::new(), boxes: Vec::new() };
        for p in parts {
            let skip = usize::from(!out.pts.is_empty());
            let s_off = out.s.last().copied().unwrap_or(0.0) - if skip == 1 { p.s[0] } else { 0.0 };
            // Keep headings continuous across the joint (each part is unwrapped on its own).
            let h_off = match out.hd.last() {
                Some(&h) => h + wrap(p.hd[0] - h) - p.hd[0],
                None => 0.0,
            };
            out.pts.extend_from_slice(&p.pts[skip..]);
            out.s.extend(p.s[skip..].iter().map(|x| x + s_off));
            out.hd.extend(p.hd[skip..].iter().map(|h| h + h_off));
        }
        if out.pts.len() < 2 {
            return Path::new(&out.pts);
        }
        out.boxes = chunk_boxes(&out.pts);
        out
    }

    /// Total length, m.
    pub fn length(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    /// The vertices.
    pub fn points(&self) -> &[DVec2] {
        &self.pts
    }

    /// Index of the segment containing `s` (clamped to the first / last segment).
    fn seg(&self, s: f64) -> usize {
        let i = self.s.partition_point(|&x| x <= s);
        i.saturating_sub(1).min(self.pts.len() - 2)
    }

    /// Position and heading at arc length `s` (extrapolated straight beyond the ends).
    pub fn pose(&self, s: f64) -> (DVec2, f64) {
        let i = self.seg(s);
        let (s0, s1) = (self.s[i], self.s[i + 1]);
        let u = (s - s0) / (s1 - s0).max(1e-9);
        if s < 0.0 {
            let h = self.hd[0];
            return (self.pts[0] + dir(h) * s, h);
        }
        if s > self.length() {
            let n = self.pts.len() - 1;
            let h = self.hd[n];
            return (self.pts[n] + dir(h) * (s - self.length()), h);
        }
        let p = self.pts[i].lerp(self.pts[i + 1], u);
        (p, self.hd[i] + (self.hd[i + 1] - self.hd[i]) * u)
    }

    /// Unsigned curvature at s = 0, 1, …, n−1 m, from the heading change over ±1.5 m, by
    /// one linear walk along the vertices (no searches); equals [`Path::curvature`] there.
    pub fn curvature_profile(&self, n: usize) -> Vec<f64> {
        let mut k = 0;
        let mut heading_at = |s: f64| {
            let s = s.clamp(0.0, self.length());
            while k + 2 < self.pts.len() && self.s[k + 1] <= s {
                k += 1;
            }
            let u = ((s - self.s[k]) / (self.s[k + 1] - self.s[k]).max(1e-9)).clamp(0.0, 1.0);
            self.hd[k] + (self.hd[k + 1] - self.hd[k]) * u
        };
        // hs[i] is the heading at i − 1.5 m; the curvature at i m uses hs[i] and hs[i + 3].
        let hs: Vec<f64> = (0..n + 3).map(|i| heading_at(i as f64 - 1.5)).collect();
        (0..n).map(|i| (hs[i + 3] - hs[i]).abs() / 3.0).collect()
    }

    /// Unsigned curvature around `s`, 1/m, from the heading change over ±1.5 m.
    pub fn curvature(&self, s: f64) -> f64 {
        let (_, a) = self.pose(s - 1.5);
        let (_, b) = self.pose(s + 1.5);
        (b - a).abs() / 3.0
    }

    /// Like [`Path::project`] but only onto segments within `reach` of `p` (no extension past
    /// the ends): `None` when the path between `s_lo` and `s_hi` never comes that close. Whole
    /// runs of segments are skipped by their bounding boxes, so far-away points cost little.
    pub fn project_near(&self, p: DVec2, s_lo: f64, s_hi: f64, reach: f64) -> Option<(f64, f64)> {
        let lo = self.seg(s_lo.max(0.0));
        let hi = self.seg(s_hi.min(self.length()));
        let r2 = reach * reach;
        let mut best: Option<(f64, usize, f64)> = None;
        for c in lo / CHUNK..=hi / CHUNK {
            let (bmin, bmax) = self.boxes[c];
            let d = (bmin - p).max(p - bmax).max(DVec2::ZERO);
            if d.length_squared() > r2 {
                continue;
            }
            for i in (c * CHUNK).max(lo)..=(c * CHUNK + CHUNK - 1).min(hi) {
                let a = self.pts[i];
                let ab = self.pts[i + 1] - a;
                let u = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
                let d2 = (a + ab * u).distance_squared(p);
                if d2 <= r2 && best.is_none_or(|b| d2 < b.0) {
                    best = Some((d2, i, u));
                }
            }
        }
        best.map(|(d2, i, u)| {
            let ab = self.pts[i + 1] - self.pts[i];
            let side = ab.perp_dot(p - self.pts[i]).signum();
            (self.s[i] + u * ab.length(), side * d2.sqrt())
        })
    }

    /// Closest point to `p` among the segments overlapping `[s_lo, s_hi]`: `(s, d)` with `d`
    /// the signed lateral offset (left positive). Points before the start or past the end
    /// project onto the straight extensions.
    pub fn project(&self, p: DVec2, s_lo: f64, s_hi: f64) -> (f64, f64) {
        let mut lo = self.seg(s_lo.max(0.0));
        let mut hi = self.seg(s_hi.min(self.length()));
        // Coarse pass over every 8th vertex (4 m at WOMD's 0.5 m sampling), then an exact
        // pass around the best one: lanes curve gently on that scale, and this is the
        // simulator's hot loop.
        const STRIDE: usize = 8;
        if hi - lo > 2 * STRIDE {
            let mut best_k = lo;
            let mut best_d = f64::INFINITY;
            let mut k = lo;
            while k <= hi + 1 {
                let d = self.pts[k].distance_squared(p);
                if d < best_d {
                    best_d = d;
                    best_k = k;
                }
                k += STRIDE;
            }
            let d = self.pts[hi + 1].distance_squared(p);
            if d < best_d {
                best_k = hi + 1;
            }
            lo = best_k.saturating_sub(STRIDE + 1).max(lo);
            hi = (best_k + STRIDE).min(hi);
        }
        let mut best = (f64::INFINITY, 0.0, 0.0);
        for i in lo..=hi {
            let a = self.pts[i];
            let ab = self.pts[i + 1] - a;
            let len2 = ab.length_squared().max(1e-12);
            let mut u = (p - a).dot(ab) / len2;
            let first = i == 0;
            let last = i + 2 == self.pts.len();
            // Only the first / last segment extends beyond its end points.
            if !(first && u < 0.0 || last && u > 1.0) {
                u = u.clamp(0.0, 1.0);
            }
            let q = a + ab * u;
            let d2 = q.distance_squared(p);
            if d2 < best.0 {
                let len = len2.sqrt();
                let side = ab.perp_dot(p - a).signum();
                best = (d2, self.s[i] + u * len, side * d2.sqrt());
            }
        }
        (best.1, best.2)
    }
}

/// Samples a chain of constant-curvature pieces `(length, curvature)` from `start` heading
/// `h`, a point every `step` metres (and at each piece's end).
pub fn arcs(start: DVec2, h: f64, pieces: &[(f64, f64)], step: f64) -> Vec<DVec2> {
    let mut out = vec![start];
    let (mut p, mut h) = (start, h);
    for &(len, k) in pieces {
        let n = (len / step).ceil().max(1.0) as usize;
        let ds = len / n as f64;
        for _ in 0..n {
            // Exact circular-arc step, so long chains do not drift.
            let (np, nh) = if k.abs() < 1e-9 {
                (p + dir(h) * ds, h)
            } else {
                let nh = h + k * ds;
                (p + (left(dir(h)) - left(dir(nh))) / k, nh)
            };
            p = np;
            h = nh;
            out.push(p);
        }
    }
    out
}

/// Offsets a polyline sideways by `d` (left positive) along its vertex normals.
pub fn offset(pts: &[DVec2], d: f64) -> Vec<DVec2> {
    let path = Path::new(pts);
    path.pts.iter().zip(&path.hd).map(|(&p, &h)| p + left(dir(h)) * d).collect()
}

/// Resamples a polyline every `step` metres (keeping both ends).
pub fn resample(pts: &[DVec2], step: f64) -> Vec<DVec2> {
    let path = Path::new(pts);
    let n = (path.length() / step).ceil().max(1.0) as usize;
    (0..=n).map(|i| path.pose(path.length() * i as f64 / n as f64).0).collect()
}

/// A cubic Hermite curve from `p0` (heading `h0`) to `p1` (heading `h1`) resampled every
/// `step` metres; the tangent length is `0.55·|p1 − p0|` for turns (close to a circular quarter
/// turn) and a third of it for straight connections.
pub fn hermite(p0: DVec2, h0: f64, p1: DVec2, h1: f64, step: f64) -> Vec<DVec2> {
    // A third of the chord gives a uniformly parametrised straight line when the headings agree.
    let k = if wrap(h1 - h0).abs() < 0.1 { 1.0 / 3.0 } else { 0.55 };
    let m = k * p0.distance(p1);
    let (t0, t1) = (dir(h0) * m, dir(h1) * m);
    let dense: Vec<DVec2> = (0..=200)
        .map(|i| {
            let u = i as f64 / 200.0;
            let (u2, u3) = (u * u, u * u * u);
            p0 * (2.0 * u3 - 3.0 * u2 + 1.0)
                + t0 * (u3 - 2.0 * u2 + u)
                + p1 * (-2.0 * u3 + 3.0 * u2)
                + t1 * (u3 - u2)
        })
        .collect();
    resample(&dense, step)
}

/// An oriented box: centre, heading, full length and width.
#[derive(Clone, Copy, Debug)]
pub struct Obb {
    /// Centre.
    pub c: DVec2,
    /// Heading, rad.
    pub h: f64,
    /// Full length, m.
    pub l: f64,
    /// Full width, m.
    pub w: f64,
}

impl Obb {
    /// The four corners, counter-clockwise from front-left.
    pub fn corners(&self) -> [DVec2; 4] {
        let f = dir(self.h) * (self.l / 2.0);
        let s = left(dir(self.h)) * (self.w / 2.0);
        [self.c + f + s, self.c - f + s, self.c - f - s, self.c + f - s]
    }

    /// True when the boxes overlap by more than `slack` metres on every separating axis.
    pub fn overlaps(&self, o: &Obb, slack: f64) -> bool {
        let r = 0.5 * ((self.l * self.l + self.w * self.w).sqrt() + (o.l * o.l + o.w * o.w).sqrt());
        if self.c.distance_squared(o.c) > r * r {
            return false;
        }
        let (a, b) = (self.corners(), o.corners());
        for axis in [dir(self.h), left(dir(self.h)), dir(o.h), left(dir(o.h))] {
            let pa = a.map(|p| p.dot(axis));
            let pb = b.map(|p| p.dot(axis));
            let (amin, amax) = (
                pa.iter().copied().fold(f64::INFINITY, f64::min),
                pa.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            );
            let (bmin, bmax) = (
                pb.iter().copied().fold(f64::INFINITY, f64::min),
                pb.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            );
            if amax <= bmin + slack || bmax <= amin + slack {
                return false;
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quarter_circle_length_and_end() {
        // A quarter circle of radius 10 from the origin heading +x ends at (10, 10), length 5π.
        let pts = arcs(DVec2::ZERO, 0.0, &[(5.0 * std::f64::consts::PI, 0.1)], 0.5);
        let end = pts[pts.len() - 1];
        assert!((end - DVec2::new(10.0, 10.0)).length() < 1e-9);
        let p = Path::new(&pts);
        assert!((p.length() - 5.0 * std::f64::consts::PI).abs() < 0.01);
        assert!((p.curvature(7.0) - 0.1).abs() < 0.005);
        // Two halves joined again give the same poses.
        let (a, b) = (Path::new(&pts[..20]), Path::new(&pts[19..]));
        let j = Path::concat(&[&a, &b]);
        for s in [1.0, 9.3, 9.6, 14.0] {
            let (x, hx) = j.pose(s);
            let (y, hy) = p.pose(s);
            assert!(x.distance(y) < 1e-9 && (hx - hy).abs() < 0.03, "{s}");
        }
        let prof = p.curvature_profile(20);
        for s in [2usize, 7, 12] {
            assert!(
                (prof[s] - p.curvature(s as f64)).abs() < 1e-9,
                "{s}: {} vs {}",
                prof[s],
                p.curvature(s as f64)
            );
        }
    }

    #[test]
    fn projection_signed() {
        let p = Path::new(&[DVec2::ZERO, DVec2::new(10.0, 0.0)]);
        let (s, d) = p.project(DVec2::new(4.0, 2.0), 0.0, 10.0);
        assert!((s - 4.0).abs() < 1e-12 && (d - 2.0).abs() < 1e-12);
        let (s, d) = p.project(DVec2::new(13.0, -1.0), 0.0, 10.0);
        assert!((s - 13.0).abs() < 1e-12 && (d + 1.0).abs() < 1e-12);
        // The near projection agrees within reach and declines beyond it.
        let q = Path::new(&arcs(DVec2::ZERO, 0.0, &[(40.0, 0.05)], 0.5));
        for (x, y) in [(5.0, 1.0), (20.0, 8.0), (25.0, 12.0)] {
            let pt = DVec2::new(x, y);
            let (s1, d1) = q.project(pt, 0.0, 40.0);
            let near = q.project_near(pt, 0.0, 40.0, d1.abs() + 0.1);
            assert!(
                near.is_some_and(|(s2, d2)| (s1 - s2).abs() < 1e-9 && (d1 - d2).abs() < 1e-9),
                "{x},{y}"
            );
            assert!(q.project_near(pt, 0.0, 40.0, d1.abs() - 0.1).is_none());
        }
    }

    #[test]
    fn boxes() {
        let a = Obb { c: DVec2::ZERO, h: 0.0, l: 4.0, w: 2.0 };
        // Touching end to end (gap 0) is not an overlap; 0.1 m of penetration is.
        assert!(!a.overlaps(&Obb { c: DVec2::new(4.0, 0.0), ..a }, 1e-3));
        assert!(a.overlaps(&Obb { c: DVec2::new(3.9, 0.0), ..a }, 1e-3));
        // A 3 m square turned 45° touches `a` when its centre is 2 + 1.5·√2 ahead.
        let b = Obb {
            c: DVec2::new(2.0 + 1.5 * 2f64.sqrt() + 0.05, 0.0),
            h: std::f64::consts::FRAC_PI_4,
            l: 3.0,
            w: 3.0,
        };
        assert!(!a.overlaps(&b, 0.0));
        assert!(a.overlaps(&Obb { c: b.c - DVec2::X * 0.2, ..b }, 0.0));
    }
}

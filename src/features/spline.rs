//! Natural cubic spline through 2-D points, parametrised by cumulative chord length (as the
//! published `cubic_spline_planner`), sampled at fixed spacing with heading and curvature.

/// One natural cubic spline y(s) through (s_i, y_i).
#[derive(Clone, Debug)]
struct Spline1 {
    s: Vec<f64>,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
}

impl Spline1 {
    /// Needs strictly increasing `s` and at least 2 points.
    fn new(s: &[f64], y: &[f64]) -> Self {
        let n = s.len();
        let h: Vec<f64> = s.windows(2).map(|w| w[1] - w[0]).collect();
        // Tridiagonal system for the second-derivative coefficients c (natural ends: c = 0).
        let mut c = vec![0.0; n];
        if n > 2 {
            let m = n - 2;
            let mut diag = vec![0.0; m];
            let mut rhs = vec![0.0; m];
            for i in 0..m {
                diag[i] = 2.0 * (h[i] + h[i + 1]);
                rhs[i] = 3.0 * ((y[i + 2] - y[i + 1]) / h[i + 1] - (y[i + 1] - y[i]) / h[i]);
            }
            // Thomas algorithm; off-diagonals are h[i+1].
            for i in 1..m {
                let w = h[i] / diag[i - 1];
                diag[i] -= w * h[i];
                rhs[i] -= w * rhs[i - 1];
            }
            for i in (0..m).rev() {
                let upper = if i + 1 < m { h[i + 1] * c[i + 2] } else { 0.0 };
                c[i + 1] = (rhs[i] - upper) / diag[i];
            }
        }
        let mut b = vec![0.0; n - 1];
        let mut d = vec![0.0; n - 1];
        for i in 0..n - 1 {
            d[i] = (c[i + 1] - c[i]) / (3.0 * h[i]);
            b[i] = (y[i + 1] - y[i]) / h[i] - h[i] * (c[i + 1] + 2.0 * c[i]) / 3.0;
        }
        Self { s: s.to_vec(), a: y.to_vec(), b, c, d }
    }

    fn seg(&self, t: f64) -> (usize, f64) {
        let n = self.s.len();
        let i = match self.s.binary_search_by(|v| v.total_cmp(&t)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        };
        (i, t - self.s[i])
    }

    /// Value, first and second derivative at t (clamped to the knot range).
    fn eval(&self, t: f64) -> (f64, f64, f64) {
        let (i, dt) = self.seg(t);
        let (a, b, c, d) = (self.a[i], self.b[i], self.c[i], self.d[i]);
        (
            a + b * dt + c * dt * dt + d * dt * dt * dt,
            b + 2.0 * c * dt + 3.0 * d * dt * dt,
            2.0 * c + 6.0 * d * dt,
        )
    }
}

/// A 2-D spline x(s), y(s).
#[derive(Clone, Debug)]
pub struct Spline2 {
    sx: Spline1,
    sy: Spline1,
    /// Knot parameters (cumulative chord length), m.
    pub knots: Vec<f64>,
}

/// One sample of the spline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SplinePoint {
    /// Parameter, m.
    pub s: f64,
    /// Position, m.
    pub x: f64,
    /// Position, m.
    pub y: f64,
    /// Tangent heading, rad.
    pub yaw: f64,
    /// Signed curvature, 1/m.
    pub curvature: f64,
}

impl Spline2 {
    /// Through `pts`; points closer than 1e-3 m to their predecessor are dropped. None when
    /// fewer than 2 distinct points remain.
    pub fn new(pts: &[(f64, f64)]) -> Option<Self> {
        let mut p: Vec<(f64, f64)> = Vec::with_capacity(pts.len());
        for &q in pts {
            if p.last().is_none_or(|l: &(f64, f64)| (l.0 - q.0).hypot(l.1 - q.1) > 1e-3) {
                p.push(q);
            }
        }
        if p.len() < 2 {
            return None;
        }
        let mut s = vec![0.0];
        for w in p.windows(2) {
            let last = *s.last().unwrap_or(&0.0);
            s.push(last + (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1));
        }
        let xs: Vec<f64> = p.iter().map(|q| q.0).collect();
        let ys: Vec<f64> = p.iter().map(|q| q.1).collect();
        Some(Self { sx: Spline1::new(&s, &xs), sy: Spline1::new(&s, &ys), knots: s })
    }

    /// Total parameter length, m.
    pub fn length(&self) -> f64 {
        *self.knots.last().unwrap_or(&0.0)
    }

    /// The sample at parameter `s` (clamped).
    pub fn at(&self, s: f64) -> SplinePoint {
        let s = s.clamp(0.0, self.length());
        let (x, dx, ddx) = self.sx.eval(s);
        let (y, dy, ddy) = self.sy.eval(s);
        let den = (dx * dx + dy * dy).powf(1.5);
        let curvature = if den > 1e-12 { (ddy * dx - ddx * dy) / den } else { 0.0 };
        SplinePoint { s, x, y, yaw: dy.atan2(dx), curvature }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_curvature_and_line() {
        // Points on a circle of radius 20: curvature ≈ 1/20 in the middle.
        let pts: Vec<(f64, f64)> = (0..=40)
            .map(|i| {
                let a = i as f64 * 0.05;
                (20.0 * a.cos(), 20.0 * a.sin())
            })
            .collect();
        let sp = Spline2::new(&pts).expect("spline");
        let mid = sp.at(sp.length() / 2.0);
        assert!((mid.curvature - 0.05).abs() < 1e-3, "{}", mid.curvature);
        assert!((mid.x.hypot(mid.y) - 20.0).abs() < 1e-3);
        let line = Spline2::new(&[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)]).expect("line");
        let p = line.at(1.0);
        assert!((p.yaw - std::f64::consts::FRAC_PI_4).abs() < 1e-9 && p.curvature.abs() < 1e-9);
    }
}

//! The simulator's right-of-way rules: stop lines (signals, stop signs, junction conflicts
//! and priorities) for vehicles and cyclists, and kerbside waiting for pedestrians.

use super::agents::{Kind, lateral};
use super::geom::{dir, left};
use super::map::{Aspect, Control};
use super::sim::{Ctl, Sim, Snap};

impl Sim<'_> {
    /// The gap to the first stop line `i` must respect now, if any; records promises.
    pub(super) fn stop_line(&mut self, i: usize, snap: &[Snap], t: f64) -> Option<f64> {
        let sp = &self.specs[i];
        let v = self.st[i].v;
        let front = self.st[i].s + sp.dims[0] / 2.0;
        for c in 0..self.ctls[i].len() {
            let ctl = self.ctls[i][c];
            let dist = ctl.s_line - front;
            if dist < -0.5 {
                self.st[i].committed[c] = true;
                continue;
            }
            let committed = self.st[i].committed[c];
            let need = v * v / (2.0 * dist.max(0.1));
            let near = dist <= v * v / 4.0 + 8.0;
            // Signals are obeyed even after the zone was claimed on green: a driver who can
            // stop for a yellow (or red) does, and gives the claim back.
            let go = match ctl.control {
                Control::Signal { phase, .. } => match self.map.signals.aspect(phase, t) {
                    Aspect::Go if committed => Some(true),
                    Aspect::Go => near.then(|| self.free(i, &ctl, snap, false)),
                    Aspect::Caution => Some(need > self.cfg.yellow_stop_decel),
                    Aspect::Stop => Some(committed && need > self.cfg.max_decel),
                },
                _ if committed => Some(true),
                Control::StopSign => {
                    if self.st[i].timer[c] >= self.cfg.stop_sign_wait {
                        Some(self.free(i, &ctl, snap, true))
                    } else {
                        if v < 0.3 && dist < 3.0 {
                            self.st[i].timer[c] += self.cfg.dt;
                        }
                        Some(false)
                    }
                }
                Control::None => near.then(|| self.free(i, &ctl, snap, ctl.priority > 0)),
            };
            match go {
                Some(true) => self.st[i].committed[c] = true,
                Some(false) => {
                    self.st[i].committed[c] = false;
                    return Some(dist - 0.3);
                }
                None => return None,
            }
        }
        None
    }

    /// True when `i` may enter the junction lane of `ctl`.
    fn free(&self, i: usize, ctl: &Ctl, snap: &[Snap], yield_gap: bool) -> bool {
        for cf in &self.map.conflicts[ctl.lane] {
            let k_prio = self.map.lanes[cf.other].priority;
            for &(j, seg, cj) in &self.on_lane[cf.other] {
                if j == i || self.specs[j].parked {
                    continue;
                }
                let g = self.specs[j].segs[seg];
                let front = snap[j].s + self.specs[j].dims[0] / 2.0 - g.s0;
                let rear = front - self.specs[j].dims[0];
                if rear > cf.theirs.1 + 1.0 {
                    continue;
                }
                if front > cf.theirs.0 - 1.0 || cj.is_some_and(|c| self.st[j].committed[c]) {
                    return false;
                }
                if yield_gap && k_prio < ctl.priority {
                    let dist = cf.theirs.0 - front;
                    let tta = if snap[j].v > 0.5 {
                        dist / snap[j].v
                    } else if dist < 3.0 {
                        0.0
                    } else {
                        f64::INFINITY
                    };
                    if tta < self.cfg.gap_time {
                        return false;
                    }
                }
            }
        }
        true
    }

    pub(super) fn walk(&mut self, i: usize, snap: &[Snap]) -> f64 {
        let sp = &self.specs[i];
        let (s, v) = (self.st[i].s, self.st[i].v);
        let front = s + sp.dims[0] / 2.0;
        let mut stop: Option<f64> = None;
        for c in 0..sp.crossings.len() {
            if self.st[i].crossed[c] {
                continue;
            }
            let cr = sp.crossings[c];
            let dist = cr.s0 - front;
            if dist < -0.3 {
                self.st[i].crossed[c] = true;
                continue;
            }
            if dist > 1.5 + v * v / 3.0 {
                break;
            }
            if cr.forced || self.crossing_clear(i, c, snap) {
                self.st[i].crossed[c] = true;
                continue;
            }
            stop = Some(dist.max(0.0));
            break;
        }
        match stop {
            Some(gap) if gap < 0.05 => -v / self.cfg.dt,
            Some(gap) => (-v * v / (2.0 * gap)).max(-3.0),
            None => ((sp.idm.cap - v) / 0.5).clamp(-1.5, 1.0),
        }
    }

    fn crossing_clear(&self, i: usize, c: usize, snap: &[Snap]) -> bool {
        let pts = &self.crossing_pts[i][c];
        let mid = pts[pts.len() / 2];
        let half = pts[0].distance(pts[pts.len() - 1]) / 2.0;
        for (j, o) in snap.iter().enumerate() {
            let spj = &self.specs[j];
            if j == i || spj.kind == Kind::Pedestrian || spj.parked {
                continue;
            }
            if o.c.distance(mid) > o.v * 6.0 + 15.0 + half {
                continue;
            }
            let lj = spj.dims[0];
            let reach = if o.v > 0.5 { o.v * 5.0 + 2.0 } else { 0.0 };
            let (d, _) = lateral(&self.st[j].shifts, o.s);
            let r = 1.0 + spj.dims[1] / 2.0;
            let mut x = o.s - lj / 2.0;
            while x <= o.s + lj / 2.0 + reach {
                let (p, h) = spj.path.pose(x);
                let q = p + left(dir(h)) * d;
                if pts.iter().any(|&cp| cp.distance_squared(q) < r * r) {
                    return false;
                }
                x += 1.5;
            }
        }
        true
    }
}

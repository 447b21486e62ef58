//! The traffic simulator: every agent advances along its path in f64 at 10 Hz.
//!
//! Vehicles and cyclists use the intelligent driver model against the nearest road user in
//! their swept corridor (whatever its class or direction) and against virtual stop lines:
//! red and yellow signals (a yellow is run only when stopping would need more than
//! `yellow_stop_decel`), stop signs (full stop, then yield) and junction conflicts (a junction
//! lane is entered only when no conflicting lane is occupied or promised to someone else, and,
//! for lower-priority movements, when higher-priority traffic is at least `gap_time` away).
//! Agents decide in index order within a step, so the first to promise a conflict zone keeps
//! it. Desired speed follows an anticipatory envelope of lane limits and curve speeds.
//! Pedestrians walk at their pace and wait at kerbs until crossing traffic has passed. The
//! stop-line and kerb rules live in `rules`.

use glam::DVec2;
use serde::{Deserialize, Serialize};

use super::agents::{Kind, Shift, Spec, lateral};
use super::geom::{dir, left};
use super::map::{Aspect, Control, Map};

/// Simulation constants.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Time step, s (WOMD: 0.1).
    pub dt: f64,
    /// Unlogged steps simulated before logged step 0 so that queues and speeds settle.
    pub warmup_steps: usize,
    /// Hardest braking any driver uses, m/s². Kept below the 6 m/s² plausibility bound with
    /// room for the lateral component of lane changes.
    pub max_decel: f64,
    /// Lateral acceleration that sets curve speeds, m/s².
    pub lat_accel: f64,
    /// Deceleration used to anticipate lower limits and curves, m/s².
    pub anticipation_decel: f64,
    /// A yellow is run only if stopping would need more than this, m/s².
    pub yellow_stop_decel: f64,
    /// Accepted gap to higher-priority traffic at junctions, s.
    pub gap_time: f64,
    /// Standing time at a stop sign before yielding, s.
    pub stop_sign_wait: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            dt: 0.1,
            warmup_steps: 20,
            max_decel: 4.5,
            lat_accel: 2.5,
            anticipation_decel: 1.5,
            yellow_stop_decel: 3.0,
            gap_time: 5.0,
            stop_sign_wait: 1.0,
        }
    }
}

/// One agent's pose at one logged step, local frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Box centre.
    pub c: DVec2,
    /// Heading, rad.
    pub h: f64,
    /// Velocity, m/s.
    pub vel: DVec2,
}

/// A stop line on an agent's path.
#[derive(Clone, Copy, Debug)]
pub(super) struct Ctl {
    pub(super) s_line: f64,
    pub(super) lane: usize,
    pub(super) control: Control,
    pub(super) priority: u8,
}

#[derive(Clone, Debug)]
pub(super) struct State {
    pub(super) s: f64,
    pub(super) v: f64,
    pub(super) started: bool,
    pub(super) committed: Vec<bool>,
    pub(super) timer: Vec<f64>,
    pub(super) crossed: Vec<bool>,
    pub(super) lc_done: bool,
    pub(super) shifts: Vec<Shift>,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Snap {
    pub(super) c: DVec2,
    pub(super) h: f64,
    pub(super) vel: DVec2,
    pub(super) v: f64,
    pub(super) s: f64,
}

/// Simulation state shared by the driving rules (here) and the right-of-way rules (`rules`).
pub(super) struct Sim<'a> {
    pub(super) map: &'a Map,
    pub(super) specs: &'a [Spec],
    pub(super) cfg: &'a SimConfig,
    pub(super) ctls: Vec<Vec<Ctl>>,
    pub(super) env: Vec<Vec<f64>>,
    /// Per lane: agents whose route uses it, `(agent, seg, control index)`.
    pub(super) on_lane: Vec<Vec<(usize, usize, Option<usize>)>>,
    pub(super) crossing_pts: Vec<Vec<Vec<DVec2>>>,
    pub(super) st: Vec<State>,
}

/// Simulates `warmup_steps + steps` steps and returns each agent's logged poses (`steps`).
pub fn simulate(map: &Map, specs: &[Spec], cfg: &SimConfig, steps: usize) -> Vec<Vec<Pose>> {
    let mut sim = Sim::new(map, specs, cfg);
    sim.settle();
    let total = cfg.warmup_steps + steps;
    let mut out: Vec<Vec<Pose>> = vec![Vec::with_capacity(steps); specs.len()];
    for k in 0..total {
        let t = k as f64 * cfg.dt;
        let snap: Vec<Snap> = (0..specs.len()).map(|i| sim.snap(i)).collect();
        if k >= cfg.warmup_steps {
            for (o, s) in out.iter_mut().zip(&snap) {
                o.push(Pose { c: s.c, h: s.h, vel: s.vel });
            }
        }
        if k + 1 == total {
            break;
        }
        let acc: Vec<f64> = (0..specs.len()).map(|i| sim.decide(i, &snap, t)).collect();
        for (st, a) in sim.st.iter_mut().zip(acc) {
            let v1 = (st.v + a * cfg.dt).max(0.0);
            st.s += if v1 == 0.0 && a < 0.0 {
                st.v * st.v / (2.0 * -a)
            } else {
                0.5 * (st.v + v1) * cfg.dt
            };
            st.v = v1;
        }
    }
    out
}

impl<'a> Sim<'a> {
    fn new(map: &'a Map, specs: &'a [Spec], cfg: &'a SimConfig) -> Self {
        let mut on_lane = vec![vec![]; map.lanes.len()];
        let mut ctls = Vec::with_capacity(specs.len());
        for (i, sp) in specs.iter().enumerate() {
            let mut c = Vec::new();
            for (k, g) in sp.segs.iter().enumerate() {
                let lane = &map.lanes[g.lane];
                let ctl = (lane.junction && sp.kind != Kind::Pedestrian).then(|| {
                    c.push(Ctl {
                        s_line: g.s0,
                        lane: g.lane,
                        control: lane.control,
                        priority: lane.priority,
                    });
                    c.len() - 1
                });
                on_lane[g.lane].push((i, k, ctl));
            }
            ctls.push(c);
        }
        let env = specs.iter().map(|sp| envelope(map, sp, cfg)).collect();
        let crossing_pts = specs
            .iter()
            .map(|sp| {
                sp.crossings
                    .iter()
                    .map(|c| {
                        let n = ((c.s1 - c.s0) / 1.0).ceil().max(1.0) as usize;
                        (0..=n)
                            .map(|k| sp.path.pose(c.s0 + (c.s1 - c.s0) * k as f64 / n as f64).0)
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let st = specs
            .iter()
            .zip(&ctls)
            .map(|(sp, c): (&Spec, &Vec<Ctl>)| State {
                s: sp.s,
                v: if sp.parked { 0.0 } else { sp.v },
                started: sp.trigger.is_none(),
                committed: c.iter().map(|c| c.s_line < sp.s + sp.dims[0] / 2.0).collect(),
                timer: vec![0.0; c.len()],
                crossed: sp.crossings.iter().map(|c| c.s0 < sp.s).collect(),
                lc_done: false,
                shifts: sp.shifts.clone(),
            })
            .collect();
        Self { map, specs, cfg, ctls, env, on_lane, crossing_pts, st }
    }

    /// Lowers initial speeds so that every vehicle can stop comfortably behind its leader and
    /// before a red or stop-sign line (families place agents without simulating the past).
    fn settle(&mut self) {
        let snap: Vec<Snap> = (0..self.specs.len()).map(|i| self.snap(i)).collect();
        let b = 2.5;
        for i in 0..self.specs.len() {
            let sp = &self.specs[i];
            if sp.parked || sp.kind == Kind::Pedestrian {
                continue;
            }
            let mut cap = f64::INFINITY;
            if let Some((gap, vl)) = self.leader(i, &snap) {
                cap = cap.min(vl + (2.0 * b * (gap - sp.idm.s0).max(0.0)).sqrt());
            }
            let front = self.st[i].s + sp.dims[0] / 2.0;
            if let Some(c) = (0..self.ctls[i].len()).find(|&c| !self.st[i].committed[c]) {
                let ctl = self.ctls[i][c];
                let stop = match ctl.control {
                    Control::Signal { phase, .. } => {
                        self.map.signals.aspect(phase, 0.0) != Aspect::Go
                    }
                    Control::StopSign => true,
                    Control::None => ctl.priority > 0,
                };
                if stop {
                    cap = cap.min((2.0 * b * (ctl.s_line - front - 0.5).max(0.0)).sqrt());
                }
            }
            self.st[i].v = self.st[i].v.min(cap);
        }
    }

    fn snap(&self, i: usize) -> Snap {
        let (sp, st) = (&self.specs[i], &self.st[i]);
        let (p, h) = sp.path.pose(st.s);
        let (d, dd) = lateral(&st.shifts, st.s);
        let (t, n) = (dir(h), left(dir(h)));
        Snap { c: p + n * d, h: h + dd.atan(), vel: (t + n * dd) * st.v, v: st.v, s: st.s }
    }

    fn idm(&self, i: usize, v0: f64, lead: Option<(f64, f64)>) -> f64 {
        let p = &self.specs[i].idm;
        let v = self.st[i].v;
        let free = 1.0 - (v / v0.max(0.3)).powi(4);
        let inter = lead.map_or(0.0, |(gap, vl)| {
            let s_star =
                p.s0 + (v * p.headway + v * (v - vl) / (2.0 * (p.a * p.b).sqrt())).max(0.0);
            (s_star / gap.max(0.05)).powi(2)
        });
        p.a * (free - inter)
    }

    fn decide(&mut self, i: usize, snap: &[Snap], t: f64) -> f64 {
        let sp = &self.specs[i];
        if sp.parked {
            return 0.0;
        }
        if !self.st[i].started {
            match sp.trigger {
                Some((j, s)) if self.st[j].s >= s => self.st[i].started = true,
                _ => return -self.st[i].v / self.cfg.dt,
            }
        }
        if sp.kind == Kind::Pedestrian {
            return self.walk(i, snap);
        }
        let (s, v) = (self.st[i].s, self.st[i].v);
        let front = s + sp.dims[0] / 2.0;
        let v0 = env_at(&self.env[i], front);
        let mut acc = self.idm(i, v0, None);
        if let Some(lead) = self.leader(i, snap) {
            acc = acc.min(self.idm(i, v0, Some(lead)));
        }
        if let Some(gap) = self.stop_line(i, snap, t) {
            acc = acc.min(self.idm(i, v0, Some((gap, 0.0))));
        }
        for b in &sp.brakes {
            if t >= b.t0 && t < b.t0 + b.dur && v > 0.0 {
                acc = acc.min(-b.decel);
            }
        }
        self.try_lane_change(i, snap, t);
        acc.clamp(-self.cfg.max_decel, sp.idm.a)
    }

    /// The nearest road user in `i`'s corridor ahead: `(bumper gap, speed along the path)`.
    fn leader(&self, i: usize, snap: &[Snap]) -> Option<(f64, f64)> {
        let sp = &self.specs[i];
        let (s, v) = (self.st[i].s, self.st[i].v);
        let [l, w, _] = sp.dims;
        let look = (v * 4.0 + 20.0).max(25.0);
        let (me, fwd) = (snap[i].c, dir(snap[i].h));
        let (dcur, _) = lateral(&self.st[i].shifts, s);
        // Cheap lateral screen in the frame of the path tangent at `s`: the path ahead strays
        // from that line by at most `look · max|Δheading|` (sampled), and the planned offsets
        // span `[dlo, dhi]`; whoever is farther to the side than that cannot be in the corridor.
        let (base, h0) = sp.path.pose(s);
        let (t0, n0) = (dir(h0), left(dir(h0)));
        let bend = (1..=4)
            .map(|k| (sp.path.pose(s + look * k as f64 / 4.0).1 - h0).abs())
            .fold(0.0, f64::max);
        let stray = look * bend.min(1.0) + 0.5;
        let (dlo, dhi) =
            self.st[i].shifts.iter().fold((dcur.min(0.0), dcur.max(0.0)), |(a, b), sh| {
                (a.min(sh.d0).min(sh.d1), b.max(sh.d0).max(sh.d1))
            });
        let mut best: Option<(f64, f64)> = None;
        for (j, o) in snap.iter().enumerate() {
            if j == i {
                continue;
            }
            let dc = o.c - me;
            if dc.length_squared() > (look + 12.0).powi(2) || dc.dot(fwd) < -l {
                continue;
            }
            let [lj, wj, _] = self.specs[j].dims;
            let vru = self.specs[j].kind != Kind::Vehicle;
            let reach = w / 2.0 + lj.max(wj) / 2.0 + 0.7 + stray + if vru { o.v } else { 0.0 };
            let lat0 = (o.c - base).dot(n0);
            if lat0 < dlo - reach || lat0 > dhi + reach || (o.c - base).dot(t0) > look + 12.0 {
                continue;
            }
            // Pedestrians and cyclists are also taken where they will be in a second, as a
            // driver reads someone stepping off the kerb.
            let ahead = [Some(o.c), (vru && o.v > 0.3).then(|| o.c + o.vel)];
            let near = dlo.abs().max(dhi.abs()) + w / 2.0 + lj.max(wj) / 2.0 + 1.2;
            for c in ahead.into_iter().flatten() {
                let Some((sj, dj)) = sp.path.project_near(c, s, s + look, near) else { continue };
                if sj <= s || sj > s + look {
                    continue;
                }
                let (_, hp) = sp.path.pose(sj);
                let rel = o.h - hp;
                let ext_lat = rel.sin().abs() * lj / 2.0 + rel.cos().abs() * wj / 2.0;
                let ext_lon = rel.cos().abs() * lj / 2.0 + rel.sin().abs() * wj / 2.0;
                let gap = sj - s - l / 2.0 - ext_lon;
                let margin = if self.specs[j].kind == Kind::Vehicle { 0.35 } else { 0.7 };
                let (dplan, _) = lateral(&self.st[i].shifts, sj);
                let mut lat = (dj - dplan).abs();
                if gap < 5.0 + 0.5 * v {
                    lat = lat.min((dj - dcur).abs());
                }
                if lat > w / 2.0 + ext_lat + margin {
                    continue;
                }
                let vl = o.vel.dot(dir(hp)).max(0.0);
                if best.is_none_or(|(g, _)| gap < g) {
                    best = Some((gap, vl));
                }
            }
        }
        best
    }

    fn try_lane_change(&mut self, i: usize, snap: &[Snap], t: f64) {
        let sp = &self.specs[i];
        let Some(lc) = sp.lane_change else { return };
        if self.st[i].lc_done || t < lc.earliest || t > lc.latest {
            return;
        }
        let (s, v) = (self.st[i].s, self.st[i].v);
        let (base, h0) = sp.path.pose(s);
        let (t0, n0) = (dir(h0), left(dir(h0)));
        for (j, o) in snap.iter().enumerate() {
            if j == i
                || self.specs[j].kind == Kind::Pedestrian
                || o.c.distance_squared(snap[i].c) > 90.0 * 90.0
            {
                continue;
            }
            // Screen in the tangent frame (lane changes happen on gently curved roads only).
            let rel = o.c - base;
            if (rel.dot(n0) - lc.offset).abs() > 3.0 + 0.12 * rel.dot(t0).abs() {
                continue;
            }
            let (sj, dj) = sp.path.project(o.c, s - 60.0, s + 80.0);
            if (dj - lc.offset).abs() > 2.4 {
                continue;
            }
            let need = (sp.dims[0] + self.specs[j].dims[0]) / 2.0;
            let rel = sj - s;
            let ok = if rel >= 0.0 {
                rel - need >= lc.gap_ahead.max(0.5 * v) + (v - o.v).max(0.0) * 1.5
            } else {
                -rel - need >= lc.gap_behind + (o.v - v).max(0.0) * 2.0
            };
            if !ok {
                return;
            }
        }
        let (d0, _) = lateral(&self.st[i].shifts, s);
        self.st[i].shifts.push(Shift {
            s0: s,
            s1: s + (v * lc.duration).max(20.0),
            d0,
            d1: lc.offset,
        });
        self.st[i].lc_done = true;
    }
}

/// Anticipatory desired-speed envelope, one value per metre of path.
fn envelope(map: &Map, sp: &Spec, cfg: &SimConfig) -> Vec<f64> {
    let n = sp.path.length().ceil() as usize + 2;
    let kappa = sp.path.curvature_profile(n);
    let mut env: Vec<f64> = (0..n)
        .map(|k| {
            let limit = sp.limit_at(map, k as f64) * sp.idm.limit_factor;
            let curve = (cfg.lat_accel / kappa[k].max(1e-4)).sqrt();
            limit.min(sp.idm.cap).min(curve)
        })
        .collect();
    for k in (0..n - 1).rev() {
        env[k] = env[k].min((env[k + 1].powi(2) + 2.0 * cfg.anticipation_decel).sqrt());
    }
    env
}

fn env_at(env: &[f64], s: f64) -> f64 {
    let k = (s.max(0.0) as usize).min(env.len() - 1);
    env[k]
}

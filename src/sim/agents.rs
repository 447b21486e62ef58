//! The other agents of a closed-loop rollout.
//!
//! In [`AgentMode::Log`](super::config::AgentMode) every agent replays its log. In
//! [`AgentMode::Idm`](super::config::AgentMode), Waymax-style, each agent keeps its logged
//! *path* and an intelligent driver model ([`super::idm`]) picks its *speed* against whatever
//! is ahead on that path:
//!
//! - An agent starts on its log and stays there (its logged state, exactly) until the IDM
//!   against what is ahead wants to brake (a < 0) harder than the log does at that step. It
//!   then leaves the log and moves along its path with a = min(a_schedule, a_IDM) (floored at
//!   the emergency deceleration), where a_schedule is a critically damped catch-up to the
//!   logged position along the path ([`super::config::AgentConfig::schedule_gain_s`]). When it
//!   is back at its logged position it rejoins the log. So an agent never drives ahead of its
//!   log, and with nothing to react to it *is* the log.
//! - What is ahead: the agent's box is placed along its path every
//!   `lookahead_step_m` up to the lookahead distance, and the first placement that overlaps
//!   another object's current box gives the gap (refined by bisection) and the leader's speed
//!   along the path (crossing traffic: about 0). Objects overlapping the agent's box where it
//!   stands are ignored (already in contact; braking cannot undo it, and label noise must not
//!   freeze traffic).
//! - Vehicles react to the ego and to every agent that left its log; a vehicle that left its
//!   own log reacts to everyone ([`super::config::AgentConfig::react_to_log_agents`] has the
//!   reason). Pedestrians and cyclists follow their logged path and yield to the ego only.
//! - Agents absent from the log at a step are absent in the simulation too (neither drawn,
//!   nor obstacles, nor in the metrics), whatever their simulated position; an agent enters
//!   when the log has it first and leaves after its last logged state.
//! - Parked agents (logged positions within `stationary_m` of the first, logged speed below
//!   `stationary_speed_mps`) and objects of type other replay the log. An agent with fewer
//!   than two logged states in the horizon (`short_path`) or with a non-finite state or a
//!   jump faster than `max_path_speed_mps` (`invalid_path`) falls back to log replay, counted.

use crate::metrics::planning::Box2;
use crate::womd::proto::{ObjectState, Track, track::ObjectType};

use super::config::{AgentConfig, IdmParams};
use super::geometry::{Polyline, dist, lerp_angle};
use super::idm::{Leader, idm_accel};

/// Fallback reason: fewer than two logged states within the horizon.
pub const SHORT_PATH: &str = "short_path";
/// Fallback reason: a non-finite logged state or an impossible jump.
pub const INVALID_PATH: &str = "invalid_path";

/// The kind of road user, for its IDM and whom it reacts to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentClass {
    /// Vehicles: IDM against the ego and agents that left their logs.
    Vehicle,
    /// Pedestrians: yield to the ego.
    Pedestrian,
    /// Cyclists: yield to the ego.
    Cyclist,
    /// Anything else: replays the log.
    Other,
}

impl AgentClass {
    /// The class of a WOMD track.
    pub fn of(track: &Track) -> Self {
        match track.object_type() {
            ObjectType::TypeVehicle => Self::Vehicle,
            ObjectType::TypePedestrian => Self::Pedestrian,
            ObjectType::TypeCyclist => Self::Cyclist,
            _ => Self::Other,
        }
    }
}

/// Whether a state can be drawn as a box: valid, finite, with a positive size.
pub fn usable(s: &ObjectState) -> bool {
    s.valid()
        && s.center_x().is_finite()
        && s.center_y().is_finite()
        && s.heading().is_finite()
        && s.velocity_x().is_finite()
        && s.velocity_y().is_finite()
        && s.length() > 0.0
        && s.width() > 0.0
        && s.length().is_finite()
        && s.width().is_finite()
}

/// An agent's logged path and schedule, for path following.
#[derive(Clone, Debug, PartialEq)]
pub struct PathTrack {
    /// First logged step in the horizon (absolute step index).
    pub first: usize,
    /// Last logged step in the horizon.
    pub last: usize,
    /// The logged positions of the valid steps, in time order (scene-local frame).
    pub path: Polyline,
    /// Logged heading at each path vertex.
    pub heading: Vec<f64>,
    /// Logged arc length along the path at each step `first..=last` (linear in time over
    /// steps the log misses).
    pub schedule: Vec<f64>,
}

impl PathTrack {
    /// Logged arc length at absolute step `k` (clamped to the track's steps).
    pub fn s_log(&self, k: usize) -> f64 {
        let i = k.clamp(self.first, self.last) - self.first;
        self.schedule[i]
    }

    /// Logged speed along the path arriving at step `k`: (s(k) − s(k−1))/dt, and at the first
    /// step the speed leaving it.
    pub fn v_log(&self, k: usize, dt: f64) -> f64 {
        if k <= self.first {
            (self.s_log(self.first + 1) - self.s_log(self.first)) / dt
        } else {
            (self.s_log(k) - self.s_log(k - 1)) / dt
        }
    }

    /// Pose (position, heading) at arc length `s`.
    pub fn pose(&self, s: f64) -> ([f64; 2], f64) {
        let (p, _) = self.path.at(s);
        let n = self.path.pts.len();
        if n < 2 || s <= 0.0 {
            return (p, self.heading.first().copied().unwrap_or(0.0));
        }
        if s >= self.path.length() {
            return (p, self.heading[n - 1]);
        }
        let i = self.path.segment_at(s);
        let l = self.path.s[i + 1] - self.path.s[i];
        let t = if l > 1e-12 { (s - self.path.s[i]) / l } else { 0.0 };
        (p, lerp_angle(self.heading[i], self.heading[i + 1], t))
    }
}

/// How one agent moves.
#[derive(Clone, Debug, PartialEq)]
pub enum AgentModel {
    /// Replays the log.
    Replay,
    /// Follows its logged path with IDM speed control.
    Follow(Box<PathTrack>),
}

/// A track's model and class.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentTrack {
    /// Road-user class.
    pub class: AgentClass,
    /// Its model.
    pub model: AgentModel,
}

/// The model of `track` for steps `start..=end` in IDM mode (positions relative to
/// `origin`), and the fallback reason when it replays because its path is unusable.
pub fn classify(
    track: &Track,
    start: usize,
    end: usize,
    origin: [f64; 2],
    cfg: &AgentConfig,
    dt: f64,
) -> (AgentTrack, Option<&'static str>) {
    let class = AgentClass::of(track);
    let replay = |reason| (AgentTrack { class, model: AgentModel::Replay }, reason);
    let steps: Vec<(usize, &ObjectState)> = (start..=end)
        .filter_map(|k| track.states.get(k).map(|s| (k, s)))
        .filter(|(_, s)| s.valid())
        .collect();
    if class == AgentClass::Other || steps.is_empty() {
        return replay(None);
    }
    if steps.iter().any(|(_, s)| !usable(s)) {
        return replay(Some(INVALID_PATH));
    }
    if steps.len() < 2 {
        return replay(Some(SHORT_PATH));
    }
    let pos = |s: &ObjectState| [s.center_x() - origin[0], s.center_y() - origin[1]];
    let p0 = pos(steps[0].1);
    let parked = steps.iter().all(|(_, s)| {
        dist(pos(s), p0) <= cfg.stationary_m
            && f64::from(s.velocity_x()).hypot(f64::from(s.velocity_y()))
                <= cfg.stationary_speed_mps
    });
    if parked {
        return replay(None);
    }
    for w in steps.windows(2) {
        let (ka, a) = w[0];
        let (kb, b) = w[1];
        if dist(pos(a), pos(b)) > cfg.max_path_speed_mps * (kb - ka) as f64 * dt {
            return replay(Some(INVALID_PATH));
        }
    }
    let path = Polyline::new(steps.iter().map(|(_, s)| pos(s)).collect());
    let heading = steps.iter().map(|(_, s)| f64::from(s.heading())).collect();
    let (first, last) = (steps[0].0, steps[steps.len() - 1].0);
    let mut schedule = vec![0.0; last - first + 1];
    for (i, w) in steps.windows(2).enumerate() {
        let ((ka, _), (kb, _)) = (w[0], w[1]);
        let (sa, sb) = (path.s[i], path.s[i + 1]);
        for k in ka..=kb {
            let t = (k - ka) as f64 / (kb - ka) as f64;
            schedule[k - first] = sa + t * (sb - sa);
        }
    }
    let track = PathTrack { first, last, path, heading, schedule };
    (AgentTrack { class, model: AgentModel::Follow(Box::new(track)) }, None)
}

/// Something an agent may have to react to, at the current step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obstacle {
    /// Its box (scene-local frame).
    pub bx: Box2,
    /// Centre, m.
    pub center: [f64; 2],
    /// Half its diagonal, m.
    pub radius: f64,
    /// Velocity, m/s.
    pub velocity: [f64; 2],
    /// The ego.
    pub is_ego: bool,
    /// An agent on its log (replaying agents always are).
    pub on_log: bool,
    /// Its track index.
    pub track: usize,
}

impl Obstacle {
    /// The obstacle of a usable state (None otherwise).
    pub fn of(
        s: &ObjectState,
        origin: [f64; 2],
        track: usize,
        is_ego: bool,
        on_log: bool,
    ) -> Option<Self> {
        if !usable(s) {
            return None;
        }
        let center = [s.center_x() - origin[0], s.center_y() - origin[1]];
        let bx = Box2 {
            x: center[0] as f32,
            y: center[1] as f32,
            heading: s.heading(),
            length: s.length(),
            width: s.width(),
        };
        Some(Self {
            bx,
            center,
            radius: 0.5 * f64::from(s.length()).hypot(f64::from(s.width())),
            velocity: [f64::from(s.velocity_x()), f64::from(s.velocity_y())],
            is_ego,
            on_log,
            track,
        })
    }
}

/// A path-following agent's simulated state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Follower {
    /// Arc length along its path, m.
    pub s: f64,
    /// Speed along its path, m/s.
    pub v: f64,
    /// On its log (its state is the logged one).
    pub on_log: bool,
}

impl Follower {
    /// On the log at absolute step `k`.
    pub fn at_log(track: &PathTrack, k: usize, dt: f64) -> Self {
        Self { s: track.s_log(k), v: track.v_log(k, dt), on_log: true }
    }
}

fn box_at(pos: [f64; 2], heading: f64, size: [f64; 2]) -> Box2 {
    Box2 {
        x: pos[0] as f32,
        y: pos[1] as f32,
        heading: heading as f32,
        length: size[0] as f32,
        width: size[1] as f32,
    }
}

/// The nearest obstacle ahead on `track`'s path from arc length `s` for a box of `size`
/// (length, width) at speed `v`, among the obstacles `consider` accepts.
pub fn leader_ahead(
    track: &PathTrack,
    s: f64,
    v: f64,
    size: [f64; 2],
    obstacles: &[Obstacle],
    consider: impl Fn(&Obstacle) -> bool,
    cfg: &AgentConfig,
) -> Option<Leader> {
    let reach = (v.max(0.0) * cfg.lookahead_time_s).clamp(cfg.lookahead_min_m, cfg.lookahead_max_m);
    let (p0, h0) = track.pose(s);
    let r_me = 0.5 * size[0].hypot(size[1]);
    let here = box_at(p0, h0, size);
    let candidates: Vec<&Obstacle> = obstacles
        .iter()
        .filter(|o| consider(o))
        .filter(|o| dist(o.center, p0) <= reach + r_me + o.radius)
        .filter(|o| !here.overlaps(&o.bx))
        .collect();
    if candidates.is_empty() {
        return None;
    }
    let step = cfg.lookahead_step_m;
    let n = (reach / step).ceil() as usize;
    let samples: Vec<([f64; 2], f64)> = (1..=n).map(|i| track.pose(s + i as f64 * step)).collect();
    let mut best: Option<Leader> = None;
    for o in candidates {
        let hit = samples.iter().position(|&(p, h)| {
            dist(p, o.center) <= r_me + o.radius && box_at(p, h, size).overlaps(&o.bx)
        });
        let Some(i) = hit else { continue };
        // The gap lies in (i·step, (i+1)·step]: bisect to step/8.
        let (mut lo, mut hi) = (i as f64 * step, (i + 1) as f64 * step);
        for _ in 0..3 {
            let mid = 0.5 * (lo + hi);
            let (p, h) = track.pose(s + mid);
            if box_at(p, h, size).overlaps(&o.bx) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        if best.is_none_or(|b| lo < b.gap_m) {
            let (_, tangent) = track.path.at(s + hi);
            let along = o.velocity[0] * tangent[0] + o.velocity[1] * tangent[1];
            best = Some(Leader { gap_m: lo, speed_mps: along.max(0.0) });
        }
    }
    best
}

/// The IDM parameters of a class.
pub fn params(cfg: &AgentConfig, class: AgentClass) -> &IdmParams {
    match class {
        AgentClass::Pedestrian => &cfg.pedestrian,
        AgentClass::Cyclist => &cfg.cyclist,
        _ => &cfg.vehicle,
    }
}

/// What one path-following agent does from absolute step `k` to `k + 1`.
pub struct FollowStep<'a> {
    /// Its path.
    pub track: &'a PathTrack,
    /// Its class.
    pub class: AgentClass,
    /// Its track index (so it ignores itself).
    pub me: usize,
    /// Its logged track (sizes, validity, the logged states it replays while on its log).
    pub log: &'a Track,
    /// The scene-local origin.
    pub origin: [f64; 2],
}

impl FollowStep<'_> {
    /// Advances `f` from step `k` to `k + 1` against `obstacles` (the objects at step k) and
    /// returns the agent's state at k + 1 (invalid where the log has no state).
    pub fn advance(
        &self,
        f: &mut Follower,
        k: usize,
        obstacles: &[Obstacle],
        cfg: &AgentConfig,
        dt: f64,
    ) -> ObjectState {
        let t = self.track;
        let p = params(cfg, self.class);
        let (v_k, v_next) = (t.v_log(k, dt), t.v_log(k + 1, dt));
        let a_log = (v_next - v_k) / dt;
        let vehicle = self.class == AgentClass::Vehicle;
        let on_log = f.on_log;
        let consider = |o: &Obstacle| {
            o.track != self.me
                && (o.is_ego || (vehicle && (!o.on_log || !on_log || cfg.react_to_log_agents)))
        };
        let size = self.size_near(k);
        let log_next = || self.log.states.get(k + 1).cloned().unwrap_or_default();
        let a = if f.on_log {
            let leader = leader_ahead(t, t.s_log(k), v_k, size, obstacles, consider, cfg);
            match leader.map(|l| idm_accel(p, v_k, Some(l))) {
                Some(a) if a < 0.0 && a < a_log => {
                    *f = Follower { s: t.s_log(k), v: v_k, on_log: false };
                    a
                }
                _ => {
                    *f = Follower::at_log(t, k + 1, dt);
                    return log_next();
                }
            }
        } else {
            let leader = leader_ahead(t, f.s, f.v, size, obstacles, consider, cfg);
            let a_sched = (a_log
                + cfg.schedule_gain_s * (t.s_log(k) - f.s)
                + cfg.schedule_gain_v * (v_k - f.v))
                .clamp(-p.comfort_decel_mps2, p.max_accel_mps2);
            leader.map_or(a_sched, |l| a_sched.min(idm_accel(p, f.v, Some(l))))
        };
        let a = a.max(-cfg.emergency_decel_mps2);
        let v1 = (f.v + a * dt).max(0.0);
        f.s += v1 * dt;
        f.v = v1;
        if f.s >= t.s_log(k + 1) {
            *f = Follower::at_log(t, k + 1, dt);
            return log_next();
        }
        let (pos, heading) = t.pose(f.s);
        let mut st = log_next();
        let (sn, cs) = heading.sin_cos();
        st.center_x = Some(pos[0] + self.origin[0]);
        st.center_y = Some(pos[1] + self.origin[1]);
        st.heading = Some(heading as f32);
        st.velocity_x = Some((v1 * cs) as f32);
        st.velocity_y = Some((v1 * sn) as f32);
        st
    }

    /// Length and width of the logged state nearest to step `k` (the log's sizes are per
    /// step; they hardly change).
    fn size_near(&self, k: usize) -> [f64; 2] {
        let states = &self.log.states;
        let ok = |s: &&ObjectState| s.valid() && s.length() > 0.0 && s.width() > 0.0;
        let s = states.get(k).filter(ok).or_else(|| {
            (self.track.first..=self.track.last).rev().filter_map(|i| states.get(i)).find(ok)
        });
        s.map_or([4.5, 2.0], |s| [f64::from(s.length()), f64::from(s.width())])
    }
}

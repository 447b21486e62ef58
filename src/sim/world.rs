//! A closed-loop rollout: one scene ([`Scene`]: the log, the horizon, every agent's model)
//! and one ego driver ([`Rollout`]), stepped at 10 Hz.
//!
//! States are kept as WOMD [`ObjectState`]s, `states[k][track]` for k = 0..=H steps after
//! the scenario's current step, so a replayed state is the logged one bit for bit and the
//! simulated scene can be written back into a [`Scenario`] for features
//! ([`Rollout::sim_scenario`]). Every step is synchronous: the ego's controls and every
//! agent's acceleration are computed from the states at step k, then all move to k + 1.

use std::collections::BTreeMap;

use crate::features::frame::EgoFrame;
use crate::womd::proto::{ObjectState, Scenario};

use super::agents::{AgentModel, AgentTrack, FollowStep, Follower, Obstacle, classify, usable};
use super::config::{AgentConfig, AgentMode, SIM_DT_S, TrackerConfig};
use super::geometry::wrap;
use super::tracker::{Control, EgoState, TrackPlan, control, integrate};

/// Skip reason: the SDC has no usable state at the current step.
pub const SDC_INVALID: &str = "sdc_invalid";
/// Skip reason: fewer than one replanning period of log after the current step.
pub const SHORT_LOG: &str = "short_log";

/// One scene of the closed-loop evaluation, shared by every ego driver.
#[derive(Clone, Debug)]
pub struct Scene<'a> {
    /// The logged scenario.
    pub log: &'a Scenario,
    /// The SDC's track index.
    pub sdc: usize,
    /// The current step (the rollout starts here).
    pub start: usize,
    /// The last simulated step.
    pub end: usize,
    /// World position of the scene-local origin (the SDC at `start`).
    pub origin: [f64; 2],
    /// Agent mode.
    pub mode: AgentMode,
    /// Per track (the SDC's entry is unused).
    pub agents: Vec<AgentTrack>,
    /// Agents that fell back to log replay, by reason.
    pub fallbacks: BTreeMap<&'static str, u64>,
}

impl<'a> Scene<'a> {
    /// The scene of `log` from its current step for `horizon` steps (fewer where the log
    /// ends), or why it cannot be simulated. `min_steps` is the shortest horizon accepted.
    pub fn new(
        log: &'a Scenario,
        horizon: usize,
        min_steps: usize,
        mode: AgentMode,
        cfg: &AgentConfig,
    ) -> Result<Self, &'static str> {
        let sdc = crate::features::frame::sdc_index(log).map_err(|e| e.reason())?;
        let start = usize::try_from(log.current_time_index()).map_err(|_| SDC_INVALID)?;
        let len = log.tracks[sdc].states.len();
        let s0 = log.tracks[sdc].states.get(start).ok_or(SDC_INVALID)?;
        if !usable(s0) {
            return Err(SDC_INVALID);
        }
        let end = (start + horizon).min(len.saturating_sub(1));
        if end < start + min_steps.max(1) {
            return Err(SHORT_LOG);
        }
        let origin = [s0.center_x(), s0.center_y()];
        let mut fallbacks = BTreeMap::new();
        let agents = log
            .tracks
            .iter()
            .enumerate()
            .map(|(i, t)| {
                if i == sdc || mode == AgentMode::Log {
                    return AgentTrack {
                        class: super::agents::AgentClass::of(t),
                        model: AgentModel::Replay,
                    };
                }
                let (a, reason) = classify(t, start, end, origin, cfg, SIM_DT_S);
                if let Some(r) = reason {
                    *fallbacks.entry(r).or_insert(0) += 1;
                }
                a
            })
            .collect();
        Ok(Self { log, sdc, start, end, origin, mode, agents, fallbacks })
    }

    /// Simulated steps H.
    pub fn steps(&self) -> usize {
        self.end - self.start
    }

    /// The logged state of `track` at k steps after the start (invalid default past the log).
    pub fn log_state(&self, track: usize, k: usize) -> ObjectState {
        self.log.tracks[track].states.get(self.start + k).cloned().unwrap_or_default()
    }

    /// World → scene-local.
    pub fn local(&self, x: f64, y: f64) -> [f64; 2] {
        [x - self.origin[0], y - self.origin[1]]
    }
}

/// Who drives the ego.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Driver {
    /// The logged ego trajectory, replayed (the sanity row); an invalid logged step holds the
    /// previous state.
    Log,
    /// The tracker, following the plan last given with [`Rollout::set_plan`].
    Tracker,
}

/// One ego driver's rollout of a scene.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// Who drives.
    pub driver: Driver,
    /// `states[k][track]`, k = 0..=steps done.
    pub states: Vec<Vec<ObjectState>>,
    /// Per track, the path follower (IDM agents that exist at the current step).
    followers: Vec<Option<Follower>>,
    /// The tracker's ego state (also kept for [`Driver::Log`], from the log).
    pub ego: EgoState,
    /// The plan being tracked and the step it was made at.
    plan: Option<(usize, TrackPlan)>,
    /// Every plan given, with its step (scene-local points, vertex 0 = the ego), for pictures.
    pub plans: Vec<(usize, Vec<[f64; 2]>)>,
    /// The reference route the planner saw at each replan (scene-local), for pictures.
    pub routes: Vec<(usize, Vec<[f64; 2]>)>,
    /// Plans that could not be tracked (non-finite): the ego braked instead.
    pub unusable_plans: u64,
    /// Steps done.
    pub k: usize,
    /// The simulated scenario for features (tracker rollouts that asked for it).
    scenario: Option<Scenario>,
}

impl Rollout {
    /// A rollout at the scene's start. `features_after`: for a rollout whose planner needs
    /// features, the steps the feature builder needs after an anchor
    /// (`FeatureConfig::steps_after`); the simulated scenario is padded so every replanning
    /// step can be an anchor.
    pub fn new(scene: &Scene<'_>, driver: Driver, features_after: Option<usize>) -> Self {
        let n = scene.log.tracks.len();
        let first: Vec<ObjectState> = (0..n).map(|t| scene.log_state(t, 0)).collect();
        let followers = scene
            .agents
            .iter()
            .map(|a| match &a.model {
                AgentModel::Follow(p) if p.first == scene.start => {
                    Some(Follower::at_log(p, scene.start, SIM_DT_S))
                }
                _ => None,
            })
            .collect();
        let s0 = &first[scene.sdc];
        let ego = EgoState {
            pos: scene.local(s0.center_x(), s0.center_y()),
            heading: f64::from(s0.heading()),
            speed: f64::from(s0.velocity_x()).hypot(f64::from(s0.velocity_y())),
        };
        let scenario = features_after.map(|after| sim_scenario_start(scene, after));
        Self {
            driver,
            states: vec![first],
            followers,
            ego,
            plan: None,
            plans: Vec::new(),
            routes: Vec::new(),
            unusable_plans: 0,
            k: 0,
            scenario,
        }
    }

    /// Whether the horizon is done.
    pub fn done(&self, scene: &Scene<'_>) -> bool {
        self.k >= scene.steps()
    }

    /// The current ego state as WOMD writes it (world frame).
    pub fn ego_state(&self, scene: &Scene<'_>) -> &ObjectState {
        &self.states[self.k][scene.sdc]
    }

    /// Tracks `pts` (scene-local, vertex 0 = the ego now, one vertex per 0.1 s) from now on;
    /// None or a non-finite plan: the ego brakes to a stop until the next plan.
    pub fn set_plan(&mut self, pts: Option<Vec<[f64; 2]>>) {
        if let Some(p) = &pts {
            self.plans.push((self.k, p.clone()));
        }
        self.plan = pts.and_then(TrackPlan::new).map(|p| (self.k, p));
        if self.plan.is_none() {
            self.unusable_plans += 1;
        }
    }

    /// One step: the ego's controls and every agent's acceleration from the states now, then
    /// everything moves on to the next step.
    pub fn step(&mut self, scene: &Scene<'_>, agents: &AgentConfig, tracker: &TrackerConfig) {
        if self.done(scene) {
            return;
        }
        let k = self.k;
        let abs = scene.start + k;
        let now = &self.states[k];
        let obstacles: Vec<Obstacle> = now
            .iter()
            .enumerate()
            .filter_map(|(t, s)| {
                let on_log = self.followers[t].is_none_or(|f| f.on_log);
                Obstacle::of(s, scene.origin, t, t == scene.sdc, on_log)
            })
            .collect();
        let mut next: Vec<ObjectState> = Vec::with_capacity(now.len());
        for (t, a) in scene.agents.iter().enumerate() {
            if t == scene.sdc {
                next.push(ObjectState::default()); // filled below
                continue;
            }
            let st = match &a.model {
                AgentModel::Replay => scene.log_state(t, k + 1),
                AgentModel::Follow(p) => {
                    if abs + 1 < p.first || abs + 1 > p.last {
                        self.followers[t] = None;
                        scene.log_state(t, k + 1)
                    } else if abs + 1 == p.first {
                        self.followers[t] = Some(Follower::at_log(p, p.first, SIM_DT_S));
                        scene.log_state(t, k + 1)
                    } else {
                        let f = self.followers[t]
                            .get_or_insert_with(|| Follower::at_log(p, abs, SIM_DT_S));
                        let stepper = FollowStep {
                            track: p,
                            class: a.class,
                            me: t,
                            log: &scene.log.tracks[t],
                            origin: scene.origin,
                        };
                        stepper.advance(f, abs, &obstacles, agents, SIM_DT_S)
                    }
                }
            };
            next.push(st);
        }
        next[scene.sdc] = match self.driver {
            Driver::Log => {
                let logged = scene.log_state(scene.sdc, k + 1);
                if usable(&logged) { logged } else { now[scene.sdc] }
            }
            Driver::Tracker => {
                let c = match &self.plan {
                    Some((k0, plan)) => control(tracker, &self.ego, plan, k - k0, SIM_DT_S),
                    None => Control::stop(self.ego.speed, SIM_DT_S),
                };
                self.ego = integrate(&self.ego, c, tracker, SIM_DT_S);
                ego_object_state(&now[scene.sdc], &self.ego, scene.origin)
            }
        };
        if self.driver == Driver::Log {
            let s = &next[scene.sdc];
            self.ego = EgoState {
                pos: scene.local(s.center_x(), s.center_y()),
                heading: f64::from(s.heading()),
                speed: f64::from(s.velocity_x()).hypot(f64::from(s.velocity_y())),
            };
        }
        if let Some(sc) = &mut self.scenario {
            for (track, st) in sc.tracks.iter_mut().zip(&next) {
                if let Some(slot) = track.states.get_mut(abs + 1) {
                    *slot = *st;
                }
            }
        }
        self.states.push(next);
        self.k += 1;
    }

    /// The simulated scenario up to now (the SDC's logged future after now stays, as the
    /// route's navigation; other agents have no future), if this rollout keeps one.
    pub fn sim_scenario(&self) -> Option<&Scenario> {
        self.scenario.as_ref()
    }

    /// The ego frame now (what the features of a replan at this step use).
    pub fn ego_frame(&self, scene: &Scene<'_>) -> EgoFrame {
        EgoFrame::from_state(&self.states[self.k][scene.sdc])
    }
}

/// The ego's WOMD state: `prev` (the log's start state, for z, height and size) moved to
/// `ego`.
pub fn ego_object_state(prev: &ObjectState, ego: &EgoState, origin: [f64; 2]) -> ObjectState {
    let mut s = *prev;
    let (sn, cs) = ego.heading.sin_cos();
    s.center_x = Some(ego.pos[0] + origin[0]);
    s.center_y = Some(ego.pos[1] + origin[1]);
    s.heading = Some(wrap(ego.heading) as f32);
    s.velocity_x = Some((ego.speed * cs) as f32);
    s.velocity_y = Some((ego.speed * sn) as f32);
    s.valid = Some(true);
    s
}

/// The scenario features are built from, at the start: the log, with every other track's
/// states after the start cleared (the simulation writes them as it goes) and every track
/// padded with invalid states so that the last replanning step still has `after` steps
/// behind it.
fn sim_scenario_start(scene: &Scene<'_>, after: usize) -> Scenario {
    let mut sc = scene.log.clone();
    let len = scene.log.tracks.first().map_or(0, |t| t.states.len());
    let need = (scene.end + after + 1).max(len);
    for (i, t) in sc.tracks.iter_mut().enumerate() {
        t.states.resize(need, ObjectState::default());
        if i != scene.sdc {
            for s in t.states.iter_mut().skip(scene.start + 1) {
                *s = ObjectState::default();
            }
        }
    }
    if let Some(&last) = sc.timestamps_seconds.last() {
        let n = sc.timestamps_seconds.len();
        for i in n..need {
            sc.timestamps_seconds.push(last + (i + 1 - n) as f64 * SIM_DT_S);
        }
    }
    sc
}

//! Animated pictures of closed-loop rollouts (`opgp eval --closed-loop --render-worst N`):
//! per scene an APNG with the Vanilla-IL rollout on the left and the OPGP one on the right,
//! one frame every 0.2 s of simulated time.
//!
//! Each panel is a fixed view of the scene (the SDC's start heading up, every ego position
//! of both rollouts and the log in view): the vector map with the signals of the step, the
//! agents' boxes (each rollout's own agents, which react to its ego), the logged ego as a
//! dashed yellow path and a yellow ghost box, the ego's driven trail and box (white; red
//! once it overlaps an object), and the plan and reference route (cyan) of the last replan,
//! the plan coloured by time like the plan pictures. Legend, time colour bar, metre scale bar, and the method and time in the
//! bottom-left corner.

use std::path::Path;

use crate::features::raster::class_of;
use crate::render::{Canvas, Image, Marker, Rgb, TRAIL, View, class_colour, text_unit, write_apng};
use crate::sim::agents::{Obstacle, usable};
use crate::sim::geometry::dist;
use crate::sim::{Rollout, SIM_DT_S, Scene};

use super::Method;
use crate::eval::picture::{LOG, OPGP, VANILLA_IL};

/// Steps between frames.
pub const FRAME_STEPS: usize = 2;

/// The view that shows every ego position of `rollouts` and the log, `size` px square.
fn view_of(scene: &Scene<'_>, rollouts: &[&Rollout], size: usize) -> View {
    let h0 = rollouts
        .first()
        .and_then(|r| r.states.first())
        .map_or(0.0, |s| f64::from(s[scene.sdc].heading()));
    let mut pts: Vec<[f64; 2]> = Vec::new();
    for r in rollouts {
        for s in &r.states {
            let e = &s[scene.sdc];
            pts.push(scene.local(e.center_x(), e.center_y()));
        }
    }
    for k in 0..=scene.steps() {
        let e = scene.log_state(scene.sdc, k);
        if usable(&e) {
            pts.push(scene.local(e.center_x(), e.center_y()));
        }
    }
    // Bounds in the view's (forward, left) axes.
    let (sn, cs) = h0.sin_cos();
    let fl: Vec<(f64, f64)> =
        pts.iter().map(|p| (cs * p[0] + sn * p[1], -sn * p[0] + cs * p[1])).collect();
    let lo_f = fl.iter().map(|v| v.0).fold(f64::INFINITY, f64::min);
    let hi_f = fl.iter().map(|v| v.0).fold(f64::NEG_INFINITY, f64::max);
    let lo_l = fl.iter().map(|v| v.1).fold(f64::INFINITY, f64::min);
    let hi_l = fl.iter().map(|v| v.1).fold(f64::NEG_INFINITY, f64::max);
    let (cf, cl) = (0.5 * (lo_f + hi_f), 0.5 * (lo_l + hi_l));
    let extent = ((hi_f - lo_f).max(hi_l - lo_l) + 30.0).max(50.0);
    let px_per_m = size as f32 / extent as f32;
    let half = size as f32 / 2.0;
    // The pixel of the local origin: the centre (cf, cl) maps to the middle of the panel.
    View {
        origin_px: [half + cl as f32 * px_per_m, half + cf as f32 * px_per_m],
        px_per_m,
        heading: h0,
    }
}

/// One panel of `r` at step `k`.
fn panel(
    scene: &Scene<'_>,
    r: &Rollout,
    method: Method,
    k: usize,
    view: View,
    size: usize,
) -> Image {
    let mut c = Canvas::new(size, size, crate::render::BACKGROUND, view);
    let px = (view.px_per_m * 0.15).clamp(1.0, 2.5);
    let to_local = |x: f64, y: f64| scene.local(x, y);
    c.map(scene.log, to_local, scene.start + k, px);
    // The logged ego: dashed path and a ghost box now.
    let log_path: Vec<[f64; 2]> = (0..=scene.steps())
        .map(|i| scene.log_state(scene.sdc, i))
        .filter(usable)
        .map(|s| scene.local(s.center_x(), s.center_y()))
        .collect();
    c.line(&log_path, LOG, 0.9, px * 1.2, Some([6.0 * px, 4.0 * px]));
    let k = k.min(r.states.len() - 1);
    let now = &r.states[k];
    let sdc = &now[scene.sdc];
    let ghost = scene.log_state(scene.sdc, k);
    if usable(&ghost) {
        let p = scene.local(ghost.center_x(), ghost.center_y());
        let size = [f64::from(ghost.length()), f64::from(ghost.width())];
        c.oriented_box(p, f64::from(ghost.heading()), size, LOG, 0.15, LOG, px);
    }
    // Agents.
    for (t, s) in now.iter().enumerate() {
        if t == scene.sdc || !usable(s) {
            continue;
        }
        let col: Rgb = class_colour(class_of(scene.log.tracks[t].object_type()));
        let p = scene.local(s.center_x(), s.center_y());
        let size = [f64::from(s.length()), f64::from(s.width())];
        c.oriented_box(p, f64::from(s.heading()), size, col, 0.45, col, px);
    }
    // The ego's trail, the plan of the last replan, the ego.
    let trail: Vec<[f64; 2]> = r.states[..=k]
        .iter()
        .map(|s| scene.local(s[scene.sdc].center_x(), s[scene.sdc].center_y()))
        .collect();
    c.line(&trail, TRAIL, 0.9, px * 1.5, None);
    let colour = if method == Method::Opgp { OPGP } else { VANILLA_IL };
    let marker = if method == Method::Opgp { Marker::Disc } else { Marker::Square };
    if let Some((_, route)) = r.routes.iter().rev().find(|(k0, _)| *k0 <= k) {
        c.line(route, crate::render::ROUTE, 0.6, px, None);
    }
    if let Some((_, pts)) = r.plans.iter().rev().find(|(k0, _)| *k0 <= k) {
        c.plan(pts, SIM_DT_S as f32, colour, marker, px * 1.5);
    }
    let overlapping = Obstacle::of(sdc, scene.origin, scene.sdc, true, true).is_some_and(|e| {
        now.iter().enumerate().any(|(t, s)| {
            t != scene.sdc
                && Obstacle::of(s, scene.origin, t, false, true).is_some_and(|o| {
                    dist(o.center, e.center) <= o.radius + e.radius && o.bx.overlaps(&e.bx)
                })
        })
    });
    let p = scene.local(sdc.center_x(), sdc.center_y());
    let size = [f64::from(sdc.length()), f64::from(sdc.width())];
    let fill = if overlapping { [255, 40, 40] } else { [255, 255, 255] };
    c.oriented_box(p, f64::from(sdc.heading()), size, fill, 1.0, [255, 40, 40], px * 1.2);
    let unit = text_unit(3);
    let items = [
        ("EGO", [255, 255, 255]),
        ("LOG EGO", LOG),
        ("TRAIL", TRAIL),
        ("PLAN", colour),
        ("ROUTE", crate::render::ROUTE),
    ];
    c.legend(&items, unit, false);
    c.time_bar(8.0 * unit * items.len() as f32 + 4.0, 5.0, unit, false);
    c.legend(&crate::render::SCENE_LEGEND[..3], unit, true);
    c.scale_bar(unit);
    let t = k as f64 * SIM_DT_S;
    let name = match method {
        Method::Opgp => "OPGP",
        Method::VanillaIl => "VANILLA-IL",
        Method::ConstantVelocity => "CONSTANT VELOCITY",
        Method::Log => "LOG",
    };
    c.label(&format!("{name}  T = {t:.1} S{}", if overlapping { "  OVERLAP" } else { "" }), unit);
    c.into_image()
}

/// The frames of the rollouts of `methods` side by side, every [`FRAME_STEPS`] steps,
/// `size` px per panel.
pub fn rollout_frames(
    scene: &Scene<'_>,
    rollouts: &[Rollout],
    methods: &[Method],
    size: usize,
) -> Vec<Image> {
    let chosen: Vec<(&Rollout, Method)> =
        methods.iter().filter_map(|&m| rollouts.get(m.index()).map(|r| (r, m))).collect();
    let refs: Vec<&Rollout> = chosen.iter().map(|(r, _)| *r).collect();
    let view = view_of(scene, &refs, size);
    let last = refs.iter().map(|r| r.states.len().saturating_sub(1)).max().unwrap_or(0);
    let mut frames = Vec::new();
    let mut k = 0;
    loop {
        let mut img: Option<Image> = None;
        for (r, m) in &chosen {
            let p = panel(scene, r, *m, k, view, size);
            img = Some(match img {
                None => p,
                Some(prev) => prev.beside(&p, 4),
            });
        }
        if let Some(i) = img {
            frames.push(i);
        }
        if k >= last {
            break;
        }
        k = (k + FRAME_STEPS).min(last);
    }
    frames
}

/// Writes the Vanilla-IL and OPGP rollouts of a scene as an animated PNG at `path`.
pub fn write_rollouts(
    path: &Path,
    scene: &Scene<'_>,
    rollouts: &[Rollout],
    size: usize,
) -> std::io::Result<()> {
    let frames = rollout_frames(scene, rollouts, &[Method::VanillaIl, Method::Opgp], size);
    write_apng(path, &frames, (FRAME_STEPS as f64 * SIM_DT_S) as f32)
}

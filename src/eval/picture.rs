//! Pictures of evaluated scenes: [`crate::render::render_scene`] three times, with the logged,
//! the network's and stage 2's occupancy (flow-warped, thresholded, the SDC's own cells
//! cleared), and the plans on top of each (the k network plans thin, the
//! top-scoring one and the refined one bold, the logged future dotted).

use crate::features::{FeatureConfig, Sample};
use crate::render::{Future, Image, legend, render_scene};
use crate::womd::Scenario;

use super::stage1::Plan;

/// Colour of the network's other plans.
pub const MODES: [u8; 3] = [150, 150, 150];
/// Colour of the top-scoring network plan (Vanilla-IL).
pub const VANILLA_IL: [u8; 3] = [255, 80, 80];
/// Colour of the refined plan (OPGP).
pub const OPGP: [u8; 3] = [255, 255, 255];
/// Colour of the logged future.
pub const LOG: [u8; 3] = [250, 220, 60];

/// Draws a square dot of `radius` pixels.
fn dot(img: &mut Image, x: f32, y: f32, radius: i64, c: [u8; 3]) {
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for yy in cy - radius..=cy + radius {
        for xx in cx - radius..=cx + radius {
            if xx >= 0 && yy >= 0 && (xx as usize) < img.width && (yy as usize) < img.height {
                let i = (yy as usize * img.width + xx as usize) * 3;
                img.rgb[i..i + 3].copy_from_slice(&c);
            }
        }
    }
}

/// Draws a polyline of ego-frame points (x forward, y left) as densely spaced dots.
pub fn draw_path(
    img: &mut Image,
    cfg: &FeatureConfig,
    scale: usize,
    pts: &[[f32; 2]],
    radius: i64,
    c: [u8; 3],
    step_px: f32,
) {
    let g = &cfg.grid;
    let s = scale.max(1) as f32;
    let px = |p: [f32; 2]| {
        (
            (g.sdc_col as f32 - p[1] * g.pixels_per_meter + 0.5) * s,
            (g.sdc_row as f32 - p[0] * g.pixels_per_meter + 0.5) * s,
        )
    };
    let mut prev = px([0.0, 0.0]);
    for &p in pts {
        let q = px(p);
        let n = (((q.0 - prev.0).hypot(q.1 - prev.1) / step_px.max(0.5)).ceil() as usize)
            .clamp(1, 10_000);
        for i in 1..=n {
            let t = i as f32 / n as f32;
            dot(img, prev.0 + (q.0 - prev.0) * t, prev.1 + (q.1 - prev.1) * t, radius, c);
        }
        prev = q;
    }
}

/// The scene with its plans, three panels side by side: the logged future occupancy, the
/// network's `predicted` occupancy and `refiner_input`, what stage 2 refined against (both
/// `[4][5][H][W]`); on each `modes` (all network plans), `top` (Vanilla-IL), `refined`
/// (OPGP) and the logged future of `sample`. Boxes from `scenario` where given
/// ([`render_scene`]).
#[allow(clippy::too_many_arguments, reason = "one picture of one scene: every input is drawn")]
pub fn plan_picture(
    scenario: Option<&Scenario>,
    sample: &Sample,
    cfg: &FeatureConfig,
    scale: usize,
    predicted: &[f32],
    refiner_input: &[f32],
    modes: &[Plan],
    top: &Plan,
    refined: &Plan,
) -> Image {
    let xy = |p: &Plan| p.iter().map(|q| [q[0], q[1]]).collect::<Vec<_>>();
    let log: Vec<[f32; 2]> = (0..sample.ego_future_valid.len())
        .filter(|&k| sample.ego_future_valid[k] != 0)
        .map(|k| [sample.ego_future[k * 5], sample.ego_future[k * 5 + 1]])
        .collect();
    let panel = |future: Future<'_>, label: &str| {
        let mut img = render_scene(scenario, sample, cfg, scale, future);
        for m in modes {
            draw_path(&mut img, cfg, scale, &xy(m), 0, MODES, 1.0);
        }
        draw_path(&mut img, cfg, scale, &log, 0, LOG, 6.0);
        draw_path(&mut img, cfg, scale, &xy(top), 1, VANILLA_IL, 1.0);
        draw_path(&mut img, cfg, scale, &xy(refined), 1, OPGP, 1.0);
        legend(
            &mut img,
            &[("MODES", MODES), ("IL", VANILLA_IL), ("OPGP", OPGP), ("LOG", LOG)],
            scale,
            true,
        );
        img.label(label, scale);
        img
    };
    panel(Future::Logged, "LOGGED")
        .beside(&panel(Future::Predicted(predicted), "NETWORK"), 4)
        .beside(&panel(Future::Predicted(refiner_input), "STAGE 2 INPUT"), 4)
}

/// Runs stage 1 and stage 2 on one scenario at `anchor` and draws it: the scene, the k
/// network plans, the top-scoring one, the refined one and the logged future.
pub fn plan_scene(
    scenario: &Scenario,
    features: &FeatureConfig,
    anchor: usize,
    stage1: &dyn super::Stage1,
    refiner: &crate::refine::Refiner<'_>,
    config: &super::EvalConfig,
    scale: usize,
) -> Result<Image, super::EvalError> {
    let featurising =
        |e| super::EvalError::Shape(format!("featurising {}: {e}", scenario.scenario_id()));
    // Validated like every scenario; the picture draws the repaired scene the network saw.
    let valid = crate::features::validate(scenario, features).map_err(featurising)?;
    let sample = crate::features::sample_at(&valid, features, anchor).map_err(featurising)?;
    plan_sample(Some(valid.scenario()), &sample, features, stage1, refiner, config, scale)
}

/// [`plan_scene`] for a sample (e.g. read from a cache), with boxes from `scenario` where
/// given.
pub fn plan_sample(
    scenario: Option<&Scenario>,
    sample: &Sample,
    features: &FeatureConfig,
    stage1: &dyn super::Stage1,
    refiner: &crate::refine::Refiner<'_>,
    config: &super::EvalConfig,
    scale: usize,
) -> Result<Image, super::EvalError> {
    let samples = std::slice::from_ref(sample);
    let pred = super::stage1::predict_checked(stage1, samples)?;
    let batch = super::build_refine_batch(samples, &pred, config)?.batch;
    let top = *pred.top_plan(0);
    // A scene without a usable route has nothing to refine: draw the network plan as refined
    // and the network's own occupancy.
    let (refined, predicted) = if batch.is_empty() {
        (top, pred.occupancy_of(0).to_vec())
    } else {
        let plan = refiner.refine(&batch)?.plans.first().map(|p| p.plan).unwrap_or(top);
        (plan, stage2_as_classes(batch.occupancy_of(0), pred.occupancy_len()))
    };
    Ok(plan_picture(
        scenario,
        sample,
        features,
        scale,
        pred.occupancy_of(0),
        &predicted,
        pred.plans_of(0),
        &top,
        &refined,
    ))
}

/// Stage 2's combined u8 occupancy `[6][H][W]` drawn in the network's `[4][5][H][W]` layout:
/// the predicted frames as the first class (the combination has no classes left).
fn stage2_as_classes(occupancy: &[u8], len: usize) -> Vec<f32> {
    let frames = crate::shapes::N_PRED_FRAMES;
    let n = len / (crate::shapes::N_CLASSES * frames);
    let mut out = vec![0.0f32; len];
    for (o, &v) in out[..frames * n].iter_mut().zip(&occupancy[n..]) {
        *o = f32::from(v) / 255.0;
    }
    out
}

//! Pictures of evaluated scenes: [`crate::render::scene_canvas`] three times, with the logged,
//! the network's and stage 2's occupancy (flow-warped, thresholded, the SDC's own cells
//! cleared), and the plans on top of each: the k network plans as thin grey lines, the
//! chosen one (Vanilla-IL: red casing, square marks every second) and the refined one
//! (OPGP: white casing, discs), both coloured by time inside, the logged future as a dashed
//! yellow line; a time colour bar, the legends and a metre scale bar.

use crate::features::{FeatureConfig, Sample};
use crate::render::{Canvas, Future, Image, Marker, Rgb, SCENE_LEGEND, scene_canvas, text_unit};
use crate::shapes::PLAN_DT_S;
use crate::womd::Scenario;

use super::stage1::Plan;

/// Colour of the network's other plans.
pub const MODES: Rgb = [150, 150, 150];
/// Colour of the chosen network plan (Vanilla-IL).
pub const VANILLA_IL: Rgb = [255, 80, 80];
/// Colour of the refined plan (OPGP).
pub const OPGP: Rgb = [255, 255, 255];
/// Colour of the logged future.
pub const LOG: Rgb = [250, 220, 60];

/// A plan's points (ego frame) with the ego (the origin) first.
pub fn plan_points(p: &Plan) -> Vec<[f64; 2]> {
    std::iter::once([0.0, 0.0])
        .chain(p.iter().map(|q| [f64::from(q[0]), f64::from(q[1])]))
        .collect()
}

/// The scene with its plans, three panels side by side: the logged future occupancy, the
/// network's `predicted` occupancy and `refiner_input`, what stage 2 refined against (both
/// `[4][5][H][W]`); on each `modes` (all network plans), `top` (Vanilla-IL), `refined`
/// (OPGP) and the logged future of `sample`. Boxes from `scenario` where given
/// ([`scene_canvas`]).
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
    let log: Vec<[f64; 2]> = std::iter::once([0.0, 0.0])
        .chain((0..sample.ego_future_valid.len()).filter(|&k| sample.ego_future_valid[k] != 0).map(
            |k| [f64::from(sample.ego_future[k * 5]), f64::from(sample.ego_future[k * 5 + 1])],
        ))
        .collect();
    let sf = scale.max(1) as f32;
    let unit = text_unit(scale);
    let panel = |future: Future<'_>, label: &str| {
        let mut c: Canvas = scene_canvas(scenario, sample, cfg, scale, future);
        for m in modes {
            c.line(&plan_points(m), MODES, 0.7, (0.3 * sf).max(1.0), None);
        }
        c.line(&log, LOG, 0.95, (0.45 * sf).max(1.5), Some([3.0 * sf, 2.0 * sf]));
        c.plan(&plan_points(top), PLAN_DT_S, VANILLA_IL, Marker::Square, (0.4 * sf).max(1.5));
        c.plan(&plan_points(refined), PLAN_DT_S, OPGP, Marker::Disc, (0.4 * sf).max(1.5));
        let items = [("MODES", MODES), ("IL", VANILLA_IL), ("OPGP", OPGP), ("LOG", LOG)];
        c.legend(&items, unit, false);
        c.time_bar(8.0 * unit * items.len() as f32 + 4.0, 5.0, unit, false);
        c.legend(&SCENE_LEGEND[..5], unit, true);
        c.scale_bar(unit);
        c.label(label, unit);
        c.into_image()
    };
    panel(Future::Logged, "LOGGED")
        .beside(&panel(Future::Predicted(predicted), "NETWORK"), 4)
        .beside(&panel(Future::Predicted(refiner_input), "STAGE 2 INPUT"), 4)
}

/// Runs stage 1 and stage 2 on one scenario at `anchor` and draws it: the scene, the k
/// network plans, the chosen one, the refined one and the logged future.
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
    let chosen = *pred.chosen_plan(0, config.plan_selection);
    // A scene without a usable route has nothing to refine: draw the network plan as refined
    // and the network's own occupancy.
    let (refined, predicted) = if batch.is_empty() {
        (chosen, pred.occupancy_of(0).to_vec())
    } else {
        let plan = refiner.refine(&batch)?.plans.first().map(|p| p.plan).unwrap_or(chosen);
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
        &chosen,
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

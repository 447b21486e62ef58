//! `opgp features`: rasterise one scenario and dump its grids as raw little-endian files.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::Context;
use opgp::features::raster::{CLASSES, rasterise};
use opgp::features::roadgraph::{ROADGRAPH_PLANES, render_roadgraph};
use opgp::features::{FeatureConfig, sample_at, validate};
use serde_json::json;

/// Rasterise one scenario (Waymo-exact occupancy, flow, road graph) and dump the grids.
///
/// Files in DIR (C order, row = image y with 0 at the top, u8 0/1 or f32 little-endian):
/// `{vehicles,pedestrians,cyclists}_observed_u8.bin` [K][H][W], `..._occluded_u8.bin` [K][H][W],
/// `..._flow_origin_u8.bin` [K][H][W], `..._flow_f32.bin` [K][H][W][2] (dx, dy backward, cells),
/// `history_u8.bin` [11][3][H][W], `history_ego_u8.bin` [11][H][W], `ego_future_u8.bin` [K][H][W],
/// `roadgraph_u8.bin` [9][H][W], and `summary.json` (per class and waypoint: observed_cells,
/// occluded_cells, flow_origin_cells, flow_nonzero_cells, flow_dx_sum, flow_dy_sum).
#[derive(clap::Args, Debug)]
pub struct FeaturesArgs {
    /// WOMD TFRecord file (or glob) holding the scenario.
    #[arg(long, value_name = "FILE")]
    pub input: String,
    /// Index of the scenario among the records read (0 = first).
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    /// Grid preset: `opgp` (128 x 128, 1.6 px/m, SDC at col 64 row 96, 5 waypoints at 1 s) or
    /// `challenge` (256 x 256, 3.2 px/m, SDC at col 128 row 192, 8 waypoints at 1 s).
    #[arg(long, default_value = "opgp", value_parser = ["opgp", "challenge"])]
    pub grid: String,
    /// A TOML `FeatureConfig` instead of a preset.
    #[arg(long, value_name = "FILE", conflicts_with = "grid")]
    pub config: Option<PathBuf>,
    /// Output folder (created).
    #[arg(long, value_name = "DIR")]
    pub dump: PathBuf,
}

/// Loads the config of `--config` or the preset of `--grid`.
pub fn load_config(config: Option<&Path>, preset: &str) -> anyhow::Result<FeatureConfig> {
    match config {
        Some(p) => {
            let text = fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing feature config {}", p.display()))
        }
        None => {
            FeatureConfig::preset(preset).with_context(|| format!("unknown grid preset {preset:?}"))
        }
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Runs the subcommand.
pub fn run(args: FeaturesArgs) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref(), &args.grid)?;
    let original = super::scenario_at(&args.input, args.index)?;
    // Validated like every scenario on its way to features; the dump shows the repaired one.
    let valid = validate(&original, &cfg)
        .with_context(|| format!("scenario {} fails validation", original.scenario_id()))?;
    for (reason, n) in valid.repairs().iter() {
        eprintln!("repaired: {n} x {reason}");
    }
    let scenario = valid.scenario();
    let anchor = scenario.current_time_index() as usize;
    let (frame, _, r) = rasterise(scenario, &cfg, anchor)
        .with_context(|| format!("scenario {}", scenario.scenario_id()))?;
    let rg = render_roadgraph(scenario, &frame, &cfg.grid, anchor);
    // The vector side and the route, summarised (a failure here does not stop the dump).
    let vectors = match sample_at(&valid, &cfg, anchor) {
        Ok(s) => {
            let r = &s.route;
            json!({
                "agents": s.agents.track.iter().filter(|&&t| t >= 0).count(),
                "route_lanes": (0..cfg.vectors.route_lanes).filter(|l| s.lanes.valid[l * cfg.vectors.lane_points] == 1).count(),
                "crosswalks": s.crosswalks.valid.iter().filter(|&&v| v == 1).count(),
                "route_stations": r.len(),
                "route_ego_index": r.ego_index,
                "route_end_xy": [r.x.last(), r.y.last()],
                "red_light_s": r.red_light_s(),
                "route_crosswalk_stations": r.crosswalk.iter().filter(|&&c| c == 1).count(),
                "route_speed_limit_at_ego": r.speed_limit.get(r.ego_index as usize),
            })
        }
        Err(e) => json!({ "error": e.to_string() }),
    };
    fs::create_dir_all(&args.dump).with_context(|| format!("creating {}", args.dump.display()))?;
    let (h, w, k_n) = (cfg.grid.height, cfg.grid.width, cfg.num_waypoints);
    let hw = h * w;
    let write = |name: &str, bytes: &[u8]| -> anyhow::Result<()> {
        let p = args.dump.join(name);
        fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))
    };
    let mut classes = serde_json::Map::new();
    for (c, name) in CLASSES.iter().enumerate() {
        let mut obs = Vec::with_capacity(k_n * hw);
        let mut occ = Vec::with_capacity(k_n * hw);
        let mut origin = Vec::with_capacity(k_n * hw);
        let mut flow = Vec::with_capacity(k_n * hw * 2);
        let mut per_k = Vec::new();
        for k in 0..k_n {
            let p = k * 3 + c;
            obs.extend(r.observed.plane_u8(p));
            occ.extend(r.occluded.plane_u8(p));
            origin.extend(r.flow_origin.plane_u8(p));
            let f = &r.flow[p * hw * 2..(p + 1) * hw * 2];
            flow.extend_from_slice(f);
            let nz = f.chunks_exact(2).filter(|d| d[0] != 0.0 || d[1] != 0.0).count();
            let dx: f64 = f.iter().step_by(2).map(|&v| f64::from(v)).sum();
            let dy: f64 = f.iter().skip(1).step_by(2).map(|&v| f64::from(v)).sum();
            per_k.push(json!({
                "k": k,
                "observed_cells": r.observed.count(p),
                "occluded_cells": r.occluded.count(p),
                "flow_origin_cells": r.flow_origin.count(p),
                "flow_nonzero_cells": nz,
                "flow_dx_sum": dx,
                "flow_dy_sum": dy,
            }));
        }
        write(&format!("{name}_observed_u8.bin"), &obs)?;
        write(&format!("{name}_occluded_u8.bin"), &occ)?;
        write(&format!("{name}_flow_origin_u8.bin"), &origin)?;
        write(&format!("{name}_flow_f32.bin"), &f32_bytes(&flow))?;
        let current = r.history.count((cfg.history_steps - 1) * 3 + c);
        classes
            .insert((*name).to_string(), json!({ "current_cells": current, "waypoints": per_k }));
    }
    write("history_u8.bin", &r.history.to_u8())?;
    write("history_ego_u8.bin", &r.history_ego.to_u8())?;
    write("history_flow_f32.bin", &f32_bytes(&r.history_flow))?;
    write("ego_future_u8.bin", &r.ego_future.to_u8())?;
    write("roadgraph_u8.bin", &rg.to_u8())?;
    let summary = json!({
        "scenario_id": scenario.scenario_id(),
        "anchor_step": anchor,
        "grid": { "height": h, "width": w, "sdc_row": cfg.grid.sdc_row, "sdc_col": cfg.grid.sdc_col,
                  "pixels_per_meter": cfg.grid.pixels_per_meter, "num_waypoints": k_n,
                  "waypoint_steps": cfg.waypoint_steps },
        "sdc_current": { "x": frame.x32, "y": frame.y32, "bbox_yaw": frame.heading },
        "roadgraph_planes": ROADGRAPH_PLANES,
        "classes": classes,
        "vectors": vectors,
    });
    write("summary.json", serde_json::to_string_pretty(&summary)?.as_bytes())?;
    eprintln!(
        "wrote {} grids of scenario {} to {}",
        cfg.grid.height,
        scenario.scenario_id(),
        args.dump.display()
    );
    Ok(())
}

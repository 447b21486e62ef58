//! Road-graph raster: lanes, road lines, road edges and crosswalks drawn as line segments
//! (not vertices only, the published code's bug) on the same grid as the occupancy, with lane
//! type and the anchor step's traffic-light state as separate binary planes.

use std::collections::HashMap;

use crate::womd::proto::{Scenario, map_feature::FeatureData, traffic_signal_lane_state::State};

use super::GridConfig;
use super::frame::EgoFrame;
use super::raster::BitPlanes;

/// Plane names of the road-graph raster, in order.
pub const ROADGRAPH_PLANES: [&str; 9] = [
    "lane",           // lane centre lines: undefined, freeway, surface street
    "bike_lane",      // bike-lane centre lines
    "line_white",     // road lines: unknown and white types (0-3)
    "line_yellow",    // road lines: yellow types (4-8)
    "road_edge",      // road edges (boundary and median)
    "crosswalk",      // crosswalk polygon outlines
    "signal_stop",    // lanes under a red signal (stop, arrow stop, flashing stop)
    "signal_caution", // lanes under yellow (caution, arrow caution, flashing caution)
    "signal_go",      // lanes under green (go, arrow go)
];

/// Number of road-graph planes.
pub const NUM_ROADGRAPH_PLANES: usize = ROADGRAPH_PLANES.len();

/// Signal state per lane id at `step` (empty when the scenario has no signal data there).
pub fn lane_signals(scenario: &Scenario, step: usize) -> HashMap<i64, State> {
    let mut m = HashMap::new();
    if let Some(d) = scenario.dynamic_map_states.get(step) {
        for ls in &d.lane_states {
            if let Some(lane) = ls.lane {
                let st = ls.state();
                m.insert(lane, st);
            }
        }
    }
    m
}

/// Plane index of a signal state (None for unknown).
fn signal_plane(s: State) -> Option<usize> {
    use State::*;
    match s {
        LaneStateStop | LaneStateArrowStop | LaneStateFlashingStop => Some(6),
        LaneStateCaution | LaneStateArrowCaution | LaneStateFlashingCaution => Some(7),
        LaneStateGo | LaneStateArrowGo => Some(8),
        LaneStateUnknown => None,
    }
}

/// Draws polylines into planes of a grid.
struct Painter<'a> {
    frame: &'a EgoFrame,
    g: &'a GridConfig,
    out: BitPlanes,
}

impl Painter<'_> {
    fn to_cell(&self, x: f64, y: f64) -> (f32, f32) {
        let (gx, gy) = self.frame.to_grid_frame(x as f32, y as f32);
        let p = self.g.pixels_per_meter;
        (gx * p + self.g.sdc_col as f32, -gy * p + self.g.sdc_row as f32)
    }

    /// Draws the segment a → b into `planes` (every cell the segment passes within half a cell of).
    fn segment(&mut self, a: (f32, f32), b: (f32, f32), planes: &[usize]) {
        let (w, h) = (self.g.width as f32, self.g.height as f32);
        if (a.0 < -1.0 && b.0 < -1.0)
            || (a.1 < -1.0 && b.1 < -1.0)
            || (a.0 > w && b.0 > w)
            || (a.1 > h && b.1 > h)
        {
            return;
        }
        let n = ((a.0 - b.0).abs().max((a.1 - b.1).abs()) * 2.0).ceil().min(1e5) as usize + 1;
        for i in 0..=n {
            let t = i as f32 / n as f32;
            let c = (a.0 + (b.0 - a.0) * t).round_ties_even();
            let r = (a.1 + (b.1 - a.1) * t).round_ties_even();
            if c >= 0.0 && r >= 0.0 && c < w && r < h {
                for &p in planes {
                    self.out.set(p, r as usize, c as usize);
                }
            }
        }
    }

    fn polyline(&mut self, pts: impl Iterator<Item = (f64, f64)>, closed: bool, planes: &[usize]) {
        let cells: Vec<(f32, f32)> = pts.map(|(x, y)| self.to_cell(x, y)).collect();
        for w in cells.windows(2) {
            self.segment(w[0], w[1], planes);
        }
        if let (true, Some(&first), Some(&last)) = (closed, cells.first(), cells.last())
            && cells.len() > 2
        {
            self.segment(last, first, planes);
        }
        if cells.len() == 1 {
            self.segment(cells[0], cells[0], planes);
        }
    }
}

/// Renders the road graph at the anchor step: `[NUM_ROADGRAPH_PLANES]` planes.
pub fn render_roadgraph(
    scenario: &Scenario,
    frame: &EgoFrame,
    g: &GridConfig,
    anchor: usize,
) -> BitPlanes {
    let signals = lane_signals(scenario, anchor);
    let mut p = Painter { frame, g, out: BitPlanes::new(NUM_ROADGRAPH_PLANES, g.height, g.width) };
    for f in &scenario.map_features {
        let Some(data) = &f.feature_data else { continue };
        match data {
            FeatureData::Lane(l) => {
                let mut planes = vec![if l.r#type() as i32 == 3 { 1 } else { 0 }];
                if let Some(sp) =
                    f.id.and_then(|id| signals.get(&id)).and_then(|s| signal_plane(*s))
                {
                    planes.push(sp);
                }
                p.polyline(l.polyline.iter().map(|q| (q.x(), q.y())), false, &planes);
            }
            FeatureData::RoadLine(l) => {
                let plane = if (4..=8).contains(&(l.r#type() as i32)) { 3 } else { 2 };
                p.polyline(l.polyline.iter().map(|q| (q.x(), q.y())), false, &[plane]);
            }
            FeatureData::RoadEdge(e) => {
                p.polyline(e.polyline.iter().map(|q| (q.x(), q.y())), false, &[4])
            }
            FeatureData::Crosswalk(c) => {
                p.polyline(c.polygon.iter().map(|q| (q.x(), q.y())), true, &[5])
            }
            _ => {}
        }
    }
    p.out
}

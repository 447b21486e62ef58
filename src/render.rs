//! PNG pictures of a scene: road graph, agents (current boxes and history trails), future
//! occupancy per class in colour (faded with time), and the reference route.
//!
//! The picture is the sample's BEV grid upscaled by an integer factor, SDC facing up. Colours
//! (also drawn as a legend in the top-left corner): vehicles blue, pedestrians magenta,
//! cyclists green, occluded orange; the SDC is white with a red outline; the route is cyan
//! with the red-light stop as a red bar; history trails are yellow.

use std::io::BufWriter;
use std::path::Path;

use crate::features::frame::EgoFrame;
use crate::features::vectors::{AGENT_FEATURES, AGENT_TYPES};
use crate::features::{FeatureConfig, Sample};
use crate::womd::proto::Scenario;

/// An RGB image.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Row-major RGB bytes.
    pub rgb: Vec<u8>,
}

/// An RGB colour.
pub type Rgb = [u8; 3];
const VEHICLE: Rgb = [60, 120, 255];
const PEDESTRIAN: Rgb = [230, 60, 220];
const CYCLIST: Rgb = [60, 220, 90];
const OCCLUDED: Rgb = [255, 150, 30];
const ROUTE: Rgb = [0, 230, 230];
const TRAIL: Rgb = [250, 220, 60];

impl Image {
    fn new(width: usize, height: usize, bg: Rgb) -> Self {
        Self { width, height, rgb: bg.iter().copied().cycle().take(width * height * 3).collect() }
    }

    fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f32) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        for (dst, &src) in self.rgb[i..i + 3].iter_mut().zip(&c) {
            let v = f32::from(*dst) * (1.0 - alpha) + f32::from(src) * alpha;
            *dst = v.round().clamp(0.0, 255.0) as u8;
        }
    }

    fn line(&mut self, a: (f32, f32), b: (f32, f32), c: Rgb, width: f32) {
        let n = ((a.0 - b.0).abs().max((a.1 - b.1).abs()).ceil() as usize).clamp(1, 100_000);
        let r = (width / 2.0).max(0.5);
        for i in 0..=n {
            let t = i as f32 / n as f32;
            let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
            let ri = r.ceil() as i64;
            for dy in -ri..=ri {
                for dx in -ri..=ri {
                    if ((dx * dx + dy * dy) as f32) <= r * r {
                        self.blend(x.round() as i64 + dx, y.round() as i64 + dy, c, 1.0);
                    }
                }
            }
        }
    }

    /// Fills a convex polygon (scanline over its bounding box).
    fn fill_convex(&mut self, pts: &[(f32, f32)], c: Rgb, alpha: f32) {
        let (x0, x1) = pts.iter().fold((f32::MAX, f32::MIN), |m, p| (m.0.min(p.0), m.1.max(p.0)));
        let (y0, y1) = pts.iter().fold((f32::MAX, f32::MIN), |m, p| (m.0.min(p.1), m.1.max(p.1)));
        let inside = |x: f32, y: f32| {
            let n = pts.len();
            let mut sign = 0.0f32;
            for i in 0..n {
                let (a, b) = (pts[i], pts[(i + 1) % n]);
                let cr = (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0);
                if cr != 0.0 {
                    if sign == 0.0 {
                        sign = cr.signum();
                    } else if cr.signum() != sign {
                        return false;
                    }
                }
            }
            true
        };
        for y in (y0.floor() as i64).max(0)..=(y1.ceil() as i64).min(self.height as i64) {
            for x in (x0.floor() as i64).max(0)..=(x1.ceil() as i64).min(self.width as i64) {
                if inside(x as f32 + 0.5, y as f32 + 0.5) {
                    self.blend(x, y, c, alpha);
                }
            }
        }
    }

    /// `self` and `other` side by side with a `gap` of background between (heights may differ).
    pub fn beside(&self, other: &Image, gap: usize) -> Image {
        let mut out =
            Image::new(self.width + gap + other.width, self.height.max(other.height), [0, 0, 0]);
        for (img, x0) in [(self, 0), (other, self.width + gap)] {
            for y in 0..img.height {
                let src = &img.rgb[y * img.width * 3..(y + 1) * img.width * 3];
                let d = (y * out.width + x0) * 3;
                out.rgb[d..d + src.len()].copy_from_slice(src);
            }
        }
        out
    }

    /// Writes `label` in the bottom-left corner on a dark box, sized for `scale`.
    pub fn label(&mut self, label: &str, scale: usize) {
        let u = (scale as i64).clamp(1, 3);
        let (w, h) = ((6 + 4 * label.len() as i64) * u, 9 * u);
        let y0 = self.height as i64 - h;
        self.fill_convex(
            &[
                (0.0, y0 as f32),
                (w as f32, y0 as f32),
                (w as f32, self.height as f32),
                (0.0, self.height as f32),
            ],
            [0, 0, 0],
            0.6,
        );
        text(self, 3 * u, y0 + 2 * u, label, [235, 235, 235], u);
    }

    /// Writes the image as an 8-bit RGB PNG, atomically ([`crate::atomic_file`]).
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(
                BufWriter::new(&mut bytes),
                self.width as u32,
                self.height as u32,
            );
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(std::io::Error::other)?;
            w.write_image_data(&self.rgb).map_err(std::io::Error::other)?;
            w.finish().map_err(std::io::Error::other)?;
        }
        crate::atomic_file::write(path, &bytes)
    }
}

/// 3 × 5 glyphs for the legend (bits row by row, MSB = left).
fn glyph(c: char) -> [u8; 5] {
    match c {
        'A' => [2, 5, 7, 5, 5],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [5, 7, 7, 7, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'Y' => [5, 5, 2, 2, 2],
        '2' => [6, 1, 2, 4, 7],
        _ => [0; 5],
    }
}

fn text(img: &mut Image, x: i64, y: i64, s: &str, c: Rgb, px: i64) {
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        for (r, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits >> (2 - col) & 1 == 1 {
                    for dy in 0..px {
                        for dx in 0..px {
                            img.blend(
                                x + (i as i64 * 4 + col) * px + dx,
                                y + r as i64 * px + dy,
                                c,
                                1.0,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Which future occupancy a picture shows.
#[derive(Clone, Copy, Debug)]
pub enum Future<'a> {
    /// The logged future: the sample's targets (SDC cells left out).
    Logged,
    /// Probabilities `[4][K][H][W]` (vehicle, pedestrian, cyclist, occluded; K frames on the
    /// sample's grid), drawn with opacity = probability, later frames fainter.
    Predicted(&'a [f32]),
}

/// Renders `sample` (built with `cfg`) at `scale` pixels per grid cell, with the `future`
/// occupancy. The current boxes
/// come from `scenario` (every valid track) where it is given, else from the sample's agent
/// vectors (the SDC and its nearest neighbours, what the network sees), e.g. for a sample
/// read back from a cache.
pub fn render_scene(
    scenario: Option<&Scenario>,
    sample: &Sample,
    cfg: &FeatureConfig,
    scale: usize,
    future: Future<'_>,
) -> Image {
    let g = &cfg.grid;
    let s = scale.max(1);
    let (w, h) = (g.width * s, g.height * s);
    let mut img = Image::new(w, h, [24, 24, 28]);
    let ppm = g.pixels_per_meter;
    // Ego metric (x forward, y left) → image pixel.
    let px = |x: f32, y: f32| {
        (
            (g.sdc_col as f32 - y * ppm + 0.5) * s as f32,
            (g.sdc_row as f32 - x * ppm + 0.5) * s as f32,
        )
    };
    let cell = |img: &mut Image, r: usize, c: usize, col: Rgb, a: f32| {
        for dy in 0..s {
            for dx in 0..s {
                img.blend((c * s + dx) as i64, (r * s + dy) as i64, col, a);
            }
        }
    };
    // Road graph: lanes grey, white / yellow lines, edges light, crosswalks pale, signals.
    let rg_colors: [(Rgb, f32); 9] = [
        ([90, 90, 100], 1.0),
        ([70, 110, 70], 1.0),
        ([200, 200, 200], 1.0),
        ([220, 190, 40], 1.0),
        ([150, 150, 160], 1.0),
        ([170, 170, 120], 0.8),
        ([230, 40, 40], 1.0),
        ([240, 200, 0], 1.0),
        ([40, 200, 60], 1.0),
    ];
    for (p, &(col, a)) in rg_colors.iter().enumerate() {
        for r in 0..g.height {
            for c in 0..g.width {
                if sample.roadgraph.get(p, r, c) {
                    cell(&mut img, r, c, col, a);
                }
            }
        }
    }
    // Future occupancy, later waypoints fainter; occluded on top.
    let k_n = sample.observed.planes / 3;
    let n = g.height * g.width;
    for k in (0..k_n).rev() {
        let fade = 0.75 - 0.5 * k as f32 / k_n.max(1) as f32;
        for (c, col) in [VEHICLE, PEDESTRIAN, CYCLIST, OCCLUDED].iter().enumerate() {
            for r in 0..g.height {
                for cc in 0..g.width {
                    let a = match future {
                        Future::Logged if c < 3 => f32::from(u8::from(
                            sample.observed.get(k * 3 + c, r, cc)
                                && !sample.ego_future_mask.get(k, r, cc),
                        )),
                        Future::Logged => f32::from(u8::from(
                            (0..3).any(|o| sample.occluded.get(k * 3 + o, r, cc)),
                        )),
                        Future::Predicted(p) => p
                            .get((c * k_n + k) * n + r * g.width + cc)
                            .copied()
                            .unwrap_or(0.0)
                            .clamp(0.0, 1.0),
                    };
                    if a > 0.0 {
                        cell(&mut img, r, cc, *col, fade * a);
                    }
                }
            }
        }
    }
    // Reference route and red-light stop.
    let rt = &sample.route;
    for i in 1..rt.len() {
        img.line(
            px(rt.x[i - 1], rt.y[i - 1]),
            px(rt.x[i], rt.y[i]),
            ROUTE,
            (s as f32 * 0.6).max(2.0),
        );
    }
    if let Some(i) = rt.red_light_station.map(|i| i as usize).filter(|&i| i < rt.len()) {
        let (x, y, yaw) = (rt.x[i], rt.y[i], rt.yaw[i]);
        let (nx, ny) = (-yaw.sin() * 2.0, yaw.cos() * 2.0);
        img.line(px(x - nx, y - ny), px(x + nx, y + ny), [255, 0, 0], s as f32);
    }
    // History trails.
    let a = &sample.agents;
    let t_n = cfg.history_steps;
    for ag in 0..a.track.len() {
        for t in 1..t_n {
            if a.valid[ag * t_n + t - 1] == 1 && a.valid[ag * t_n + t] == 1 {
                let p0 = (ag * t_n + t - 1) * 5;
                let p1 = (ag * t_n + t) * 5;
                img.line(
                    px(a.states[p0], a.states[p0 + 1]),
                    px(a.states[p1], a.states[p1 + 1]),
                    TRAIL,
                    (s as f32 * 0.3).max(1.0),
                );
            }
        }
    }
    // Current boxes (outline), SDC filled white.
    let draw_box = |img: &mut Image,
                    x: f64,
                    y: f64,
                    yaw: f64,
                    len: f64,
                    wid: f64,
                    class: Option<usize>,
                    is_sdc: bool| {
        let (hl, hw) = (len / 2.0, wid / 2.0);
        let (sn, cs) = yaw.sin_cos();
        let corners: Vec<(f32, f32)> = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)]
            .iter()
            .map(|&(u, v)| px((x + cs * u - sn * v) as f32, (y + sn * u + cs * v) as f32))
            .collect();
        let col = match class {
            Some(0) => VEHICLE,
            Some(1) => PEDESTRIAN,
            Some(2) => CYCLIST,
            _ => [160, 160, 160],
        };
        let (fill, alpha, edge) =
            if is_sdc { ([255, 255, 255], 1.0, [255, 40, 40]) } else { (col, 0.35, col) };
        img.fill_convex(&corners, fill, alpha);
        for i in 0..4 {
            img.line(corners[i], corners[(i + 1) % 4], edge, 1.0);
        }
    };
    let anchor = sample.anchor_step as usize;
    match scenario {
        Some(scenario) => {
            if let Ok(frame) = EgoFrame::of_scenario(scenario, anchor) {
                let sdc = scenario.sdc_track_index() as usize;
                for (ti, tr) in scenario.tracks.iter().enumerate() {
                    let Some(st) = tr.states.get(anchor).filter(|s| s.valid()) else { continue };
                    let (x, y) = frame.to_ego(st.center_x(), st.center_y());
                    let yaw = frame.heading_to_ego(f64::from(st.heading()));
                    let class = crate::features::raster::class_of(tr.object_type());
                    draw_box(
                        &mut img,
                        x,
                        y,
                        yaw,
                        f64::from(st.length()),
                        f64::from(st.width()),
                        class,
                        ti == sdc,
                    );
                }
            }
        }
        None => {
            // Agent 0 is the SDC; states are (x, y, vx, vy, heading) per step, the last the anchor.
            for ag in 0..a.track.len() {
                let o = (ag * t_n + t_n - 1) * AGENT_FEATURES;
                if a.track[ag] < 0
                    || a.valid.get(ag * t_n + t_n - 1) != Some(&1)
                    || a.states.len() < o + AGENT_FEATURES
                {
                    continue;
                }
                let st = &a.states[o..o + AGENT_FEATURES];
                let size = a.size.get(2 * ag..2 * ag + 2).unwrap_or(&[0.0, 0.0]);
                let class = a
                    .types
                    .get(ag * AGENT_TYPES..(ag + 1) * AGENT_TYPES)
                    .and_then(|t| t.iter().position(|&v| v != 0))
                    .filter(|&c| c < 3);
                draw_box(
                    &mut img,
                    f64::from(st[0]),
                    f64::from(st[1]),
                    f64::from(st[4]),
                    f64::from(size[0]),
                    f64::from(size[1]),
                    class,
                    ag == 0,
                );
            }
        }
    }
    let items = [
        ("VEH", VEHICLE),
        ("PED", PEDESTRIAN),
        ("CYC", CYCLIST),
        ("OCC", OCCLUDED),
        ("ROUTE", ROUTE),
        ("HIST", TRAIL),
    ];
    legend(&mut img, &items, s, false);
    img
}

/// Draws a legend box of coloured squares and names in the top-left corner (top-right with
/// `right`), sized for `scale` pixels per grid cell.
pub fn legend(img: &mut Image, items: &[(&str, Rgb)], scale: usize, right: bool) {
    let u = (scale as i64).clamp(1, 3);
    let chars = items.iter().map(|(n, _)| n.len()).max().unwrap_or(0) as i64;
    let (w, h) = (10 * u + 4 * u * chars, 8 * u * items.len() as i64 + 4);
    let x0 = if right { img.width as i64 - w } else { 0 };
    let (l, r) = (x0 as f32, (x0 + w) as f32);
    img.fill_convex(&[(l, 0.0), (r, 0.0), (r, h as f32), (l, h as f32)], [0, 0, 0], 0.6);
    for (i, (name, col)) in items.iter().enumerate() {
        let y = 3 + i as i64 * 8 * u;
        for dy in 0..5 * u {
            for dx in 0..5 * u {
                img.blend(x0 + 3 + dx, y + dy, *col, 1.0);
            }
        }
        text(img, x0 + 3 + 7 * u, y, name, [235, 235, 235], u);
    }
}

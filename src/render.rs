//! Pictures of scenes, drawn anti-aliased with tiny-skia: the map (vector lanes, lines, road
//! edges and crosswalks where the scenario is at hand, else the sample's road-graph raster),
//! agents as boxes with history trails, future occupancy per class (opacity = probability,
//! later frames fainter), the reference route, plans as points coloured by time, a legend and
//! a metre scale bar.
//!
//! Colours: vehicles blue, pedestrians magenta, cyclists green, occluded orange; the SDC is
//! white with a red outline; the route cyan with the red-light stop as a red bar; history
//! trails yellow. Time runs from dark violet (now) through teal to yellow ([`time_colour`]).
//!
//! [`Canvas`] is the drawing surface shared by `opgp render`, `opgp plan`, `eval
//! --render-worst` and the closed-loop rollouts ([`crate::eval::closed_loop::picture`]);
//! [`Image`] is its RGB result, written as PNG, or as an animated PNG with [`write_apng`].

use std::io::BufWriter;
use std::path::Path;

use tiny_skia::{
    Color, FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, Rect, Stroke, StrokeDash,
    Transform,
};

use crate::features::frame::EgoFrame;
use crate::features::vectors::{AGENT_FEATURES, AGENT_TYPES};
use crate::features::{FeatureConfig, Sample};
use crate::womd::proto::map_feature::FeatureData;
use crate::womd::proto::{Scenario, road_line::RoadLineType};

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
/// Vehicles.
pub const VEHICLE: Rgb = [70, 130, 255];
/// Pedestrians.
pub const PEDESTRIAN: Rgb = [235, 70, 225];
/// Cyclists.
pub const CYCLIST: Rgb = [70, 225, 100];
/// Occluded (future) occupancy.
pub const OCCLUDED: Rgb = [255, 150, 30];
/// The reference route.
pub const ROUTE: Rgb = [0, 220, 230];
/// History trails.
pub const TRAIL: Rgb = [250, 220, 60];
/// Objects of other types.
pub const OTHER: Rgb = [160, 160, 160];
/// Background.
pub const BACKGROUND: Rgb = [24, 24, 28];

impl Image {
    fn new(width: usize, height: usize, bg: Rgb) -> Self {
        Self { width, height, rgb: bg.iter().copied().cycle().take(width * height * 3).collect() }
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

    /// Writes the image as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        write_apng(path, std::slice::from_ref(self), 0.0)
    }
}

/// Writes `frames` (all of the first frame's size) as an animated PNG, `delay_s` per frame,
/// looping; one frame gives a plain PNG.
pub fn write_apng(path: &Path, frames: &[Image], delay_s: f32) -> std::io::Result<()> {
    let first = frames.first().ok_or_else(|| std::io::Error::other("no frames to write"))?;
    if frames.iter().any(|f| f.width != first.width || f.height != first.height) {
        return Err(std::io::Error::other("frames of different sizes"));
    }
    // Encoded in memory, then written atomically ([`crate::atomic_file`]): a killed run never
    // leaves a truncated picture.
    let mut bytes = Vec::new();
    {
        let mut enc =
            png::Encoder::new(BufWriter::new(&mut bytes), first.width as u32, first.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        if frames.len() > 1 {
            enc.set_animated(frames.len() as u32, 0).map_err(std::io::Error::other)?;
            let ms = (delay_s * 1000.0).round().clamp(1.0, 65_535.0) as u16;
            enc.set_frame_delay(ms, 1000).map_err(std::io::Error::other)?;
        }
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        for f in frames {
            w.write_image_data(&f.rgb).map_err(std::io::Error::other)?;
        }
        w.finish().map_err(std::io::Error::other)?;
    }
    crate::atomic_file::write(path, &bytes)
}

/// Colour of time `t` (s) on a `0..=t_max` scale: dark violet → blue → teal → green → yellow
/// (viridis' stops).
pub fn time_colour(t: f32, t_max: f32) -> Rgb {
    const STOPS: [Rgb; 6] = [
        [68, 1, 84],
        [65, 68, 135],
        [42, 120, 142],
        [34, 168, 132],
        [122, 209, 81],
        [253, 231, 37],
    ];
    let u = if t_max > 0.0 { (t / t_max).clamp(0.0, 1.0) } else { 0.0 } * (STOPS.len() - 1) as f32;
    let i = (u.floor() as usize).min(STOPS.len() - 2);
    let f = u - i as f32;
    std::array::from_fn(|c| {
        (f32::from(STOPS[i][c]) * (1.0 - f) + f32::from(STOPS[i + 1][c]) * f).round() as u8
    })
}

/// Text size in canvas pixels per glyph pixel for a picture scaled `scale` times.
pub fn text_unit(scale: usize) -> f32 {
    (scale as f32 * 0.5).clamp(2.0, 3.0)
}

/// Maps metres in a drawing frame to pixels: the frame's `heading` points up, `origin_px` is
/// the pixel of the frame's origin, `px_per_m` the scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// Pixel (x, y) of the metric origin.
    pub origin_px: [f32; 2],
    /// Pixels per metre.
    pub px_per_m: f32,
    /// Direction of the drawing frame that points up, rad.
    pub heading: f64,
}

impl View {
    /// The ego-frame view of a sample's grid at `scale` pixels per cell (x forward = up,
    /// y left = left; cell centres where the rasteriser puts them).
    pub fn of_grid(cfg: &FeatureConfig, scale: usize) -> Self {
        let g = &cfg.grid;
        let s = scale.max(1) as f32;
        Self {
            origin_px: [(g.sdc_col as f32 + 0.5) * s, (g.sdc_row as f32 + 0.5) * s],
            px_per_m: g.pixels_per_meter * s,
            heading: 0.0,
        }
    }

    /// Pixel of metric point `p`.
    pub fn px(&self, p: [f64; 2]) -> (f32, f32) {
        let (sn, cs) = self.heading.sin_cos();
        let fwd = cs * p[0] + sn * p[1];
        let left = -sn * p[0] + cs * p[1];
        (
            self.origin_px[0] - (left as f32) * self.px_per_m,
            self.origin_px[1] - (fwd as f32) * self.px_per_m,
        )
    }
}

/// A drawing surface: an opaque tiny-skia pixmap and its metric [`View`].
pub struct Canvas {
    pixmap: Pixmap,
    /// How metres map to pixels.
    pub view: View,
}

fn paint(c: Rgb, alpha: f32) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], (alpha.clamp(0.0, 1.0) * 255.0).round() as u8);
    p.anti_alias = true;
    p
}

impl Canvas {
    /// A `width` × `height` canvas filled with `bg` (at least 1 × 1).
    pub fn new(width: usize, height: usize, bg: Rgb, view: View) -> Self {
        let w = width.clamp(1, 16_384) as u32;
        let h = height.clamp(1, 16_384) as u32;
        let mut pixmap = Pixmap::new(w, h).expect("canvas size is clamped to 1..=16384");
        pixmap.fill(Color::from_rgba8(bg[0], bg[1], bg[2], 255));
        Self { pixmap, view }
    }

    /// A canvas holding `img` (identity view).
    pub fn from_image(img: &Image) -> Self {
        let view = View { origin_px: [0.0, 0.0], px_per_m: 1.0, heading: 0.0 };
        let mut c = Self::new(img.width, img.height, [0, 0, 0], view);
        for (px, rgb) in c.pixmap.data_mut().chunks_exact_mut(4).zip(img.rgb.chunks_exact(3)) {
            px[..3].copy_from_slice(rgb);
            px[3] = 255;
        }
        c
    }

    /// Width, px.
    pub fn width(&self) -> usize {
        self.pixmap.width() as usize
    }

    /// Height, px.
    pub fn height(&self) -> usize {
        self.pixmap.height() as usize
    }

    /// The RGB image (the pixmap is opaque, so premultiplied = straight colour).
    pub fn into_image(self) -> Image {
        let (width, height) = (self.width(), self.height());
        let rgb = self.pixmap.data().chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
        Image { width, height, rgb }
    }

    fn path(pts: &[(f32, f32)], close: bool) -> Option<tiny_skia::Path> {
        let mut pb = PathBuilder::new();
        let mut it = pts.iter().filter(|p| p.0.is_finite() && p.1.is_finite());
        let first = it.next()?;
        pb.move_to(first.0, first.1);
        for p in it {
            pb.line_to(p.0, p.1);
        }
        if close {
            pb.close();
        }
        pb.finish()
    }

    /// Fills the polygon of pixel points.
    pub fn fill_px(&mut self, pts: &[(f32, f32)], c: Rgb, alpha: f32) {
        if let Some(path) = Self::path(pts, true) {
            self.pixmap.fill_path(
                &path,
                &paint(c, alpha),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
        }
    }

    /// Strokes the polyline of pixel points, `width` px, dashed (on, off px) if given.
    pub fn stroke_px(
        &mut self,
        pts: &[(f32, f32)],
        c: Rgb,
        alpha: f32,
        width: f32,
        dash: Option<[f32; 2]>,
        close: bool,
    ) {
        let Some(path) = Self::path(pts, close) else { return };
        let mut stroke = Stroke {
            width,
            line_cap: LineCap::Round,
            line_join: LineJoin::Round,
            ..Stroke::default()
        };
        stroke.dash = dash.and_then(|d| StrokeDash::new(vec![d[0], d[1]], 0.0));
        self.pixmap.stroke_path(&path, &paint(c, alpha), &stroke, Transform::identity(), None);
    }

    /// Fills the polygon of metric points.
    pub fn fill(&mut self, pts: &[[f64; 2]], c: Rgb, alpha: f32) {
        let px: Vec<(f32, f32)> = pts.iter().map(|p| self.view.px(*p)).collect();
        self.fill_px(&px, c, alpha);
    }

    /// Strokes the polyline of metric points.
    pub fn line(
        &mut self,
        pts: &[[f64; 2]],
        c: Rgb,
        alpha: f32,
        width: f32,
        dash: Option<[f32; 2]>,
    ) {
        let px: Vec<(f32, f32)> = pts.iter().map(|p| self.view.px(*p)).collect();
        self.stroke_px(&px, c, alpha, width, dash, false);
    }

    /// A filled disc of `radius` px at metric point `p`, with an optional outline (colour,
    /// width px).
    pub fn dot(&mut self, p: [f64; 2], radius: f32, c: Rgb, outline: Option<(Rgb, f32)>) {
        let (x, y) = self.view.px(p);
        if let Some(path) = PathBuilder::from_circle(x, y, radius.max(0.5)) {
            self.pixmap.fill_path(
                &path,
                &paint(c, 1.0),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
            if let Some((oc, w)) = outline {
                let stroke = Stroke { width: w, ..Stroke::default() };
                self.pixmap.stroke_path(
                    &path,
                    &paint(oc, 1.0),
                    &stroke,
                    Transform::identity(),
                    None,
                );
            }
        }
    }

    /// A filled square of half-size `half` px at metric point `p`, with an optional outline.
    pub fn square(&mut self, p: [f64; 2], half: f32, c: Rgb, outline: Option<(Rgb, f32)>) {
        let (x, y) = self.view.px(p);
        let pts = [
            (x - half, y - half),
            (x + half, y - half),
            (x + half, y + half),
            (x - half, y + half),
        ];
        self.fill_px(&pts, c, 1.0);
        if let Some((oc, w)) = outline {
            self.stroke_px(&pts, oc, 1.0, w, None, true);
        }
    }

    /// An oriented box (metric centre, heading, length, width): filled at `alpha`, outlined.
    pub fn oriented_box(
        &mut self,
        c: [f64; 2],
        heading: f64,
        size: [f64; 2],
        fill: Rgb,
        alpha: f32,
        edge: Rgb,
        edge_px: f32,
    ) {
        let corners = crate::sim::geometry::box_corners(c, heading, size[0], size[1]);
        let px: Vec<(f32, f32)> = corners.iter().map(|p| self.view.px(*p)).collect();
        self.fill_px(&px, fill, alpha);
        self.stroke_px(&px, edge, 1.0, edge_px, None, true);
        // A short tick from the centre to the front shows the heading.
        let (s, co) = heading.sin_cos();
        let front = [c[0] + 0.5 * size[0] * co, c[1] + 0.5 * size[0] * s];
        self.line(&[c, front], edge, 0.8, (edge_px * 0.8).max(1.0), None);
    }

    /// A pixel-aligned rectangle (grid cells), `alpha` blended.
    pub fn rect_px(&mut self, x: f32, y: f32, w: f32, h: f32, c: Rgb, alpha: f32) {
        if let Some(r) = Rect::from_xywh(x, y, w, h) {
            let mut p = paint(c, alpha);
            p.anti_alias = false;
            self.pixmap.fill_rect(r, &p, Transform::identity(), None);
        }
    }

    /// Text in the 3 × 5 font at pixel (x, y), `unit` px per font pixel.
    pub fn text(&mut self, x: f32, y: f32, s: &str, c: Rgb, unit: f32) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch.to_ascii_uppercase());
            for (r, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        let gx = x + (i as f32 * 4.0 + col as f32) * unit;
                        self.rect_px(gx.round(), (y + r as f32 * unit).round(), unit, unit, c, 1.0);
                    }
                }
            }
        }
    }

    /// Width in pixels of `s` in the 3 × 5 font.
    pub fn text_width(s: &str, unit: f32) -> f32 {
        (4.0 * s.chars().count() as f32 - 1.0).max(0.0) * unit
    }

    /// `label` in the bottom-left corner on a dark box.
    pub fn label(&mut self, label: &str, unit: f32) {
        let (w, h) = (Self::text_width(label, unit) + 6.0 * unit, 9.0 * unit);
        let y0 = self.height() as f32 - h;
        self.rect_px(0.0, y0, w, h, [0, 0, 0], 0.6);
        self.text(3.0 * unit, y0 + 2.0 * unit, label, [235, 235, 235], unit);
    }

    /// A metre scale bar in the bottom-right corner: a round length near a fifth of the width.
    pub fn scale_bar(&mut self, unit: f32) {
        let target = 0.2 * self.width() as f32 / self.view.px_per_m.max(1e-6);
        let nice = [1.0, 2.0, 5.0, 10.0, 20.0, 25.0, 50.0, 100.0, 200.0, 500.0];
        let m = nice.iter().copied().rev().find(|&v| v <= target).unwrap_or(1.0);
        let len = m * self.view.px_per_m;
        let label = format!("{m} M");
        let (w, h) = (len.max(Self::text_width(&label, unit)) + 8.0 * unit, 14.0 * unit);
        let (x0, y0) = (self.width() as f32 - w, self.height() as f32 - h);
        self.rect_px(x0, y0, w, h, [0, 0, 0], 0.6);
        let (bx, by) = (x0 + 4.0 * unit, y0 + 10.0 * unit);
        let white = [235, 235, 235];
        self.stroke_px(&[(bx, by), (bx + len, by)], white, 1.0, unit.max(1.5), None, false);
        for x in [bx, bx + len] {
            self.stroke_px(
                &[(x, by - 2.0 * unit), (x, by + unit)],
                white,
                1.0,
                unit.max(1.5),
                None,
                false,
            );
        }
        self.text(bx, y0 + 2.0 * unit, &label, white, unit);
    }

    /// A legend box of coloured swatches and names in the top-left corner (top-right with
    /// `right`).
    pub fn legend(&mut self, items: &[(&str, Rgb)], unit: f32, right: bool) {
        let chars = items.iter().map(|(n, _)| n.len()).max().unwrap_or(0);
        let w = 10.0 * unit + Self::text_width(&"M".repeat(chars), unit) + 2.0 * unit;
        let h = 8.0 * unit * items.len() as f32 + 4.0;
        let x0 = if right { self.width() as f32 - w } else { 0.0 };
        self.rect_px(x0, 0.0, w, h, [0, 0, 0], 0.6);
        for (i, (name, col)) in items.iter().enumerate() {
            let y = 3.0 + i as f32 * 8.0 * unit;
            self.rect_px(x0 + 3.0, y, 5.0 * unit, 5.0 * unit, *col, 1.0);
            self.text(x0 + 3.0 + 7.0 * unit, y, name, [235, 235, 235], unit);
        }
    }

    /// A horizontal colour bar of time 0..`t_max` s under the top-right corner's legend
    /// height `y0`, labelled at both ends.
    pub fn time_bar(&mut self, y0: f32, t_max: f32, unit: f32, right: bool) {
        let (bar_w, bar_h) = (40.0 * unit, 4.0 * unit);
        let w = bar_w + 6.0 * unit;
        let h = bar_h + 12.0 * unit;
        let x0 = if right { self.width() as f32 - w } else { 0.0 };
        self.rect_px(x0, y0, w, h, [0, 0, 0], 0.6);
        let n = 40;
        for i in 0..n {
            let t = t_max * (i as f32 + 0.5) / n as f32;
            let x = x0 + 3.0 * unit + bar_w * i as f32 / n as f32;
            self.rect_px(
                x,
                y0 + 2.0 * unit,
                bar_w / n as f32 + 0.5,
                bar_h,
                time_colour(t, t_max),
                1.0,
            );
        }
        let white = [235, 235, 235];
        self.text(x0 + 3.0 * unit, y0 + 4.0 * unit + bar_h, "0 S", white, unit);
        let end = format!("{t_max} S");
        let ew = Self::text_width(&end, unit);
        self.text(x0 + 3.0 * unit + bar_w - ew, y0 + 4.0 * unit + bar_h, &end, white, unit);
    }

    /// A plan through `pts` (metric, the first = now, `dt` s apart): a line coloured by time
    /// inside a casing of the method colour `c`, `size` px wide, and a marker every second
    /// (discs for [`Marker::Disc`], squares for [`Marker::Square`]) coloured by its time.
    pub fn plan(&mut self, pts: &[[f64; 2]], dt: f32, c: Rgb, marker: Marker, size: f32) {
        if pts.len() < 2 {
            return;
        }
        let t_max = (dt * (pts.len() - 1) as f32).max(dt);
        self.line(pts, c, 1.0, size + 2.0, None);
        for (i, w) in pts.windows(2).enumerate() {
            let tc = time_colour((i as f32 + 0.5) * dt, t_max);
            self.line(w, tc, 1.0, size, None);
        }
        let every = ((1.0 / dt.max(1e-3)).round() as usize).max(1);
        for (i, p) in pts.iter().enumerate().skip(every).step_by(every) {
            let tc = time_colour(i as f32 * dt, t_max);
            let r = size + 1.5;
            match marker {
                Marker::Disc => self.dot(*p, r, tc, Some((c, 1.5))),
                Marker::Square => self.square(*p, r * 0.9, tc, Some((c, 1.5))),
            }
        }
    }

    /// The vector map of `scenario` (scene-local / ego-frame coordinates from `to_local`):
    /// lane centre lines, road lines, road edges, crosswalks; signals at `step` as coloured
    /// dots at their stop points.
    pub fn map(
        &mut self,
        scenario: &Scenario,
        to_local: impl Fn(f64, f64) -> [f64; 2],
        step: usize,
        px: f32,
    ) {
        let pts = |v: &[crate::womd::proto::MapPoint]| -> Vec<[f64; 2]> {
            v.iter().map(|p| to_local(p.x(), p.y())).collect()
        };
        for f in &scenario.map_features {
            if let Some(FeatureData::Crosswalk(c)) = &f.feature_data {
                self.fill(&pts(&c.polygon), [120, 120, 100], 0.45);
            }
        }
        for f in &scenario.map_features {
            match &f.feature_data {
                Some(FeatureData::Lane(l)) => {
                    self.line(&pts(&l.polyline), [80, 80, 92], 1.0, px * 1.2, None)
                }
                Some(FeatureData::RoadEdge(e)) => {
                    self.line(&pts(&e.polyline), [185, 185, 195], 1.0, px * 1.3, None)
                }
                Some(FeatureData::RoadLine(l)) => {
                    let yellow = matches!(
                        l.r#type(),
                        RoadLineType::TypeSolidSingleYellow
                            | RoadLineType::TypeSolidDoubleYellow
                            | RoadLineType::TypeBrokenSingleYellow
                            | RoadLineType::TypeBrokenDoubleYellow
                            | RoadLineType::TypePassingDoubleYellow
                    );
                    let broken = matches!(
                        l.r#type(),
                        RoadLineType::TypeBrokenSingleWhite
                            | RoadLineType::TypeBrokenSingleYellow
                            | RoadLineType::TypeBrokenDoubleYellow
                    );
                    let c = if yellow { [215, 185, 50] } else { [200, 200, 200] };
                    self.line(
                        &pts(&l.polyline),
                        c,
                        0.9,
                        px * 0.8,
                        broken.then_some([4.0 * px, 4.0 * px]),
                    );
                }
                _ => {}
            }
        }
        if let Some(d) = scenario.dynamic_map_states.get(step) {
            use crate::womd::proto::traffic_signal_lane_state::State;
            for ls in &d.lane_states {
                let Some(p) = ls.stop_point else { continue };
                let c = match ls.state() {
                    s if s.is_stop() => [235, 40, 40],
                    State::LaneStateCaution
                    | State::LaneStateArrowCaution
                    | State::LaneStateFlashingCaution => [240, 200, 0],
                    State::LaneStateGo | State::LaneStateArrowGo => [40, 200, 60],
                    _ => continue,
                };
                self.dot(to_local(p.x(), p.y()), px * 2.5, c, Some(([0, 0, 0], 1.0)));
            }
        }
    }
}

/// Plan markers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Marker {
    /// Discs (OPGP).
    Disc,
    /// Squares (Vanilla-IL).
    Square,
}

/// 3 × 5 glyphs (bits row by row, MSB = left).
fn glyph(c: char) -> [u8; 5] {
    match c {
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [5, 7, 7, 7, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [6, 1, 2, 4, 7],
        '3' => [6, 1, 2, 1, 6],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 6, 1, 6],
        '6' => [3, 4, 7, 5, 7],
        '7' => [7, 1, 2, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 6],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        ':' => [0, 2, 0, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '%' => [5, 1, 2, 4, 5],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '[' => [3, 2, 2, 2, 3],
        ']' => [6, 2, 2, 2, 6],
        _ => [0; 5],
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

/// The colour of a class index (0 vehicle, 1 pedestrian, 2 cyclist).
pub fn class_colour(class: Option<usize>) -> Rgb {
    match class {
        Some(0) => VEHICLE,
        Some(1) => PEDESTRIAN,
        Some(2) => CYCLIST,
        _ => OTHER,
    }
}

/// The legend of scene pictures.
pub const SCENE_LEGEND: [(&str, Rgb); 6] = [
    ("VEH", VEHICLE),
    ("PED", PEDESTRIAN),
    ("CYC", CYCLIST),
    ("OCC", OCCLUDED),
    ("ROUTE", ROUTE),
    ("HIST", TRAIL),
];

/// Renders `sample` (built with `cfg`) at `scale` pixels per grid cell, with the `future`
/// occupancy, a legend and a scale bar ([`scene_canvas`]).
pub fn render_scene(
    scenario: Option<&Scenario>,
    sample: &Sample,
    cfg: &FeatureConfig,
    scale: usize,
    future: Future<'_>,
) -> Image {
    let mut c = scene_canvas(scenario, sample, cfg, scale, future);
    let unit = text_unit(scale);
    c.legend(&SCENE_LEGEND, unit, false);
    c.scale_bar(unit);
    c.into_image()
}

/// The scene of `sample` on a canvas in its ego frame (no legend): with `scenario` the map
/// is drawn from its vectors and the current boxes of every valid track; without (a sample
/// read back from a cache) the map is the sample's road-graph raster and the boxes those of
/// its agent vectors (the SDC and its nearest neighbours).
pub fn scene_canvas(
    scenario: Option<&Scenario>,
    sample: &Sample,
    cfg: &FeatureConfig,
    scale: usize,
    future: Future<'_>,
) -> Canvas {
    let g = &cfg.grid;
    let s = scale.max(1);
    let view = View::of_grid(cfg, s);
    let mut c = Canvas::new(g.width * s, g.height * s, BACKGROUND, view);
    let sf = s as f32;
    let line_px = (0.4 * sf).max(1.0);
    let anchor = sample.anchor_step as usize;
    let frame = scenario.and_then(|sc| EgoFrame::of_scenario(sc, anchor).ok());
    match (scenario, frame) {
        (Some(sc), Some(frame)) => {
            let to_local = |x: f64, y: f64| {
                let (ex, ey) = frame.to_ego(x, y);
                [ex, ey]
            };
            c.map(sc, to_local, anchor, line_px);
        }
        _ => raster_map(&mut c, sample, cfg, s),
    }
    // Future occupancy, later waypoints fainter; occluded on top.
    let k_n = sample.observed.planes / 3;
    let n = g.height * g.width;
    for k in (0..k_n).rev() {
        let fade = 0.7 - 0.45 * k as f32 / k_n.max(1) as f32;
        for (ci, col) in [VEHICLE, PEDESTRIAN, CYCLIST, OCCLUDED].iter().enumerate() {
            for r in 0..g.height {
                for cc in 0..g.width {
                    let a = match future {
                        Future::Logged if ci < 3 => f32::from(u8::from(
                            sample.observed.get(k * 3 + ci, r, cc)
                                && !sample.ego_future_mask.get(k, r, cc),
                        )),
                        Future::Logged => f32::from(u8::from(
                            (0..3).any(|o| sample.occluded.get(k * 3 + o, r, cc)),
                        )),
                        Future::Predicted(p) => p
                            .get((ci * k_n + k) * n + r * g.width + cc)
                            .copied()
                            .unwrap_or(0.0)
                            .clamp(0.0, 1.0),
                    };
                    if a > 0.02 {
                        c.rect_px((cc * s) as f32, (r * s) as f32, sf, sf, *col, fade * a);
                    }
                }
            }
        }
    }
    // Reference route and red-light stop.
    let rt = &sample.route;
    let route: Vec<[f64; 2]> =
        (0..rt.len()).map(|i| [f64::from(rt.x[i]), f64::from(rt.y[i])]).collect();
    c.line(&route, ROUTE, 0.8, (0.5 * sf).max(1.5), None);
    if let Some(i) = rt.red_light_station.map(|i| i as usize).filter(|&i| i < rt.len()) {
        let (x, y, yaw) = (f64::from(rt.x[i]), f64::from(rt.y[i]), f64::from(rt.yaw[i]));
        let (nx, ny) = (-yaw.sin() * 2.0, yaw.cos() * 2.0);
        c.line(
            &[[x - nx, y - ny], [x + nx, y + ny]],
            [255, 40, 40],
            1.0,
            (0.6 * sf).max(2.0),
            None,
        );
    }
    // History trails.
    let a = &sample.agents;
    let t_n = cfg.history_steps;
    for ag in 0..a.track.len() {
        let pts: Vec<[f64; 2]> = (0..t_n)
            .filter(|&t| a.valid.get(ag * t_n + t) == Some(&1))
            .map(|t| {
                let o = (ag * t_n + t) * AGENT_FEATURES;
                [f64::from(a.states[o]), f64::from(a.states[o + 1])]
            })
            .collect();
        if pts.len() >= 2 {
            c.line(&pts, TRAIL, 0.8, (0.3 * sf).max(1.0), None);
        }
    }
    // Current boxes (outlined, filled faintly), the SDC white with a red outline.
    let edge_px = (0.3 * sf).max(1.0);
    let draw =
        |c: &mut Canvas, p: [f64; 2], yaw: f64, size: [f64; 2], class: Option<usize>, sdc: bool| {
            if sdc {
                c.oriented_box(p, yaw, size, [255, 255, 255], 1.0, [255, 40, 40], edge_px * 1.5);
            } else {
                let col = class_colour(class);
                c.oriented_box(p, yaw, size, col, 0.35, col, edge_px);
            }
        };
    match (scenario, frame) {
        (Some(sc), Some(frame)) => {
            let sdc = sc.sdc_track_index() as usize;
            for (ti, tr) in sc.tracks.iter().enumerate() {
                let Some(st) = tr.states.get(anchor).filter(|s| s.valid()) else { continue };
                let (x, y) = frame.to_ego(st.center_x(), st.center_y());
                let yaw = frame.heading_to_ego(f64::from(st.heading()));
                let class = crate::features::raster::class_of(tr.object_type());
                draw(
                    &mut c,
                    [x, y],
                    yaw,
                    [f64::from(st.length()), f64::from(st.width())],
                    class,
                    ti == sdc,
                );
            }
        }
        _ => {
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
                draw(
                    &mut c,
                    [f64::from(st[0]), f64::from(st[1])],
                    f64::from(st[4]),
                    [f64::from(size[0]), f64::from(size[1])],
                    class,
                    ag == 0,
                );
            }
        }
    }
    c
}

/// The sample's road-graph raster as cells (the map of a picture without its scenario).
fn raster_map(c: &mut Canvas, sample: &Sample, cfg: &FeatureConfig, s: usize) {
    let g = &cfg.grid;
    let colours: [(Rgb, f32); 9] = [
        ([80, 80, 92], 1.0),
        ([70, 110, 70], 1.0),
        ([200, 200, 200], 1.0),
        ([215, 185, 50], 1.0),
        ([185, 185, 195], 1.0),
        ([120, 120, 100], 0.8),
        ([230, 40, 40], 1.0),
        ([240, 200, 0], 1.0),
        ([40, 200, 60], 1.0),
    ];
    let sf = s as f32;
    for (p, &(col, a)) in colours.iter().enumerate() {
        for r in 0..g.height {
            for cc in 0..g.width {
                if sample.roadgraph.get(p, r, cc) {
                    c.rect_px((cc * s) as f32, (r * s) as f32, sf, sf, col, a);
                }
            }
        }
    }
}

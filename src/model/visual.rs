//! Visual encoder: per-pixel MLP on the raster (+ metric coordinate channels), patch
//! embedding, Swin-V2 stages (scaled cosine window attention with a continuous relative
//! position bias, shifted windows, res-post-norm) joined by patch merging.
//!
//! Differences from the released code (OPGP-REFERENCE.md §4.2): the history flow is a plain
//! input channel group (no separate flow Swin stage), the coordinate map uses the true metric
//! offsets scaled by 1/40 m, and there is no drop-path (stochastic depth needs per-sample
//! randomness we keep out of the deterministic CPU runs).

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, relu, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::config::OpgpConfig;
use super::layers::{constant_or, patchify};

/// Metres that map to 1.0 in the coordinate channels (half the output grid's width).
const COORD_SCALE_M: f32 = 40.0;

/// Swin-V2 window attention.
#[derive(Module, Debug)]
pub struct WindowAttention {
    qkv: Linear,
    proj: Linear,
    cpb1: Linear,
    cpb2: Linear,
    /// Per-head temperature τ of the cosine attention (clamped at ≥ 0.01).
    tau: Param<Tensor<1>>,
    heads: usize,
    /// Log-spaced relative offsets `[(2w−1)², 2]`, the meta-MLP's input (a constant, no
    /// parameter: not in the checkpoint).
    bias_coords: Tensor<2>,
    /// Row of `bias_coords` for each (query, key) pair of a window, `[w⁴]` (a constant).
    bias_index: Tensor<1, Int>,
}

impl WindowAttention {
    fn new(c: usize, heads: usize, cpb_hidden: usize, window: usize, device: &Device) -> Self {
        let (bias_coords, bias_index) = Self::bias_tables(window, device);
        Self {
            qkv: LinearConfig::new(c, 3 * c).init(device),
            proj: LinearConfig::new(c, c).init(device),
            cpb1: LinearConfig::new(2, cpb_hidden).init(device),
            cpb2: LinearConfig::new(cpb_hidden, heads).with_bias(false).init(device),
            tau: Param::from_tensor(Tensor::ones([heads], device)),
            heads,
            bias_coords,
            bias_index,
        }
    }

    /// The constant inputs of [`WindowAttention::position_bias`] for window `w`: the offset
    /// table `[(2w−1)², 2]` and the table row of each (query, key) pair `[w⁴]`.
    fn bias_tables(w: usize, device: &Device) -> (Tensor<2>, Tensor<1, Int>) {
        let side = 2 * w - 1;
        let mut coords = Vec::with_capacity(side * side * 2);
        for dy in 0..side {
            for dx in 0..side {
                for d in [dy as f32 - (w as f32 - 1.0), dx as f32 - (w as f32 - 1.0)] {
                    coords.push(d.signum() * d.abs().ln_1p());
                }
            }
        }
        let table = Tensor::<2>::from_data(TensorData::new(coords, [side * side, 2]), device);
        let n = w * w;
        let mut index = Vec::with_capacity(n * n);
        for i in 0..n {
            for j in 0..n {
                let (dy, dx) = ((i / w) as i64 - (j / w) as i64, (i % w) as i64 - (j % w) as i64);
                index.push((dy + w as i64 - 1) * side as i64 + dx + w as i64 - 1);
            }
        }
        let index = Tensor::<1, Int>::from_data(TensorData::new(index, [n * n]), device);
        (table, index)
    }

    /// Relative position bias `[1, heads, w², w²]` from the meta-MLP on log-spaced offsets.
    fn position_bias(&self, w: usize) -> Tensor<4> {
        let (side, n) = (2 * w - 1, w * w);
        let device = self.bias_coords.device();
        let coords =
            constant_or(&self.bias_coords, [side * side, 2], || Self::bias_tables(w, &device).0);
        let index = constant_or(&self.bias_index, [n * n], || Self::bias_tables(w, &device).1);
        let table = self.cpb2.forward(relu(self.cpb1.forward(coords))); // [side², heads]
        table.select(0, index).reshape([n, n, self.heads]).permute([2, 0, 1]).unsqueeze_dim(0)
    }

    /// # Shapes
    /// - x: `[N·nW, w², C]` windows; mask (shifted blocks): `[1, nW, 1, w², w²]` additive
    /// - output: `[N·nW, w², C]`
    fn forward(&self, x: Tensor<3>, w: usize, mask: Option<Tensor<5>>) -> Tensor<3> {
        let [bw, n, c] = x.dims();
        let (h, d) = (self.heads, c / self.heads);
        let qkv = self.qkv.forward(x);
        let split =
            |i: usize| qkv.clone().narrow(2, i * c, c).reshape([bw, n, h, d]).swap_dims(1, 2);
        let (q, k, v) = (split(0), split(1), split(2));
        let norm = |t: Tensor<4>| {
            let len = t.clone().square().sum_dim(3).sqrt().clamp_min(1e-6);
            t / len
        };
        let tau = self.tau.val().clamp_min(0.01).reshape([1, h, 1, 1]);
        let mut attn = norm(q).matmul(norm(k).transpose()) / tau;
        attn = attn + self.position_bias(w);
        if let Some(mask) = mask {
            let nw = mask.dims()[1];
            let a: Tensor<5> = attn.reshape([bw / nw, nw, h, n, n]) + mask;
            attn = a.reshape([bw, h, n, n]);
        }
        let out = softmax(attn, 3).matmul(v).swap_dims(1, 2).reshape([bw, n, c]);
        self.proj.forward(out)
    }
}

/// One Swin-V2 block: `y = x + LN(WindowAttn(x))`, `out = y + LN(MLP(y))`.
#[derive(Module, Debug)]
pub struct SwinBlock {
    attn: WindowAttention,
    norm1: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    norm2: LayerNorm,
    window: usize,
    shift: usize,
    /// The additive mask of a shifted block at the config's resolution (a constant, no
    /// parameter: not in the checkpoint); `None` without a shift.
    mask: Option<Tensor<5>>,
}

/// Additive mask `[1, nW, 1, w², w²]` (-100 between different regions) of a shifted block.
fn shift_mask(res: usize, w: usize, s: usize, device: &Device) -> Tensor<5> {
    let region = |i: usize| {
        if i < res - w {
            0
        } else if i < res - s {
            1
        } else {
            2
        }
    };
    let nw1 = res / w;
    let n = w * w;
    let mut m = vec![0f32; nw1 * nw1 * n * n];
    for wy in 0..nw1 {
        for wx in 0..nw1 {
            let base = (wy * nw1 + wx) * n * n;
            let id = |p: usize| region(wy * w + p / w) * 3 + region(wx * w + p % w);
            for i in 0..n {
                for j in 0..n {
                    if id(i) != id(j) {
                        m[base + i * n + j] = -100.0;
                    }
                }
            }
        }
    }
    Tensor::from_data(TensorData::new(m, [1, nw1 * nw1, 1, n, n]), device)
}

impl SwinBlock {
    fn new(
        cfg: &OpgpConfig,
        c: usize,
        heads: usize,
        res: usize,
        odd: bool,
        device: &Device,
    ) -> Self {
        let window = cfg.visual.window.min(res);
        let shift = if odd && window < res { window / 2 } else { 0 };
        let hidden = c * cfg.visual.mlp_ratio;
        Self {
            attn: WindowAttention::new(c, heads, cfg.visual.cpb_hidden, window, device),
            norm1: LayerNormConfig::new(c).init(device),
            fc1: LinearConfig::new(c, hidden).init(device),
            fc2: LinearConfig::new(hidden, c).init(device),
            norm2: LayerNormConfig::new(c).init(device),
            window,
            shift,
            mask: (shift > 0).then(|| shift_mask(res, window, shift, device)),
        }
    }

    /// # Shapes
    /// - x: `[B, H, W, C]` → `[B, H, W, C]`
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, hh, ww, c] = x.dims();
        let (w, s) = (self.window, self.shift);
        let device = x.device();
        let shifted =
            if s > 0 { x.clone().roll(&[-(s as i64), -(s as i64)], &[1, 2]) } else { x.clone() };
        let (nh, nw) = (hh / w, ww / w);
        let win: Tensor<6> = shifted.reshape([b, nh, w, nw, w, c]);
        let win = win.permute([0, 1, 3, 2, 4, 5]).reshape([b * nh * nw, w * w, c]);
        let n = w * w;
        let mask = (s > 0).then(|| match &self.mask {
            Some(m) => constant_or(m, [1, nh * nw, 1, n, n], || shift_mask(hh, w, s, &device)),
            None => shift_mask(hh, w, s, &device),
        });
        let out = self.attn.forward(win, w, mask);
        let out: Tensor<6> = out.reshape([b, nh, nw, w, w, c]);
        let mut out: Tensor<4> = out.permute([0, 1, 3, 2, 4, 5]).reshape([b, hh, ww, c]);
        if s > 0 {
            out = out.roll(&[s as i64, s as i64], &[1, 2]);
        }
        let y = x + self.norm1.forward(out);
        let mlp = self.fc2.forward(gelu(self.fc1.forward(y.clone())));
        y.clone() + self.norm2.forward(mlp)
    }
}

/// Patch merging: 2×2 neighbourhood concat → LN(4C) → Linear(4C → 2C, no bias).
#[derive(Module, Debug)]
pub struct PatchMerging {
    norm: LayerNorm,
    reduction: Linear,
}

impl PatchMerging {
    fn new(c: usize, device: &Device) -> Self {
        Self {
            norm: LayerNormConfig::new(4 * c).init(device),
            reduction: LinearConfig::new(4 * c, 2 * c).with_bias(false).init(device),
        }
    }

    /// # Shapes
    /// - x: `[B, H, W, C]` → `[B, H/2, W/2, 2C]`
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, h, w, c] = x.dims();
        let x: Tensor<6> = x.reshape([b, h / 2, 2, w / 2, 2, c]);
        // Swin order of the 4 pixels: (0,0), (1,0), (0,1), (1,1) as (row, col) offsets.
        let x = x.permute([0, 1, 3, 4, 2, 5]).reshape([b, h / 2, w / 2, 4 * c]);
        self.reduction.forward(self.norm.forward(x))
    }
}

/// One stage: optional patch merging, then blocks with alternating window shifts.
#[derive(Module, Debug)]
pub struct SwinStage {
    merge: Option<PatchMerging>,
    blocks: Vec<SwinBlock>,
}

/// The visual encoder.
#[derive(Module, Debug)]
pub struct VisualEncoder {
    pixel1: Linear,
    /// The coordinate-channel part of the first pixel layer (Linear on the concat, split so
    /// no channel concat is needed: that is slow on ndarray).
    pixel1_coords: Linear,
    pixel2: Linear,
    /// The stride-p patch convolution, as a linear map of the flattened p × p patch.
    patch: Linear,
    patch_size: usize,
    patch_norm: LayerNorm,
    stages: Vec<SwinStage>,
    ppm: f32,
    sdc_row: f32,
    sdc_col: f32,
    crop_ratio: usize,
    /// [`VisualEncoder::coordinate_plane`] of the config's grid (a constant, no parameter:
    /// not in the checkpoint).
    coords: Tensor<3>,
}

impl VisualEncoder {
    /// Builds the encoder from `cfg.input` and `cfg.visual`.
    pub fn new(cfg: &OpgpConfig, device: &Device) -> Self {
        let v = &cfg.visual;
        let e = v.embed_dim;
        let stages = (0..v.depths.len())
            .map(|s| {
                let c = cfg.stage_channels(s);
                let res = cfg.stage_resolution(s);
                SwinStage {
                    merge: (s > 0).then(|| PatchMerging::new(c / 2, device)),
                    blocks: (0..v.depths[s])
                        .map(|i| SwinBlock::new(cfg, c, v.heads[s], res, i % 2 == 1, device))
                        .collect(),
                }
            })
            .collect();
        Self {
            pixel1: LinearConfig::new(cfg.input.visual_channels, v.pixel_hidden).init(device),
            pixel1_coords: LinearConfig::new(2, v.pixel_hidden).with_bias(false).init(device),
            pixel2: LinearConfig::new(v.pixel_hidden, e).init(device),
            patch: LinearConfig::new(v.patch_size * v.patch_size * e, e).init(device),
            patch_size: v.patch_size,
            patch_norm: LayerNormConfig::new(e).init(device),
            stages,
            ppm: cfg.input.pixels_per_meter,
            sdc_row: cfg.input.sdc_row,
            sdc_col: cfg.input.sdc_col,
            crop_ratio: cfg.input.grid / cfg.input.output_grid,
            coords: Self::coordinate_plane(
                [cfg.input.sdc_row, cfg.input.sdc_col, cfg.input.pixels_per_meter],
                cfg.input.grid,
                cfg.input.grid,
                device,
            ),
        }
    }

    /// Coordinate channels `[H, W, 2]`: ego-frame (x, y) of each cell centre / 40 m, for the
    /// SDC at (`sdc_row`, `sdc_col`) and `ppm` pixels per metre.
    fn coordinate_plane(
        [sdc_row, sdc_col, ppm]: [f32; 3],
        h: usize,
        w: usize,
        device: &Device,
    ) -> Tensor<3> {
        let mut v = Vec::with_capacity(h * w * 2);
        for r in 0..h {
            for c in 0..w {
                v.push((sdc_row - r as f32 - 0.5) / ppm / COORD_SCALE_M);
                v.push((sdc_col - c as f32 - 0.5) / ppm / COORD_SCALE_M);
            }
        }
        Tensor::from_data(TensorData::new(v, [h, w, 2]), device)
    }

    /// Centre crop of a `[B, H, W, C]` map to the output area.
    fn crop(&self, x: Tensor<4>) -> Tensor<4> {
        if self.crop_ratio == 1 {
            return x;
        }
        let [_, h, w, _] = x.dims();
        let (ch, cw) = (h / self.crop_ratio, w / self.crop_ratio);
        x.narrow(1, (h - ch) / 2, ch).narrow(2, (w - cw) / 2, cw)
    }

    /// # Shapes
    /// - raster: `[B, C_vis, H, W]`
    /// - output: one map per stage, channels last, cropped to the output area:
    ///   `[B, R_s, R_s, embed · 2^s]` with `R_s = output_grid / patch / 2^s`
    pub fn forward(&self, raster: Tensor<4>) -> Vec<Tensor<4>> {
        self.forward_with_pixels(raster).1
    }

    /// [`VisualEncoder::forward`], also returning the per-pixel MLP's features (before the
    /// patch embedding) cropped to the output area, `[B, output_grid, output_grid, embed]`.
    pub fn forward_with_pixels(&self, raster: Tensor<4>) -> (Tensor<4>, Vec<Tensor<4>>) {
        let [_, _, h, w] = raster.dims();
        let device = raster.device();
        let plane = constant_or(&self.coords, [h, w, 2], || {
            Self::coordinate_plane([self.sdc_row, self.sdc_col, self.ppm], h, w, &device)
        });
        let coords = self.pixel1_coords.forward(plane).unsqueeze_dim::<4>(0);
        let x = self.pixel1.forward(raster.permute([0, 2, 3, 1])) + coords;
        let x = self.pixel2.forward(relu(x));
        let pixels = self.crop(x.clone());
        let x = self.patch.forward(patchify(x, self.patch_size));
        let mut x = self.patch_norm.forward(x);
        let mut out = Vec::with_capacity(self.stages.len());
        for stage in &self.stages {
            if let Some(m) = &stage.merge {
                x = m.forward(x);
            }
            for blk in &stage.blocks {
                x = blk.forward(x);
            }
            out.push(self.crop(x.clone()));
        }
        (pixels, out)
    }
}

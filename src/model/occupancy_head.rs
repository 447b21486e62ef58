//! Occupancy decoder (STrajNet/OPGP): the coarsest BEV tokens cross-attend to the fused scene
//! tokens once per future frame, get a temporal residual, and climb an upsampling pyramid
//! (bilinear ×2, per-frame 3×3 conv, skip connections from the finer visual stages) to the
//! output grid, where two per-frame 3×3 convs give the occupancy logits and the flow.
//!
//! The released code's temporal Conv3d layers with kernel (5, 1, 1) act on a feature repeated
//! over the 5 frames, so each is exactly a per-pixel linear map; we implement them as 1×1
//! convolutions (same function, 1/5 of the weights). The final "nearest ×f, then 3×3 conv to
//! 4 logits + 2 flow" is computed as one 3×3 conv at the low resolution with f²·6 outputs
//! followed by depth-to-space: every output pixel of the original reads only a 3×3 low-res
//! neighbourhood, so this represents it exactly (f² more head weights) at 1/f² of the cost.
//! `occupancy.kernel` = 1 makes the pyramid and head convolutions 1 × 1 (a CPU-budget choice of
//! `small.toml`, documented there); the paper's configs keep 3. With `occupancy.pixel_skip`
//! (not in the paper) a per-pixel linear map of the visual encoder's pixel-MLP features adds
//! to every frame's logits and flow at full resolution (`OccupancyConfig::pixel_skip`).
//! Everything is channels-last.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};

use super::config::OpgpConfig;
use super::layers::{
    ConvSame, CrossAttentionBlock, constant_or, linear_2x_resize, upsample_bilinear_2x_nhwc_with,
};
use super::vector::SceneEncoding;

fn conv(cin: usize, cout: usize, k: usize, device: &Device) -> ConvSame {
    ConvSame::new(cin, cout, k, device)
}

/// One pyramid level: `GELU(conv_k×k(up2(x))) + GELU(conv1×1(skip))` (k = `occupancy.kernel`,
/// 3 in the code).
#[derive(Module, Debug)]
pub struct PyramidLevel {
    up_conv: ConvSame,
    skip_conv: ConvSame,
    /// The ×2 resize matrix of this level's (square) input, `[r, 2r]` ([`linear_2x_resize`];
    /// a constant, no parameter: not in the checkpoint).
    resize: Tensor<2>,
}

/// Raw decoder outputs.
#[derive(Debug, Clone)]
pub struct OccupancyOutput {
    /// `[B, K_cls, T_f, H, W]` logits.
    pub logits: Tensor<5>,
    /// `[B, 2, T_f, H, W]` backward flow in cells (None without a flow head).
    pub flow: Option<Tensor<5>>,
}

/// The occupancy decoder.
#[derive(Module, Debug)]
pub struct OccupancyDecoder {
    actor_proj: Linear,
    frames: Vec<CrossAttentionBlock>,
    temporal: Linear,
    levels: Vec<PyramidLevel>,
    /// Low-res k×k conv to f² sub-pixels × (class logits, then the 2 flow channels).
    head: ConvSame,
    /// Full-resolution skip: a per-pixel linear map of the pixel MLP's features to every
    /// frame's logits and flow, added to the head's output (`occupancy.pixel_skip`).
    pixel_skip: Option<Linear>,
    classes: usize,
    flow: bool,
    final_up: usize,
}

impl OccupancyDecoder {
    /// Builds the decoder; its width is the channel count of the last visual stage.
    pub fn new(cfg: &OpgpConfig, device: &Device) -> Self {
        let stages = cfg.visual.depths.len();
        let c = cfg.stage_channels(stages - 1);
        let oc = &cfg.occupancy;
        let k = oc.kernel;
        let levels = (1..stages)
            .rev()
            .map(|s| PyramidLevel {
                up_conv: conv(cfg.stage_channels(s), cfg.stage_channels(s - 1), k, device),
                skip_conv: conv(cfg.stage_channels(s - 1), cfg.stage_channels(s - 1), 1, device),
                resize: linear_2x_resize(cfg.cropped_resolution(s), device),
            })
            .collect();
        let c0 = cfg.stage_channels(0);
        let final_up = cfg.input.output_grid / cfg.cropped_resolution(0);
        let classes = cfg.input.occupancy_classes;
        let per_cell = classes + if oc.flow { 2 } else { 0 };
        let mut head = conv(c0, final_up * final_up * per_cell, k, device);
        if let Some(p) = oc.prior_probability {
            // Output channel i is sub-pixel i / per_cell, channel i % per_cell (see forward).
            let logit = (p / (1.0 - p)).ln();
            let bias: Vec<f32> = (0..final_up * final_up * per_cell)
                .map(|i| if i % per_cell < classes { logit } else { 0.0 })
                .collect();
            let n = bias.len();
            head =
                head.with_bias(Tensor::from_data(burn::tensor::TensorData::new(bias, [n]), device));
        }
        Self {
            actor_proj: LinearConfig::new(cfg.vector.d_model, c).init(device),
            frames: (0..cfg.input.occupancy_frames)
                .map(|_| {
                    CrossAttentionBlock::new(c, oc.heads, c * oc.ff_ratio, cfg.dropout, device)
                })
                .collect(),
            temporal: LinearConfig::new(c, c).init(device),
            levels,
            head,
            pixel_skip: oc.pixel_skip.then(|| {
                LinearConfig::new(cfg.visual.embed_dim, cfg.input.occupancy_frames * per_cell)
                    .init(device)
            }),
            classes: cfg.input.occupancy_classes,
            flow: oc.flow,
            final_up,
        }
    }

    /// # Shapes
    /// - features: the visual maps `[B, R_s, R_s, C_s]` (finest first)
    /// - scene: tokens `[B, N, d_vec]` + padding `[B, N]`
    /// - pixels: the pixel MLP's features `[B, H, W, embed]` (used with `pixel_skip`)
    /// - output: logits `[B, K_cls, T_f, H, W]`, flow `[B, 2, T_f, H, W]`
    pub fn forward(
        &self,
        features: &[Tensor<4>],
        scene: &SceneEncoding,
        pixels: Tensor<4>,
    ) -> OccupancyOutput {
        let last = features.len() - 1;
        let [b, r, _, c] = features[last].dims();
        let t = self.frames.len();
        let bev = features[last].clone().reshape([b, r * r, c]);
        let actors = gelu(self.actor_proj.forward(scene.tokens.clone()));
        let per_frame: Vec<Tensor<3>> = self
            .frames
            .iter()
            .map(|f| f.forward(bev.clone(), actors.clone(), Some(scene.pad.clone())))
            .collect();
        let x: Tensor<4> = Tensor::stack(per_frame, 1); // [B, T, r², C]
        let x = x + gelu(self.temporal.forward(bev)).unsqueeze_dim::<4>(1);
        // Frames folded into the batch for the per-frame convolutions: [B·T, r, r, C].
        let mut x = x.reshape([b * t, r, r, c]);
        for (level, skip) in self.levels.iter().zip(features[..last].iter().rev()) {
            let [_, h, w, _] = x.dims();
            let resize = |n: usize| {
                constant_or(&level.resize, [n, 2 * n], || linear_2x_resize(n, &x.device()))
            };
            let (mw, mh) = (resize(w), resize(h));
            let up = gelu(level.up_conv.forward(upsample_bilinear_2x_nhwc_with(x, mw, mh)));
            let s = gelu(level.skip_conv.forward(skip.clone()));
            let [_, hs, ws, cs] = s.dims();
            let s: Tensor<5> = s.unsqueeze_dim::<5>(1).expand([b, t, hs, ws, cs]);
            x = up + s.reshape([b * t, hs, ws, cs]);
        }
        let y = self.head.forward(x); // [B·T, h, w, f²·K]
        let [_, h, w, fk] = y.dims();
        let f = self.final_up;
        let k = fk / (f * f);
        // Depth to space, channels first: [B·T, h, w, fy, fx, K] → [B·T, K, h, fy, w, fx]
        // → [B, T, K, h·f, w·f] (ndarray tensors have at most 6 axes), contiguous, so that the
        // pixel skip adds to it without strided reads; [B, K, T, H, W] is a view of it.
        let y: Tensor<6> = y.reshape([b * t, h, w, f, f, k]);
        let mut y: Tensor<5> = y.permute([0, 5, 1, 3, 2, 4]).reshape([b, t, k, h * f, w * f]);
        if let Some(skip) = &self.pixel_skip {
            // The skip channels first straight from the matrix product, [T·K, E] × [E, H·W]
            // per sample (channel t·K + c), instead of [H·W, T·K] and a 5-D permute: the
            // measured cost of the permute and the strided add was ~18 % of a CPU forward
            // pass (`cargo bench --bench model`, `layers/pixel_skip`).
            let [_, hp, wp, e] = pixels.dims();
            let weight = skip.weight.val().transpose().unsqueeze_dim::<3>(0); // [1, T·K, E]
            let px = pixels.reshape([b, hp * wp, e]).swap_dims(1, 2); // [B, E, H·W]
            let mut s = weight.matmul(px); // [B, T·K, H·W]
            if let Some(bias) = &skip.bias {
                s = s + bias.val().reshape([1, t * k, 1]);
            }
            y = y + s.reshape([b, t, k, hp, wp]);
        }
        let y = y.swap_dims(1, 2);
        OccupancyOutput {
            logits: y.clone().narrow(1, 0, self.classes),
            flow: self.flow.then(|| y.narrow(1, self.classes, 2)),
        }
    }
}

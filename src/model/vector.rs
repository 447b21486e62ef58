//! Vector encoder: agent history LSTMs (one for the ego, one shared by the neighbours), map
//! polyline MLPs with sinusoidal point encodings and segment max-pooling, and a transformer
//! fusing all scene tokens with a key-padding mask.
//!
//! Route-lane points: their numbers (centre, boundaries, speed limit) go through one linear
//! layer, their seven categorical attributes (lane type, boundary types, signal state, stop
//! point, interpolating, stop sign; [`LANE_CATEGORIES`]) through one burn `Embedding` each,
//! summed with it before the ReLU. That is the released code's concat of per-part linear
//! maps and embeddings followed by a linear layer, folded into one sum (a linear map of a
//! concat is the sum of linear maps of its parts).
//!
//! Differences from the released code (OPGP-REFERENCE.md §4.1): agent types come in as
//! one-hot input features (a one-hot into a linear layer is an embedding); the centre, left
//! and right points and the speed limit share one linear layer instead of four plus a
//! concat; a map segment is padding only when *none* of its points is valid (the code drops a
//! segment when any point is missing), and invalid points never win the max-pool.

use burn::module::Module;
use burn::nn::transformer::{
    TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{
    Dropout, DropoutConfig, Embedding, EmbeddingConfig, Linear, LinearConfig, Lstm, LstmConfig,
};
use burn::tensor::activation::relu;
use burn::tensor::{Bool, Device, Int, Tensor};

use super::config::OpgpConfig;
use super::input::ModelInput;
use super::layers::{constant_or, segment_max_pool, sinusoidal_encoding};
use crate::features::vectors::{LANE_CATEGORIES, LANE_CONTINUOUS_FEATURES};

/// Stacked LSTM returning the top layer's output at the last step.
#[derive(Module, Debug)]
pub struct AgentEncoder {
    layers: Vec<Lstm>,
}

impl AgentEncoder {
    fn new(features: usize, d: usize, layers: usize, device: &Device) -> Self {
        let layers = (0..layers)
            .map(|i| LstmConfig::new(if i == 0 { features } else { d }, d, true).init(device))
            .collect();
        Self { layers }
    }

    /// # Shapes
    /// - x: `[N, T, F]` → `[N, d]`
    fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let mut h = x;
        for l in &self.layers {
            h = l.forward(h, None).0;
        }
        let [n, t, d] = h.dims();
        h.narrow(1, t - 1, 1).reshape([n, d])
    }
}

/// Point MLP (ReLU between layers) + positional encoding over the point index.
#[derive(Module, Debug)]
pub struct PolylineEncoder {
    layers: Vec<Linear>,
    dropout: Dropout,
    /// [`sinusoidal_encoding`] of the config's points per polyline, `[1, 1, P, d]` (a
    /// constant, no parameter: not in the checkpoint).
    encoding: Tensor<4>,
}

impl PolylineEncoder {
    fn new(widths: &[usize], points: usize, dropout: f64, device: &Device) -> Self {
        let layers =
            widths.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect();
        let d = widths[widths.len() - 1];
        Self {
            layers,
            dropout: DropoutConfig::new(dropout).init(),
            encoding: point_encoding(points, d, device),
        }
    }

    /// # Shapes
    /// - x: `[B, G, P, F]` → `[B, G, P, d]`
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut h = x;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(h);
            if i < last {
                h = relu(h);
            }
        }
        let [_, _, p, d] = h.dims();
        let pe = constant_or(&self.encoding, [1, 1, p, d], || point_encoding(p, d, &h.device()));
        self.dropout.forward(h + pe)
    }
}

/// [`sinusoidal_encoding`] over `points` point indices, `[1, 1, points, d]` (broadcast over
/// batch and polylines).
fn point_encoding(points: usize, d: usize, device: &Device) -> Tensor<4> {
    sinusoidal_encoding(points, d, device).unsqueeze_dim::<3>(0).unsqueeze_dim::<4>(0)
}

/// Route-lane point encoder: `Linear(numbers) + Σ Embedding(codes)` → ReLU → Linear, plus
/// the positional encoding over the point index.
#[derive(Module, Debug)]
pub struct LaneEncoder {
    numbers: Linear,
    /// One table per entry of [`LANE_CATEGORIES`], in its order.
    categories: Vec<Embedding>,
    out: Linear,
    dropout: Dropout,
    /// [`sinusoidal_encoding`] of the config's points per lane, `[1, 1, P, d]` (a constant,
    /// no parameter: not in the checkpoint).
    encoding: Tensor<4>,
}

impl LaneEncoder {
    fn new(hidden: usize, d: usize, points: usize, dropout: f64, device: &Device) -> Self {
        Self {
            numbers: LinearConfig::new(LANE_CONTINUOUS_FEATURES, hidden).init(device),
            categories: LANE_CATEGORIES
                .iter()
                .map(|&(_, codes)| EmbeddingConfig::new(codes, hidden).init(device))
                .collect(),
            out: LinearConfig::new(hidden, d).init(device),
            dropout: DropoutConfig::new(dropout).init(),
            encoding: point_encoding(points, d, device),
        }
    }

    /// The integer codes of categorical feature `f` (of `codes` values), clamped to the
    /// table (a code the features never write, e.g. from newer WOMD data, reads as the last).
    ///
    /// # Shapes
    /// - x: `[B, G, P, F]` → `[B·G, P]`
    fn codes(x: &Tensor<4>, f: usize, codes: usize) -> Tensor<2, Int> {
        let [b, g, p, _] = x.dims();
        x.clone()
            .narrow(3, f, 1)
            .reshape([b * g, p])
            .clamp(0.0, (codes - 1) as f32)
            .add_scalar(0.5)
            .int()
    }

    /// # Shapes
    /// - x: `[B, G, P, LANE_FEATURES]` → `[B, G, P, d]`
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, g, p, _] = x.dims();
        let mut h = self.numbers.forward(x.clone().narrow(3, 0, LANE_CONTINUOUS_FEATURES));
        let hidden = h.dims()[3];
        for (table, &(f, codes)) in self.categories.iter().zip(&LANE_CATEGORIES) {
            let e: Tensor<3> = table.forward(Self::codes(&x, f, codes));
            h = h + e.reshape([b, g, p, hidden]);
        }
        let h = self.out.forward(relu(h));
        let d = h.dims()[3];
        let pe = constant_or(&self.encoding, [1, 1, p, d], || point_encoding(p, d, &h.device()));
        self.dropout.forward(h + pe)
    }
}

/// Fused scene tokens and their padding mask.
#[derive(Debug, Clone)]
pub struct SceneEncoding {
    /// `[B, N, d]` with N = agents + lane segments + crosswalk segments.
    pub tokens: Tensor<3>,
    /// `[B, N]`, true = padding (ignored as attention key).
    pub pad: Tensor<2, Bool>,
}

/// The vector encoder.
#[derive(Module, Debug)]
pub struct VectorEncoder {
    ego: AgentEncoder,
    neighbours: AgentEncoder,
    lanes: LaneEncoder,
    crosswalks: PolylineEncoder,
    fusion: TransformerEncoder,
    segment_points: usize,
}

impl VectorEncoder {
    /// Builds the encoder from `cfg.input` and `cfg.vector`.
    pub fn new(cfg: &OpgpConfig, device: &Device) -> Self {
        let (i, v) = (&cfg.input, &cfg.vector);
        let d = v.d_model;
        let mut cw = vec![i.crosswalk_features];
        cw.extend(&v.crosswalk_hidden);
        cw.push(d);
        Self {
            ego: AgentEncoder::new(i.agent_features, d, v.lstm_layers, device),
            neighbours: AgentEncoder::new(i.agent_features, d, v.lstm_layers, device),
            lanes: LaneEncoder::new(v.lane_hidden, d, i.lane_points, cfg.dropout, device),
            crosswalks: PolylineEncoder::new(&cw, i.crosswalk_points, cfg.dropout, device),
            fusion: TransformerEncoderConfig::new(d, v.ff_dim, v.heads, v.fusion_layers)
                .with_dropout(cfg.dropout)
                .init(device),
            segment_points: v.segment_points,
        }
    }

    /// # Shapes
    /// - see [`ModelInput`]; output tokens `[B, A + L·P/10 + C·Q/10, d]`
    pub fn forward(&self, input: &ModelInput) -> SceneEncoding {
        let [b, a, t, f] = input.agents.dims();
        // Padded steps are zeroed (the LSTM is not packed, as in the released code).
        let agents = input.agents.clone() * input.agents_mask.clone().unsqueeze_dim::<4>(3);
        let ego = self.ego.forward(agents.clone().narrow(1, 0, 1).reshape([b, t, f]));
        let mut agent_tokens = vec![ego.unsqueeze_dim::<3>(1)];
        if a > 1 {
            let n =
                self.neighbours.forward(agents.narrow(1, 1, a - 1).reshape([b * (a - 1), t, f]));
            let d = n.dims()[1];
            agent_tokens.push(n.reshape([b, a - 1, d]));
        }
        let agent_tokens = Tensor::cat(agent_tokens, 1);
        // An agent is padding when it is not valid at the current step; the ego never is.
        let current = input.agents_mask.clone().narrow(2, t - 1, 1).reshape([b, a]);
        let ego_col = Tensor::<2>::ones([b, 1], &current.device());
        let current = if a > 1 {
            Tensor::cat(vec![ego_col, current.narrow(1, 1, a - 1)], 1)
        } else {
            ego_col
        };
        let agent_pad = current.lower_equal_scalar(0.5);

        let lanes = self.lanes.forward(input.lanes.clone());
        let (lane_tokens, lane_pad) =
            segment_max_pool(lanes, input.lanes_mask.clone(), self.segment_points);
        let cws = self.crosswalks.forward(input.crosswalks.clone());
        let (cw_tokens, cw_pad) =
            segment_max_pool(cws, input.crosswalks_mask.clone(), self.segment_points);

        let tokens = Tensor::cat(vec![agent_tokens, lane_tokens, cw_tokens], 1);
        let pad = Tensor::cat(vec![agent_pad, lane_pad, cw_pad], 1);
        let tokens =
            self.fusion.forward(TransformerEncoderInput::new(tokens).mask_pad(pad.clone()));
        SceneEncoding { tokens, pad }
    }
}

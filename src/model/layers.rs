//! Small building blocks shared by the encoders and heads: attention blocks, positional
//! encoding, channels-last convolution and upsampling built from matmuls and reshapes,
//! masked max-pooling.
//!
//! Why our own convolution and upsampling: burn-ndarray's conv2d backward is ~30× slower
//! than its forward (1.6 s for a 3×3, 16 → 4 conv on 40 × 64² maps, measured) and it has no
//! bilinear-interpolation backward at all. im2col + one matmul is exact, fast on every
//! backend, and keeps the decoder channels-last (no permutes between layers).

use burn::module::{Module, Param};
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::{Bool, Device, Tensor, TensorData};

/// Linear → GELU → Dropout → Linear → Dropout (the transformer feed-forward).
#[derive(Module, Debug)]
pub struct FeedForward {
    fc1: Linear,
    fc2: Linear,
    dropout: Dropout,
}

impl FeedForward {
    /// `d → hidden → d`.
    pub fn new(d: usize, hidden: usize, dropout: f64, device: &Device) -> Self {
        Self {
            fc1: LinearConfig::new(d, hidden).init(device),
            fc2: LinearConfig::new(hidden, d).init(device),
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    /// # Shapes
    /// - x: `[..., d]` → `[..., d]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let h = self.dropout.forward(gelu(self.fc1.forward(x)));
        self.dropout.forward(self.fc2.forward(h))
    }
}

/// Multi-head attention with the burn defaults we use everywhere (dropout from the config).
pub fn mha(d: usize, heads: usize, dropout: f64, device: &Device) -> MultiHeadAttention {
    MultiHeadAttentionConfig::new(d, heads).with_dropout(dropout).init(device)
}

/// Post-norm cross-attention block (the STrajNet/OPGP `CrossAttention`):
/// `x = LN(MHA(q, kv) + q)`, `out = LN(FFN(x) + x)`.
#[derive(Module, Debug)]
pub struct CrossAttentionBlock {
    attn: MultiHeadAttention,
    norm1: LayerNorm,
    ffn: FeedForward,
    norm2: LayerNorm,
}

impl CrossAttentionBlock {
    /// Width `d`, `heads`, feed-forward width `ff`.
    pub fn new(d: usize, heads: usize, ff: usize, dropout: f64, device: &Device) -> Self {
        Self {
            attn: mha(d, heads, dropout, device),
            norm1: LayerNormConfig::new(d).init(device),
            ffn: FeedForward::new(d, ff, dropout, device),
            norm2: LayerNormConfig::new(d).init(device),
        }
    }

    /// # Shapes
    /// - query: `[B, Nq, d]`, kv: `[B, Nk, d]`, pad (true = ignore key): `[B, Nk]`
    /// - output: `[B, Nq, d]`
    pub fn forward(
        &self,
        query: Tensor<3>,
        kv: Tensor<3>,
        pad: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let mut input = MhaInput::new(query.clone(), kv.clone(), kv);
        if let Some(p) = pad {
            input = input.mask_pad(p);
        }
        let x = self.norm1.forward(self.attn.forward(input).context + query);
        self.norm2.forward(self.ffn.forward(x.clone()) + x)
    }
}

/// Sinusoidal positional encoding `[len, d]` (base 10000, sin on even, cos on odd channels).
pub fn sinusoidal_encoding(len: usize, d: usize, device: &Device) -> Tensor<2> {
    let mut v = vec![0f32; len * d];
    for p in 0..len {
        for i in 0..d {
            let freq = (10000f64).powf(-((i / 2 * 2) as f64) / d as f64);
            let a = p as f64 * freq;
            v[p * d + i] = if i % 2 == 0 { a.sin() } else { a.cos() } as f32;
        }
    }
    Tensor::from_data(TensorData::new(v, [len, d]), device)
}

/// Interpolation matrix `[2n, n]` of a ×2 linear resize with `align_corners = true`.
fn linear_2x_matrix(n: usize) -> Vec<f32> {
    let m = 2 * n;
    let mut w = vec![0f32; m * n];
    for o in 0..m {
        let src = if m > 1 { o as f64 * (n as f64 - 1.0) / (m as f64 - 1.0) } else { 0.0 };
        let i0 = (src.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        let f = (src - i0 as f64) as f32;
        w[o * n + i0] += 1.0 - f;
        w[o * n + i1] += f;
    }
    w
}

/// The transposed interpolation matrix `[n, 2n]` of a ×2 linear resize (`align_corners =
/// true`) along an axis of length `n`: what [`upsample_bilinear_2x_with`] multiplies by. A
/// constant of the layer; modules build it once ([`crate::model::occupancy_head`]).
pub fn linear_2x_resize(n: usize, device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(linear_2x_matrix(n), [2 * n, n]), device).transpose()
}

/// Bilinear ×2 upsampling with `align_corners = true` (PyTorch semantics), as two matrix
/// products so it has a backward pass on every backend (burn-ndarray has no bilinear
/// backward).
///
/// # Shapes
/// - x: `[N, C, H, W]` → `[N, C, 2H, 2W]`
pub fn upsample_bilinear_2x(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let device = x.device();
    upsample_bilinear_2x_with(x, linear_2x_resize(w, &device), linear_2x_resize(h, &device))
}

/// [`upsample_bilinear_2x`] with its matrices given (built once by [`linear_2x_resize`]).
///
/// # Shapes
/// - x: `[N, C, H, W]`, mw: `[W, 2W]`, mh: `[H, 2H]` → `[N, C, 2H, 2W]`
pub fn upsample_bilinear_2x_with(x: Tensor<4>, mw: Tensor<2>, mh: Tensor<2>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    // [2W, W]ᵀ applied along W.
    let x = x.reshape([n * c * h, w]).matmul(mw).reshape([n, c, h, 2 * w]);
    let x = x.swap_dims(2, 3).reshape([n * c * 2 * w, h]).matmul(mh);
    x.reshape([n, c, 2 * w, 2 * h]).swap_dims(2, 3)
}

/// Max-pool of point features over consecutive groups of `seg` points, ignoring invalid
/// points. A segment with no valid point gives a zero vector and is reported as padding.
///
/// # Shapes
/// - x: `[B, G, P, d]`, valid: `[B, G, P]` (1 = valid)
/// - output: (`[B, G·P/seg, d]`, padding mask `[B, G·P/seg]`, true = padding)
pub fn segment_max_pool(
    x: Tensor<4>,
    valid: Tensor<3>,
    seg: usize,
) -> (Tensor<3>, Tensor<2, Bool>) {
    let [b, g, p, d] = x.dims();
    let ns = p / seg;
    let invalid = valid.clone().lower_equal_scalar(0.5);
    let x = x.mask_fill(invalid.unsqueeze_dim::<4>(3).expand([b, g, p, d]), -1.0e9);
    let x: Tensor<5> = x.reshape([b, g, ns, seg, d]);
    let pooled = x.max_dim(3).reshape([b, g * ns, d]);
    let seg_valid = valid.reshape([b, g * ns, seg]).max_dim(2).reshape([b, g * ns]);
    let pad = seg_valid.lower_equal_scalar(0.5);
    let pooled = pooled.mask_fill(pad.clone().unsqueeze_dim::<3>(2).expand([b, g * ns, d]), 0.0);
    (pooled, pad)
}

/// k × k convolution, stride 1, zero "same" padding, channels last. On burn-flex it is
/// burn's `conv2d` (im2col + gemm) between two permutes; elsewhere a sum of k² shifted
/// matmuls (burn-ndarray's conv2d backward is ~30× its forward, and im2col by concatenating
/// along the channel axis was 8× slower there). Measured forward + backward of a 3 × 3,
/// 64 → 32 conv on 40 maps of 32² on flex (`cargo bench --bench model`, `layers/conv3x3`):
/// 217 ms via conv2d, 358 ms as shifted matmuls. The weight layout (and checkpoints) are the
/// same either way.
#[derive(Module, Debug)]
pub struct ConvSame {
    /// Weight `[k²·Cin, Cout]`, rows ordered (dy, dx, cin); bias `[Cout]`.
    linear: Linear,
    kernel: usize,
}

impl ConvSame {
    /// `cin → cout` with an odd `kernel`.
    pub fn new(cin: usize, cout: usize, kernel: usize, device: &Device) -> Self {
        Self { linear: LinearConfig::new(kernel * kernel * cin, cout).init(device), kernel }
    }

    /// This convolution with its bias replaced by `bias` (`Cout` values; e.g. a prior
    /// probability for logits).
    pub fn with_bias(mut self, bias: Tensor<1>) -> Self {
        self.linear.bias = Some(Param::from_tensor(bias));
        self
    }

    /// The same convolution from PyTorch/burn `Conv2d` weights `[Cout, Cin, k, k]` and bias
    /// `[Cout]` (imports, and the test against burn's own conv).
    pub fn from_conv2d_weights(weight: Tensor<4>, bias: Tensor<1>) -> Self {
        let [cout, cin, k, _] = weight.dims();
        // [Cout, Cin, ky, kx] → [ky, kx, Cin, Cout] → rows (dy, dx, cin).
        let w = weight.permute([2, 3, 1, 0]).reshape([k * k * cin, cout]);
        let linear = Linear { weight: Param::from_tensor(w), bias: Some(Param::from_tensor(bias)) };
        Self { linear, kernel: k }
    }

    /// # Shapes
    /// - x: `[N, H, W, Cin]` → `[N, H, W, Cout]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let k = self.kernel;
        if k == 1 {
            return self.linear.forward(x);
        }
        if crate::compute::is_flex(&x.device()) {
            self.forward_conv2d(x)
        } else {
            self.forward_shifted(x)
        }
    }

    /// [`Self::forward`] through burn's `conv2d` (NCHW) between two permutes: the flex path.
    ///
    /// # Shapes
    /// - x: `[N, H, W, Cin]` → `[N, H, W, Cout]`
    pub fn forward_conv2d(&self, x: Tensor<4>) -> Tensor<4> {
        let k = self.kernel;
        let c = x.dims()[3];
        let cout = self.linear.weight.dims()[1];
        // Rows (dy, dx, cin) → [Cout, Cin, ky, kx].
        let weight = self.linear.weight.val().reshape([k, k, c, cout]).permute([3, 2, 0, 1]);
        let bias = self.linear.bias.as_ref().map(|b| b.val());
        let p = k / 2;
        let options = burn::tensor::ops::ConvOptions::new([1, 1], [p, p], [1, 1], 1);
        let y = burn::tensor::module::conv2d(x.permute([0, 3, 1, 2]), weight, bias, options);
        y.permute([0, 2, 3, 1])
    }

    /// [`Self::forward`] as a sum of k² shifted matmuls over the zero-padded map: the path of
    /// every backend but flex.
    ///
    /// # Shapes
    /// - x: `[N, H, W, Cin]` → `[N, H, W, Cout]`
    pub fn forward_shifted(&self, x: Tensor<4>) -> Tensor<4> {
        let k = self.kernel;
        if k == 1 {
            return self.linear.forward(x);
        }
        let [n, h, w, c] = x.dims();
        let p = k / 2;
        let device = x.device();
        let x = Tensor::cat(
            vec![Tensor::zeros([n, p, w, c], &device), x, Tensor::zeros([n, p, w, c], &device)],
            1,
        );
        let x = Tensor::cat(
            vec![
                Tensor::zeros([n, h + 2 * p, p, c], &device),
                x,
                Tensor::zeros([n, h + 2 * p, p, c], &device),
            ],
            2,
        );
        let weight = self.linear.weight.val();
        let cout = weight.dims()[1];
        let mut acc: Option<Tensor<2>> = None;
        for dy in 0..k {
            for dx in 0..k {
                let cols = x.clone().narrow(1, dy, h).narrow(2, dx, w).reshape([n * h * w, c]);
                let y = cols.matmul(weight.clone().narrow(0, (dy * k + dx) * c, c));
                acc = Some(match acc {
                    Some(a) => a + y,
                    None => y,
                });
            }
        }
        let mut y = acc.unwrap_or_else(|| Tensor::zeros([n * h * w, cout], &device));
        if let Some(b) = &self.linear.bias {
            y = y + b.val().unsqueeze_dim::<2>(0);
        }
        y.reshape([n, h, w, cout])
    }
}

/// Non-overlapping p × p patch embedding (a stride-p conv) as reshape + linear.
///
/// # Shapes
/// - x: `[B, H, W, C]` → `[B, H/p, W/p, p²·C]` (feed it to a `Linear(p²C → E)`)
pub fn patchify(x: Tensor<4>, p: usize) -> Tensor<4> {
    if p == 1 {
        return x;
    }
    let [b, h, w, c] = x.dims();
    let x: Tensor<6> = x.reshape([b, h / p, p, w / p, p, c]);
    x.permute([0, 1, 3, 2, 4, 5]).reshape([b, h / p, w / p, p * p * c])
}

/// Bilinear ×2 upsampling (`align_corners = true`) of a channels-last map.
///
/// # Shapes
/// - x: `[N, H, W, C]` → `[N, 2H, 2W, C]`
pub fn upsample_bilinear_2x_nhwc(x: Tensor<4>) -> Tensor<4> {
    upsample_bilinear_2x(x.permute([0, 3, 1, 2])).permute([0, 2, 3, 1])
}

/// [`upsample_bilinear_2x_nhwc`] with its matrices given (built once by [`linear_2x_resize`]).
///
/// # Shapes
/// - x: `[N, H, W, C]`, mw: `[W, 2W]`, mh: `[H, 2H]` → `[N, 2H, 2W, C]`
pub fn upsample_bilinear_2x_nhwc_with(x: Tensor<4>, mw: Tensor<2>, mh: Tensor<2>) -> Tensor<4> {
    upsample_bilinear_2x_with(x.permute([0, 3, 1, 2]), mw, mh).permute([0, 2, 3, 1])
}

/// A constant of the forward pass that a module built once (at init, for the sizes its config
/// gives; it moves with the module between devices and is no parameter, so checkpoints do
/// not hold it): `cached` when its shape is `dims`, else a fresh one from `build` (a caller
/// that feeds other sizes still gets the right values).
pub fn constant_or<const D: usize, K: burn::tensor::kind::Basic>(
    cached: &Tensor<D, K>,
    dims: [usize; D],
    build: impl FnOnce() -> Tensor<D, K>,
) -> Tensor<D, K> {
    if cached.dims() == dims { cached.clone() } else { build() }
}

/// Nearest-neighbour upsampling of a channels-last map by an integer factor.
///
/// # Shapes
/// - x: `[N, H, W, C]` → `[N, fH, fW, C]`
pub fn upsample_nearest_nhwc(x: Tensor<4>, factor: usize) -> Tensor<4> {
    if factor == 1 {
        return x;
    }
    let [n, h, w, c] = x.dims();
    let x: Tensor<6> = x.reshape([n, h, 1, w, 1, c]);
    x.expand([n, h, factor, w, factor, c]).reshape([n, h * factor, w * factor, c])
}

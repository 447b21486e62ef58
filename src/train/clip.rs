//! Gradient clipping by the global norm, torch's `clip_grad_norm_` (what the released code
//! calls with max norm 5): one L2 norm over every parameter's gradient together, and when it
//! exceeds `max_norm` every gradient is multiplied by `max_norm / (norm + 1e-6)`, so the
//! update keeps its direction. burn's `GradientClippingConfig::Norm` clips each parameter
//! tensor by its own norm instead, which changes the direction of the update.
//!
//! The squared norm is summed on the device ([`squared_grad_norm`], f32, each gradient
//! reduced one axis at a time and no axis longer than 65,536: reductions to one value over
//! more elements are wrong on lavapipe, docs/DEVELOPMENT.md "GPU facts"), so a training step
//! reads it back together with its losses in one transfer; [`clip_grad_norm`] is the
//! one-call form.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// torch's `eps` in `clip_coef = max_norm / (total_norm + 1e-6)`.
pub const CLIP_EPS: f64 = 1e-6;

/// The longest axis reduced in one go: on lavapipe a reduction to one value over more than
/// 65,536 elements is wrong, also along a dimension (a `[1, 100_003]` `sum_dim(1)` summed the
/// first 65,536; `tests/gpu/gpu_model.rs`).
const MAX_REDUCED_AXIS: usize = 65_536;

/// Row length of the chunks a long vector is cut into before it is summed.
const CHUNK: usize = 4_096;

/// Sum of a vector, `[1]`: in rows of [`CHUNK`] (the last one zero-padded) as long as it is
/// longer than [`MAX_REDUCED_AXIS`].
fn sum_vector(mut x: Tensor<1>) -> Tensor<1> {
    loop {
        let n = x.dims()[0];
        if n <= MAX_REDUCED_AXIS {
            return x.reshape([1, n]).sum_dim(1).reshape([1]);
        }
        let rows = n.div_ceil(CHUNK);
        if rows * CHUNK > n {
            let pad = Tensor::zeros([rows * CHUNK - n], &x.device());
            x = Tensor::cat(vec![x, pad], 0);
        }
        x = x.reshape([rows, CHUNK]).sum_dim(1).reshape([rows]);
    }
}

/// Sum of the squares of all elements, `[1]`, reduced along the last axis and then over the
/// rows (never one reduction over the whole tensor, nor over an axis longer than
/// [`MAX_REDUCED_AXIS`]).
fn sum_of_squares<const D: usize>(g: Tensor<D>) -> Tensor<1> {
    let dims = g.dims();
    let cols = dims[D - 1];
    let rows: usize = dims[..D - 1].iter().product();
    let sq = g.square();
    if cols > MAX_REDUCED_AXIS {
        return sum_vector(sq.reshape([rows * cols]));
    }
    sum_vector(sq.reshape([rows, cols]).sum_dim(1).reshape([rows]))
}

/// Adds up the squared gradients of one module's parameters on the device.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let Some(g) = self.grads.get::<D>(param.id) else { return };
        let s = sum_of_squares(g);
        self.sum = Some(match self.sum.take() {
            Some(acc) => acc + s,
            None => s,
        });
    }
}

/// Multiplies every gradient of one module's parameters by a factor.
struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// The squared L2 norm of all of `module`'s gradients in `grads` taken together, `[1]` on
/// the gradients' device, not read back (`None` when `grads` holds none of them).
pub fn squared_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> Option<Tensor<1>> {
    let mut v = SquaredNorm { grads, sum: None };
    module.visit(&mut v);
    v.sum
}

/// The L2 norm of all of `module`'s gradients in `grads` taken together (one readback; 0
/// without gradients, NaN when the sum cannot be read back as f32).
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    let Some(sq) = squared_grad_norm(module, grads) else { return 0.0 };
    match sq.into_data().try_to_vec::<f32>() {
        Ok(v) => v.first().map_or(f64::NAN, |&s| f64::from(s).sqrt()),
        Err(_) => f64::NAN,
    }
}

/// Scales `grads` as [`clip_grad_norm`] does, given their global `norm` (read back with the
/// step's losses). `max_norm <= 0` or a non-finite norm leaves them unchanged (torch would
/// scale by NaN; the caller stops on the loss).
pub fn clip_to_norm<M: Module>(module: &M, grads: &mut GradientsParams, norm: f64, max_norm: f32) {
    let max = f64::from(max_norm);
    // torch multiplies by min(1, max / (norm + eps)) always; a factor of 1 is skipped here.
    let factor = max / (norm + CLIP_EPS);
    if max > 0.0 && norm.is_finite() && factor < 1.0 {
        module.visit(&mut Scale { grads, factor: factor as f32 });
    }
}

/// Clips `grads` in place to a global L2 norm of at most `max_norm` (module docs) and
/// returns the norm before clipping. `max_norm <= 0` leaves them unchanged. A non-finite
/// norm leaves them unchanged too (torch would scale by NaN); the caller stops on the loss.
pub fn clip_grad_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f64 {
    let norm = global_grad_norm(module, grads);
    clip_to_norm(module, grads, norm, max_norm);
    norm
}

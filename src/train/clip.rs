//! Gradient clipping by the global norm, torch's `clip_grad_norm_` (what the released code
//! calls with max norm 5): one L2 norm over every parameter's gradient together, and when it
//! exceeds `max_norm` every gradient is multiplied by `max_norm / (norm + 1e-6)`, so the
//! update keeps its direction. burn's `GradientClippingConfig::Norm` clips each parameter
//! tensor by its own norm instead, which changes the direction of the update.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// torch's `eps` in `clip_coef = max_norm / (total_norm + 1e-6)`.
pub const CLIP_EPS: f64 = 1e-6;

/// Sums the squares of the gradients of one module's parameters (on the host, in f64).
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: f64,
    failed: bool,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let Some(g) = self.grads.get::<D>(param.id) else { return };
        // Read back rather than reduce on the device: whole-tensor reductions over more than
        // 65,536 elements were wrong on lavapipe (DESIGN.md "GPU").
        match g.into_data().try_to_vec::<f32>() {
            Ok(v) => self.sum += v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>(),
            Err(_) => self.failed = true,
        }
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

/// The L2 norm of all of `module`'s gradients in `grads` taken together (NaN when a gradient
/// cannot be read back as f32).
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    let mut v = SquaredNorm { grads, sum: 0.0, failed: false };
    module.visit(&mut v);
    if v.failed { f64::NAN } else { v.sum.sqrt() }
}

/// Clips `grads` in place to a global L2 norm of at most `max_norm` (module docs) and
/// returns the norm before clipping. `max_norm <= 0` leaves them unchanged. A non-finite
/// norm leaves them unchanged too (torch would scale by NaN); the caller stops on the loss.
pub fn clip_grad_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f64 {
    let norm = global_grad_norm(module, grads);
    let max = f64::from(max_norm);
    // torch multiplies by min(1, max / (norm + eps)) always; a factor of 1 is skipped here.
    let factor = max / (norm + CLIP_EPS);
    if max > 0.0 && norm.is_finite() && factor < 1.0 {
        module.visit(&mut Scale { grads, factor: factor as f32 });
    }
    norm
}

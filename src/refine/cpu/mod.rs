//! CPU twins of the three refiner kernels. Each is written as a loop over the kernel's
//! invocations, reading the same [`crate::refine::layout`] structs and flat buffers as the
//! WGSL, so `tests/gpu/gpu_refine.rs` can compare them element by element. They are also the
//! fallback path of [`crate::refine::Refiner`] (called per problem, with rayon over problems).
//!
//! | twin | shader |
//! |---|---|
//! | [`frenet_gather`] | `shaders/frenet_gather.wgsl` |
//! | [`occupancy_cost`] | `shaders/occupancy_cost.wgsl` |
//! | [`gauss_newton`] | `shaders/gauss_newton.wgsl` |

pub mod frenet_gather;
pub mod gauss_newton;
pub mod occupancy_cost;

pub use frenet_gather::{PixelLine, frenet_gather};
pub use gauss_newton::gauss_newton;
pub use occupancy_cost::occupancy_cost;

/// `floor` without a libm call: the default x86-64 target has no SSE4.1 `roundss`, and a call
/// per Frenet cell dominated `frenet_gather`. Exactly WGSL/IEEE floor for every input
/// (|x| ≥ 2³¹, ±inf and NaN are returned unchanged, as they are already integral or NaN).
#[inline]
pub fn floor_f32(x: f32) -> f32 {
    if x.is_nan() || x.abs() >= 2_147_483_648.0 {
        return x;
    }
    let t = x as i32 as f32;
    if t > x { t - 1.0 } else { t }
}

/// `ceil` without a libm call; see [`floor_f32`].
#[inline]
pub fn ceil_f32(x: f32) -> f32 {
    if x.is_nan() || x.abs() >= 2_147_483_648.0 {
        return x;
    }
    let t = x as i32 as f32;
    if t < x { t + 1.0 } else { t }
}

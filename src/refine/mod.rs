//! Stage 2 of OPGP: the occupancy-guided Frenet refiner.
//!
//! The network's top plan is projected onto the reference route ([`frenet`]); the stage-2
//! occupancy (u8, already combined over classes) is reduced to the column masses of a
//! corridor as wide as the ego along the route (`frenet_gather`), then to prefix sums and the
//! next confident station per frame (`occupancy_cost`), and a damped Gauss-Newton
//! optimisation in positions of the progress, comfort, route, red-light, occupancy-safety and
//! imitation costs refines the plan (`gauss_newton`, banded normal equations). The math is in
//! [`problem`]; each of the three steps exists twice, as a WGSL kernel (`shaders/*.wgsl`,
//! driven from [`gpu`]) and as its CPU twin of the same name in [`cpu`], both reading the
//! `Pod` structs of [`layout`]. [`Refiner`] picks the GPU when it is given a
//! [`crate::gpu::GpuContext`] and the CPU twins (rayon over problems) otherwise.

pub mod batch;
pub mod bench;
pub mod config;
pub mod cpu;
pub mod frenet;
pub mod gpu;
pub mod layout;
pub mod problem;

pub use batch::{RefineBatch, RefineProblem, RefineTimings, RefinedBatch, RefinedPlan, Refiner};
pub use config::RefinerConfig;
pub use frenet::{FrenetError, ReferenceLine};

use crate::shapes::N_STEPS;

/// Optimisation variables: ṡ_0..ṡ_49 then ḋ_0..ḋ_49.
pub const N_VARS: usize = 2 * N_STEPS;
/// Residual blocks.
pub const N_BLOCKS: usize = 10;

/// The residual blocks, in the order of [`layout::GnSummary::costs`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum Block {
    /// ṡ_k − v_limit.
    Progress = 0,
    /// s̈_k.
    Accel = 1,
    /// s⃛_k.
    Jerk = 2,
    /// d̈_k.
    LatAccel = 3,
    /// d_k.
    Route = 4,
    /// Penetration of the front past the red light's stop point.
    RedLight = 5,
    /// c_safe of the front, interpolated between occupancy frames.
    Safety = 6,
    /// s_k − ŝ_k.
    ImitationS = 7,
    /// d_k − d̂_k.
    ImitationD = 8,
    /// min(ṡ_k, 0).
    Reverse = 9,
}

impl Block {
    /// All blocks in index order.
    pub const ALL: [Block; N_BLOCKS] = [
        Block::Progress,
        Block::Accel,
        Block::Jerk,
        Block::LatAccel,
        Block::Route,
        Block::RedLight,
        Block::Safety,
        Block::ImitationS,
        Block::ImitationD,
        Block::Reverse,
    ];

    /// The blocks of the s-part (variables ṡ): progress, accel, jerk, red light, safety,
    /// imitation along the route, reverse.
    pub const S_PART: [Block; 7] = [
        Block::Progress,
        Block::Accel,
        Block::Jerk,
        Block::RedLight,
        Block::Safety,
        Block::ImitationS,
        Block::Reverse,
    ];

    /// The blocks of the d-part (variables ḋ): lateral acceleration, route, imitation across.
    pub const D_PART: [Block; 3] = [Block::LatAccel, Block::Route, Block::ImitationD];

    /// Snake-case name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            Block::Progress => "progress",
            Block::Accel => "accel",
            Block::Jerk => "jerk",
            Block::LatAccel => "lat_accel",
            Block::Route => "route",
            Block::RedLight => "red_light",
            Block::Safety => "safety",
            Block::ImitationS => "imitation_s",
            Block::ImitationD => "imitation_d",
            Block::Reverse => "reverse",
        }
    }
}

/// Why the optimisation of one problem stopped. The codes are shared with the WGSL kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Termination {
    /// A convergence test held (‖Jᵀr‖∞ below `grad_tol`, or an accepted step lowered the
    /// cost by less than the tolerances) before the iteration limit.
    Converged,
    /// The iteration limit was reached; the best (= last accepted) iterate is returned.
    MaxIterations,
    /// An input (plan, state or route) was not finite, or the route had fewer than two
    /// distinct points; the problem was not solved and the network plan is returned
    /// (non-finite values replaced by 0).
    NonFiniteInput,
    /// Steps kept being rejected until the damping exceeded `lambda_max`: no descent was left
    /// at f32 precision. The best iterate is returned, but it is not a converged one.
    Stalled,
}

impl Termination {
    /// The code used in [`layout::GnSummary::termination`].
    pub fn code(self) -> u32 {
        match self {
            Termination::Converged => 0,
            Termination::MaxIterations => 1,
            Termination::NonFiniteInput => 2,
            Termination::Stalled => 3,
        }
    }

    /// Inverse of [`Termination::code`]; unknown codes read as `NonFiniteInput` (nothing else
    /// can be trusted about such a result).
    pub fn from_code(code: u32) -> Self {
        match code {
            0 => Termination::Converged,
            1 => Termination::MaxIterations,
            3 => Termination::Stalled,
            _ => Termination::NonFiniteInput,
        }
    }
}

/// Errors of the refiner API (solver outcomes are data, see [`Termination`]).
#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    /// A configuration field is out of range.
    #[error("refiner config: {field} {reason}")]
    Config {
        /// Field name.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// An input array has the wrong length.
    #[error("refine batch: {what} has {got} values, expected {expected}")]
    Shape {
        /// Which array.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A dispatch would exceed the device's workgroup limit per dimension (checked in every
    /// build, not only with debug assertions).
    #[error(
        "refiner gpu: {what} needs {groups} workgroups in one dimension, the device allows {limit}"
    )]
    DispatchTooLarge {
        /// Which kernel.
        what: &'static str,
        /// Workgroups asked for.
        groups: u64,
        /// The limit.
        limit: u32,
    },
    /// A binding would exceed the device's `max_storage_buffer_binding_size`.
    #[error("refiner gpu: {what} needs a {bytes}-byte binding, the device allows {limit}")]
    BindingTooLarge {
        /// Which buffer.
        what: &'static str,
        /// Bytes asked for.
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// Device-resident occupancy was given to a refiner without a GPU.
    #[error("refiner: occupancy on the device needs a refiner with a GPU")]
    NoGpu,
    /// The GPU path failed (validation error, lost device, failed readback).
    #[error("refiner on the gpu")]
    Gpu(#[from] crate::gpu::GpuRunError),
}

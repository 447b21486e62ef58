//! WGSL sources of the refiner kernels (and of `stage2_occupancy`, which feeds them from the
//! network's buffers), each assembled as `common.wgsl` + the kernel's file
//! (one entry point `main` per kernel). The same strings are parsed and validated by naga in
//! `tests/gpu/gpu_refine.rs`, so a shader error fails on CPU-only CI too.

/// Which kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderId {
    /// `shaders/frenet_gather.wgsl`.
    FrenetGather,
    /// `shaders/occupancy_cost.wgsl`.
    OccupancyCost,
    /// `shaders/gauss_newton.wgsl`.
    GaussNewton,
    /// `shaders/reference_line.wgsl`.
    ReferenceLine,
    /// `shaders/stage2_occupancy.wgsl`.
    Stage2Occupancy,
}

/// Shared structs and helpers (`shaders/common.wgsl`).
pub const COMMON: &str = include_str!("../../../shaders/common.wgsl");
/// `common.wgsl` + `frenet_gather.wgsl`.
pub const FRENET_GATHER: &str = concat!(
    include_str!("../../../shaders/common.wgsl"),
    include_str!("../../../shaders/frenet_gather.wgsl")
);
/// `common.wgsl` + `occupancy_cost.wgsl`.
pub const OCCUPANCY_COST: &str = concat!(
    include_str!("../../../shaders/common.wgsl"),
    include_str!("../../../shaders/occupancy_cost.wgsl")
);
/// `common.wgsl` + `gauss_newton.wgsl`.
pub const GAUSS_NEWTON: &str = concat!(
    include_str!("../../../shaders/common.wgsl"),
    include_str!("../../../shaders/gauss_newton.wgsl")
);

/// `common.wgsl` + `reference_line.wgsl`.
pub const REFERENCE_LINE: &str = concat!(
    include_str!("../../../shaders/common.wgsl"),
    include_str!("../../../shaders/reference_line.wgsl")
);
/// `common.wgsl` + `stage2_occupancy.wgsl`.
pub const STAGE2_OCCUPANCY: &str = concat!(
    include_str!("../../../shaders/common.wgsl"),
    include_str!("../../../shaders/stage2_occupancy.wgsl")
);

impl ShaderId {
    /// Every kernel.
    pub const ALL: [ShaderId; 5] = [
        ShaderId::FrenetGather,
        ShaderId::OccupancyCost,
        ShaderId::GaussNewton,
        ShaderId::ReferenceLine,
        ShaderId::Stage2Occupancy,
    ];

    /// The assembled WGSL source.
    pub fn source(self) -> &'static str {
        match self {
            ShaderId::FrenetGather => FRENET_GATHER,
            ShaderId::OccupancyCost => OCCUPANCY_COST,
            ShaderId::GaussNewton => GAUSS_NEWTON,
            ShaderId::ReferenceLine => REFERENCE_LINE,
            ShaderId::Stage2Occupancy => STAGE2_OCCUPANCY,
        }
    }

    /// Pipeline label, `opgp.<name>`.
    pub fn label(self) -> &'static str {
        match self {
            ShaderId::FrenetGather => "opgp.frenet_gather",
            ShaderId::OccupancyCost => "opgp.occupancy_cost",
            ShaderId::GaussNewton => "opgp.gauss_newton",
            ShaderId::ReferenceLine => "opgp.reference_line",
            ShaderId::Stage2Occupancy => "opgp.stage2_occupancy",
        }
    }

    /// Its compute pipeline and bind-group layout (uniform at 0, `n_storage` storage buffers).
    pub fn pipeline(
        self,
        device: &wgpu::Device,
        n_storage: u32,
    ) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
        crate::gpu::buffers::make_pipeline(device, self.label(), self.source(), n_storage)
    }
}

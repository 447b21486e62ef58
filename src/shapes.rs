//! Every grid, plan and class constant that more than one module uses, with its source
//! (`DESIGN.md`, "Fixed numbers"). Configurable sizes (feature grids, network widths) live in
//! their config structs; these are the shapes the network's heads, stage 2 and the planning
//! metrics agree on and cannot change independently.

/// Plan steps: 5 s at 10 Hz, t = 0.1..5.0 s (paper).
pub const N_STEPS: usize = 50;
/// Time between plan steps, seconds (paper: 10 Hz).
pub const PLAN_DT_S: f32 = 0.1;
/// Predicted occupancy frames, t = 1..5 s at 1 Hz (paper).
pub const N_PRED_FRAMES: usize = 5;
/// Occupancy frames on stage 2's Frenet grid: the current observed one and the 5 predicted.
pub const N_FRAMES: usize = N_PRED_FRAMES + 1;
/// Classes of the predicted occupancy: vehicle, pedestrian, cyclist, occluded (paper).
pub const N_CLASSES: usize = 4;
/// Classes of the observed occupancy (history and current frame): vehicle, pedestrian, cyclist.
pub const N_CURRENT_CLASSES: usize = 3;
/// Names of the predicted classes, in channel order (reports, JSON keys).
pub const CLASS_NAMES: [&str; N_CLASSES] = ["vehicle", "pedestrian", "cyclist", "occluded"];
/// Side of the network's occupancy grid, pixels (paper: 128 x 128).
pub const GRID_SIZE: u32 = 128;
/// Pixels per occupancy frame (128 x 128).
pub const GRID_PIXELS: usize = (GRID_SIZE * GRID_SIZE) as usize;
/// Pixels per metre of the occupancy grid (paper and code: 1.6, so 80 m x 80 m).
pub const PIXELS_PER_M: f32 = 1.6;
/// Row of the SDC in the occupancy grid; x forward is up (decreasing row) (code).
pub const SDC_ROW: f32 = 96.0;
/// Column of the SDC in the occupancy grid; y left is decreasing column (code).
pub const SDC_COL: f32 = 64.0;
/// u8 values of stage-2 occupancy per problem: `[6 frames][128][128]` (frame 0 observed now,
/// 1..5 predicted), already combined over classes.
pub const REFINE_OCCUPANCY_LEN: usize = N_FRAMES * GRID_PIXELS;

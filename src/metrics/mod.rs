//! Metrics, mergeable across shards: occupancy (Waymo's official occupancy-flow metrics,
//! Table II) and planning (Table I).

pub mod occupancy;
pub mod planning;

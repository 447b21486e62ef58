//! Metrics, mergeable across shards: occupancy (Waymo's official occupancy-flow metrics,
//! Table II), planning (Table I) and the statistics of their uncertainty ([`stats`]).

pub mod occupancy;
pub mod planning;
pub mod stats;

//! One module per subcommand: a clap `Args` struct and a `run` function.

pub mod bench;
pub mod eval;
pub mod features;
pub mod info;
pub mod inspect;
pub mod merge;
pub mod plan;
pub mod preprocess;
pub mod render;
pub mod score_occupancy;
pub mod synth;
pub mod train;

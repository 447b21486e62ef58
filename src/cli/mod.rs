//! One module per subcommand: a clap `Args` struct and a `run` function.

pub mod info;
pub mod inspect;

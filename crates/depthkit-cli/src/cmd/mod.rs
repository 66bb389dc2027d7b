//! One module per subcommand. Each exposes a clap `Args` struct and `run(args) -> Result<Outcome>`.

pub mod bench;
pub mod common;
pub mod demo;
pub mod eval;
pub mod predict;
pub mod show;
pub mod stereo;
pub mod synth;
pub mod train;

//! One module per subcommand. Each exposes a clap `Args` struct and `run(args) -> Result<Outcome>`;
//! commands do not call each other. What several share: `common` (device flags, progress bars,
//! interrupts, output checks) and `train_progress` (what `train` and `demo` show of a training).

pub mod bench;
pub mod common;
pub mod demo;
pub mod eval;
pub mod predict;
pub mod predict_video;
pub mod runlist;
pub mod serve;
pub mod show;
pub mod stereo;
pub mod synth;
pub mod train;
pub mod train_progress;

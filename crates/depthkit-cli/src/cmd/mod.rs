//! One module per subcommand. Each exposes a clap `Args` struct and `run(args) -> Result<Outcome>`.

pub mod synth;

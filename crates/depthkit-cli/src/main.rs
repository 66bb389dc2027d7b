//! The `depthkit` command-line tool: a thin layer over the `depthkit` library.
//!
//! `main` parses the flags, runs one subcommand, prints an error chain once and maps the outcome
//! to an exit code: 0 success, 1 some inputs failed, 2 a fatal error (bad flags, no model, ...), 130 interrupted
//! (Ctrl-C) after saving.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;

/// Monocular depth estimation: Depth Anything V2 inference, DIODE data, training and evaluation.
#[derive(Debug, Parser)]
#[command(name = "depthkit", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Predict depth maps for images with Depth Anything V2.
    Predict(cmd::predict::PredictArgs),
    /// Time the model forward or the whole predict path.
    Bench(cmd::bench::BenchArgs),
    /// Generate a synthetic dataset in DIODE's layout and formats.
    Synth(cmd::synth::SynthArgs),
    /// Draw the tutorial's image / raw depth / masked depth figure for DIODE samples.
    Show(cmd::show::ShowArgs),
    /// Train the tutorial's ResNet U-Net on a DIODE-format dataset.
    Train(cmd::train::TrainArgs),
    /// Run the whole tutorial offline on synthetic data (synth, show, train, evaluate, predict).
    Demo(cmd::demo::DemoArgs),
}

/// What a subcommand reports when it did not fail outright.
pub enum Outcome {
    /// Everything worked.
    Success,
    /// The command ran, but some inputs failed (already reported).
    PartialFailure,
    /// Interrupted by Ctrl-C after saving its state (already reported); exit status 130.
    Interrupted,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result: anyhow::Result<Outcome> = match cli.command {
        Command::Predict(args) => cmd::predict::run(args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Synth(args) => cmd::synth::run(args),
        Command::Show(args) => cmd::show::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Demo(args) => cmd::demo::run(args),
    };
    match result {
        Ok(Outcome::Success) => ExitCode::SUCCESS,
        Ok(Outcome::PartialFailure) => ExitCode::from(1),
        Ok(Outcome::Interrupted) => ExitCode::from(130),
        Err(err) => {
            if is_broken_pipe(&err) {
                return ExitCode::SUCCESS;
            }
            eprintln!("error: {err:#}");
            ExitCode::from(2)
        }
    }
}

fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|e| {
        e.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

//! The `depthkit` command-line tool: a thin layer over the `depthkit` library.
//!
//! `main` parses the flags, runs one subcommand, prints an error chain once and maps the outcome
//! to an exit code: 0 success, 1 some inputs failed, 2 a fatal error (bad flags, no model, ...), 130 interrupted
//! (Ctrl-C) after saving.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;
mod serve;

/// Monocular depth estimation: Depth Anything V2 inference, DIODE data, training and evaluation.
#[derive(Debug, Parser)]
#[command(name = "depthkit", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    Predict(cmd::predict::PredictArgs),
    Bench(cmd::bench::BenchArgs),
    Synth(cmd::synth::SynthArgs),
    Show(cmd::show::ShowArgs),
    Stereo(cmd::stereo::StereoArgs),
    Serve(cmd::serve::ServeArgs),
    /// Score a model or saved predictions on DIODE: standard metrics, alignment, JSON report.
    ///
    /// AbsRel, SqRel, RMSE, RMSE(log), log10, SILog (λ = 0.5, not ×100) and δ < 1.25, 1.25²,
    /// 1.25³, per image on the valid pixels within [--min-depth, --max-depth], averaged over
    /// images (and pixel-pooled), overall and per domain, after the alignment the report names.
    /// Prints a table and writes a JSON report. The protocol: docs/evaluation.md.
    Eval(cmd::eval::EvalArgs),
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
    // Before any thread exists.
    depthkit::process::tune_for_kernels();
    for problem in depthkit::switches::problems() {
        eprintln!("warning: {problem}");
    }
    let cli = Cli::parse();
    let result: anyhow::Result<Outcome> = match cli.command {
        Command::Predict(args) => cmd::predict::run(args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Synth(args) => cmd::synth::run(args),
        Command::Show(args) => cmd::show::run(args),
        Command::Stereo(args) => cmd::stereo::run(args),
        Command::Serve(args) => cmd::serve::run(args),
        Command::Eval(args) => cmd::eval::run(args),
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

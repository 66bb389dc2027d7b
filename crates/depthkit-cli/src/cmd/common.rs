//! Flags and helpers shared by several subcommands.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use depthkit::device::DeviceChoice;
use depthkit::fsutil::{self, shown};
use depthkit::ops::Precision;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The model `predict`, `bench` and `eval` use when none is named.
pub const DEFAULT_MODEL: &str = "depth-anything/Depth-Anything-V2-Small-hf";

/// Where to run and with how many CPU threads.
#[derive(Debug, Clone, Args)]
pub struct DeviceArgs {
    /// Device: auto (a GPU if depthkit was built with one, else the CPU), cpu, cuda, cuda:N, metal.
    #[arg(long, default_value = "auto", value_parser = parse_device)]
    pub device: DeviceChoice,

    /// CPU threads for the tensor kernels and image processing (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

/// The arithmetic of matrix products and convolutions (`predict`, `eval`, `bench`).
#[derive(Debug, Clone, Args)]
pub struct DtypeArgs {
    /// f32, or bf16: the matrix products (linear layers, attention) round their inputs to
    /// bf16 and accumulate in f32, on the CPU's AMX tiles or else with its AVX512-BF16 dot
    /// products, like PyTorch's bf16 autocast; convolutions, normalisation and activations stay
    /// f32. Where the CPU has neither, bf16 falls back to f32 with a warning.
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: Dtype,
}

/// `--dtype`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Dtype {
    /// Full f32 arithmetic.
    F32,
    /// bf16 inputs to the matrix products, f32 accumulation.
    Bf16,
}

impl DtypeArgs {
    /// The precision to load models with: the one asked for, or f32 (with a warning) where
    /// bf16 is asked for and the CPU has no bf16 engine.
    pub fn precision(&self) -> Precision {
        let want = match self.dtype {
            Dtype::Bf16 => Precision::Bf16,
            Dtype::F32 => Precision::F32,
        };
        let got = want.resolved();
        if got != want {
            eprintln!(
                "warning: --dtype bf16 needs AMX or AVX512-BF16 (this CPU or OS has neither); \
                 running in f32"
            );
        }
        got
    }
}

fn parse_device(s: &str) -> Result<DeviceChoice, String> {
    s.parse()
}

impl DeviceArgs {
    /// Applies `--threads` (once, before any parallel work) and returns the device.
    pub fn device(&self) -> anyhow::Result<candle::Device> {
        if let Some(mut n) = self.threads {
            anyhow::ensure!(n > 0, "--threads must be at least 1");
            // More threads than cores only makes the kernels' threads wait for each other
            // (--threads 1000 made no progress); thousands would exhaust the process.
            let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
            if n > cores {
                eprintln!("warning: --threads {n} is more than this machine's {cores} cores; using {cores}");
                n = cores;
            }
            // candle's CPU kernels size their pools from RAYON_NUM_THREADS; set it before
            // they start, and size rayon's global pool the same.
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
            let _ = rayon::ThreadPoolBuilder::new().num_threads(n).build_global();
        } else if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            // Without the variable candle counts the physical cores by reading /proc/cpuinfo
            // on every parallel op (8% of a small training step); count once.
            let n = std::thread::available_parallelism().map_or(1, |n| n.get());
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
        Ok(depthkit::device::device(self.device)?)
    }
}

/// A progress bar on stderr, hidden with `quiet` or when stderr is not a terminal.
pub fn progress_bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    let style = ProgressStyle::with_template(&format!(
        "{what} {{bar:30}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}] {{msg}}"
    ))
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar
}

/// A flag set by the first Ctrl-C or SIGTERM (`doing` says what happens next); a second one
/// exits at once with status 130. Installed once per process.
pub fn interrupt_flag(doing: &str) -> Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    let doing = doing.to_string();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        let installed = ctrlc::set_handler(move || {
            if f.swap(true, Ordering::SeqCst) {
                eprintln!("\ninterrupted again: exiting now");
                std::process::exit(130);
            }
            eprintln!("\ninterrupt: {doing} (Ctrl-C again to quit now)");
        });
        if let Err(e) = installed {
            eprintln!("warning: cannot install the Ctrl-C handler: {e}");
        }
        flag
    })
    .clone()
}

/// Refuses work that needs about `need` bytes when the machine has less memory available
/// (`MemAvailable` in `/proc/meminfo`; where that is unknown, nothing is refused).
pub fn check_memory(what: &str, need: u64) -> anyhow::Result<()> {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|m| {
        let line = m.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib.saturating_mul(1024))
    });
    if let Some(available) = available {
        let gib = |b: u64| b as f64 / f64::from(1u32 << 30);
        anyhow::ensure!(
            need <= available,
            "{what} needs about {:.1} GiB of memory; this machine has {:.1} GiB available",
            gib(need),
            gib(available)
        );
    }
    Ok(())
}

/// Checks an output folder (`flag` names it in messages) before any work: a folder we can
/// write into, or a path where one can be created. Nothing is created, so that a run refused
/// early leaves nothing behind. Returns its canonical path.
pub fn check_out_dir(out: &Path, flag: &str) -> anyhow::Result<PathBuf> {
    match std::fs::metadata(out) {
        Ok(m) if !m.is_dir() => anyhow::bail!("{flag} {} is a file, not a folder", shown(out)),
        Ok(_) => {
            fsutil::check_writable(out)
                .with_context(|| format!("cannot write into {flag} {}", shown(out)))?;
            Ok(std::fs::canonicalize(out)?)
        }
        Err(_) => {
            let mut missing = Vec::new();
            let mut at = out;
            loop {
                missing.push(at.file_name().map(PathBuf::from).unwrap_or_default());
                at = match at.parent() {
                    Some(p) if !p.as_os_str().is_empty() => p,
                    _ => Path::new("."),
                };
                match std::fs::metadata(at) {
                    Ok(m) if m.is_dir() => break,
                    Ok(_) => {
                        anyhow::bail!(
                            "cannot create {flag} {}: {} is a file",
                            shown(out),
                            shown(at)
                        )
                    }
                    Err(_) if at == Path::new(".") || at == Path::new("/") => {
                        anyhow::bail!("cannot create {flag} {}", shown(out))
                    }
                    Err(_) => {}
                }
            }
            fsutil::check_writable(at)
                .with_context(|| format!("cannot create {flag} {}", shown(out)))?;
            Ok(missing.iter().rev().fold(std::fs::canonicalize(at)?, |p, c| p.join(c)))
        }
    }
}

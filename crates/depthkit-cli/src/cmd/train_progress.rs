//! What `depthkit train` and `depthkit demo` both show of a training: progress bars with the
//! per-epoch lines (a [`Progress`] of the library's trainer), the Ctrl-C / SIGTERM stop flag,
//! and the lines that say how a run ended.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use depthkit::run_dir::{BEST_DIR, LAST_DIR};
use depthkit::train::{
    self, EpochRecord, Progress, StepInfo, StopReason, TrainConfig, TrainOptions, TrainSummary,
};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Progress bars: one for the epochs, one for the steps of the current epoch.
pub struct Bars {
    epochs: ProgressBar,
    steps: ProgressBar,
    _multi: MultiProgress,
}

impl Bars {
    /// Bars on stderr, hidden with `quiet` or when stderr is not a terminal.
    pub fn new(quiet: bool) -> Self {
        let multi = MultiProgress::new();
        if quiet {
            multi.set_draw_target(ProgressDrawTarget::hidden());
        }
        let style = |t: &str| {
            ProgressStyle::with_template(t).unwrap_or_else(|_| ProgressStyle::default_bar())
        };
        let epochs = multi.add(ProgressBar::new(0));
        epochs
            .set_style(style("epoch {pos}/{len} {bar:30} [{elapsed_precise}<{eta_precise}] {msg}"));
        let steps = multi.add(ProgressBar::new(0));
        steps.set_style(style(
            "  step {pos}/{len} {bar:30} [{elapsed_precise}<{eta_precise}] {msg}",
        ));
        epochs.enable_steady_tick(Duration::from_millis(500));
        Bars { epochs, steps, _multi: multi }
    }

    /// Prints a line above the bars.
    pub fn println(&self, line: &str) {
        self.epochs.suspend(|| eprintln!("{line}"));
    }

    /// Removes the bars.
    pub fn finish(&self) {
        self.steps.finish_and_clear();
        self.epochs.finish_and_clear();
    }
}

impl Progress for Bars {
    fn start(&mut self, first_epoch: u64, epochs: u64, _steps: usize) {
        self.epochs.set_length(epochs);
        self.epochs.set_position(first_epoch);
        self.epochs.reset_eta();
    }

    fn epoch_start(&mut self, epoch: u64, _epochs: u64, steps: usize) {
        self.epochs.set_position(epoch);
        self.steps.reset();
        self.steps.set_length(steps as u64);
        self.steps.set_message("");
    }

    fn step(&mut self, i: &StepInfo) {
        self.steps.set_position(i.step as u64);
        self.steps.set_message(format!(
            "loss {:.4} (mean {:.4}) · {:.1} img/s",
            i.loss, i.mean_loss, i.images_per_s
        ));
    }

    fn validation_start(&mut self, batches: usize) {
        self.steps.set_message(format!("validating ({batches} batches)"));
    }

    fn epoch_end(&mut self, r: &EpochRecord, best: bool) {
        self.epochs.set_position(r.epoch);
        self.epochs.set_message(format!("val loss {:.4}", r.val_loss));
        self.println(&format!(
            "epoch {:>3}: train loss {:.4}  val loss {:.4}  val MAE(log) {:.4}  AbsRel {:.4}  \
             δ1 {:.3}  ({:.1} s, {:.1} img/s){}",
            r.epoch,
            r.train_loss,
            r.val_loss,
            r.val_mae_log,
            r.val_abs_rel,
            r.val_delta1,
            r.seconds,
            r.images_per_s,
            if best { "  * best" } else { "" }
        ));
    }

    fn message(&mut self, text: &str) {
        self.println(text);
    }
}

/// The process-wide stop flag, set by the first Ctrl-C or SIGTERM (a second one exits at once).
pub fn stop_flag() -> Arc<AtomicBool> {
    crate::cmd::common::interrupt_flag("finishing the current step, then saving a checkpoint")
}

/// Trains `cfg` into `out` with the library's trainer, drawing progress bars (hidden with
/// `quiet`).
pub fn train_with_progress(
    cfg: &TrainConfig,
    out: &Path,
    opts: &TrainOptions,
    quiet: bool,
) -> anyhow::Result<TrainSummary> {
    let mut bars = Bars::new(quiet);
    let result = train::train(cfg, out, opts, &mut bars);
    bars.finish();
    result.with_context(|| format!("training into {}", out.display()))
}

/// Prints how the run ended.
pub fn report(s: &TrainSummary) {
    match s.stop {
        StopReason::Finished => eprintln!(
            "done: {} epoch(s), {} steps ({} train / {} val samples); run in {}",
            s.epochs_done,
            s.steps,
            s.train_samples,
            s.val_samples,
            s.run_dir.display()
        ),
        StopReason::Interrupted => eprintln!(
            "interrupted after {} step(s) ({} complete epoch(s)); checkpoint saved in {}; \
             continue with: depthkit train --out {} --resume",
            s.steps,
            s.epochs_done,
            s.run_dir.join(LAST_DIR).display(),
            s.run_dir.display()
        ),
    }
    if let Some(b) = s.best {
        eprintln!(
            "best epoch {}: val loss {:.4}, AbsRel {:.4}, δ1 {:.3} (checkpoint {})",
            b.epoch,
            b.val_loss,
            b.val_abs_rel,
            b.val_delta1,
            s.run_dir.join(BEST_DIR).display()
        );
    }
}

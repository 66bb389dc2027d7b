//! A tiny opt-in profiler: wall time and FLOPs per named section.
//!
//! Off unless `DEPTHKIT_PROFILE=1` is set in the environment (read once); then every
//! [`scope`] adds its elapsed time and its FLOP count to a process-wide table, which
//! [`snapshot`] returns and [`reset`] clears (`depthkit bench` prints it). When off, a scope
//! costs one relaxed atomic load. Sections may nest; a parent's time includes its children's.
//! CPU ops in candle are synchronous, so wall time per section is the op's time.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// 0 = not read yet, 1 = off, 2 = on.
static STATE: AtomicU8 = AtomicU8::new(0);
static TABLE: Mutex<BTreeMap<&'static str, Entry>> = Mutex::new(BTreeMap::new());

/// Accumulated totals of one section.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Entry {
    /// Number of times the section ran.
    pub calls: u64,
    /// Total wall time, seconds.
    pub seconds: f64,
    /// Total floating-point operations (a multiply-add counts 2).
    pub flops: f64,
}

/// Whether profiling is on (`DEPTHKIT_PROFILE` set to anything but `0` or empty).
pub fn enabled() -> bool {
    match STATE.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let on = depthkit_kernels::switches::switches().profile;
            STATE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
    }
}

/// Switches profiling on or off regardless of the environment.
pub fn set_enabled(on: bool) {
    STATE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
}

/// Times a section until the returned guard is dropped, crediting it with `flops`.
pub fn scope(name: &'static str, flops: f64) -> Scope {
    Scope { inner: enabled().then(|| (name, flops, Instant::now())) }
}

/// The guard of [`scope`].
#[must_use = "a profile scope measures until it is dropped"]
pub struct Scope {
    inner: Option<(&'static str, f64, Instant)>,
}

impl Drop for Scope {
    fn drop(&mut self) {
        if let Some((name, flops, t0)) = self.inner.take() {
            let dt = t0.elapsed().as_secs_f64();
            if let Ok(mut table) = TABLE.lock() {
                let e = table.entry(name).or_default();
                e.calls += 1;
                e.seconds += dt;
                e.flops += flops;
            }
        }
    }
}

/// The table so far, by section name.
pub fn snapshot() -> Vec<(&'static str, Entry)> {
    TABLE.lock().map(|t| t.iter().map(|(k, v)| (*k, *v)).collect()).unwrap_or_default()
}

/// Clears the table (e.g. after warm-up runs).
pub fn reset() {
    if let Ok(mut t) = TABLE.lock() {
        t.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_accumulate_when_enabled() {
        set_enabled(true);
        for _ in 0..3 {
            let _s = scope("test.profile.section", 10.0);
        }
        let snap = snapshot();
        let e = snap.iter().find(|(n, _)| *n == "test.profile.section").map(|(_, e)| *e);
        let e = e.unwrap_or_default();
        assert!(e.calls >= 3 && e.flops >= 30.0, "{e:?}");
    }
}

//! Process-wide settings a program makes once, before any thread starts: what the `depthkit`
//! binary does first in `main`, and what another program embedding the library may do too.

/// How long candle's CPU worker threads spin after an op before they sleep, unless the user
/// set `CANDLE_BARRIER_POOL_SPIN_LIMIT`. candle's default (about half a millisecond) keeps its
/// worker busy-waiting while depthkit's kernels run on rayon's threads, one thread too many on
/// the cores (measurements: docs/performance.md).
const CANDLE_SPIN_LIMIT: &str = "200";

/// Tunes the process for depthkit's kernels; call it first in `main`, before any thread exists
/// (candle reads its variable when its pool starts, and setting variables races with threads
/// that read them).
///
/// - candle's worker spin is shortened unless `CANDLE_BARRIER_POOL_SPIN_LIMIT` is set;
/// - freed tensor memory stays in the process for the next tensors (fewer page faults), unless
///   the user tunes glibc's malloc (`MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`,
///   `GLIBC_TUNABLES`).
pub fn tune_for_kernels() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", CANDLE_SPIN_LIMIT);
    }
    let tuned = ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES"];
    if tuned.iter().all(|v| std::env::var_os(v).is_none()) {
        depthkit_kernels::alloc::retain_freed_memory();
    }
}

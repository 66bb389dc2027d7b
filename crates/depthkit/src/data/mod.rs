//! DIODE data: the index, the training targets, the parallel loader and a synthetic generator.
//!
//! # Layout
//! - [`diode`]: walk a DIODE tree, pair `<stem>.png`, `<stem>_depth.npy` and
//!   `<stem>_depth_mask.npy` **by stem**, report orphans, order and split reproducibly; load a
//!   validated raw sample at full resolution ([`RawSample`]).
//! - [`target`]: the tutorial's `load_and_preprocess_data`, fixed: resized image in `[0, 1]`,
//!   log-depth target and a mask that travels with it ([`Example`]).
//! - [`crop`]: Depth Anything fine-tuning's preprocessing: metric depth, the official
//!   aspect-keeping resize (OpenCV cubic) and a square crop.
//! - `loader`: worker threads, a bounded prefetch window, per-epoch reshuffle, seeded flips and
//!   colour augmentation, a bad-sample policy; yields [`Batch`]es of candle tensors.
//! - [`augment`]: the colour augmentation (Monodepth2's colour jitter and an RGB channel
//!   permutation), drawn per sample from the loader's seed.
//! - `figure`: the tutorial's three-panel figure of a sample (`depthkit show`).
//! - [`synth`]: a ray-cast renderer that writes DIODE-format data (`depthkit synth`), and
//!   video sequences with camera poses (`depthkit synth --sequence`).
//! - [`sequence`]: a video sequence's `sequence.json` (intrinsics, one camera-to-world pose
//!   per frame) over DIODE-format frames; opened, checked, found below a folder.
//! - [`bench`](mod@bench): samples per second of the preprocessing path (for `depthkit bench`).
//!
//! # The training definition, in one place
//! For a sample with image `I` (RGB8, `h × w`), depth `d` (float32 metres, `[h, w, 1]`) and mask
//! `M` (float32, `[h, w]`, valid where `M > 0`), resized to the training size `H × W`
//! (default 256 × 256):
//! - **image**: `resize_linear(float(I)) / 255`, channel-first `[3, H, W]`. `resize_linear` is
//!   OpenCV's `INTER_LINEAR` (half-pixel centres, source coordinates clamped at the border),
//!   evaluated in float32. The tutorial resizes the 8-bit image and divides afterwards, so it
//!   differs from this by cv2's 8-bit rounding (at most about 1/255).
//! - **max depth**: `m = min(300, P99(d))`, where `P99` is numpy's default (linear) percentile
//!   over *all* pixels, valid or not, as in the tutorial.
//! - **full-resolution target**, on valid pixels only:
//!   `t = clip(ln(clip(d, 0.1, m)), 0.1, ln m)`, with numpy's `clip(x, lo, hi) = min(max(x, lo), hi)`.
//! - **resize of the target, mask-aware**: with `v = [M > 0]` as 0/1 floats,
//!   `num = resize_linear(t · v)` and `den = resize_linear(v)`. The resized mask is
//!   `den ≥ 0.5` (the bilinearly resized mask, thresholded), and the resized target is `num / den`
//!   where the resized mask is set and `0` elsewhere. The weights are renormalised over valid
//!   source pixels, so an invalid pixel never contributes to a valid target; the tutorial instead
//!   resizes an array whose invalid pixels hold uninitialised values and drops the mask.
//! - **mask**: `[1, H, W]` of 0/1 floats, carried with every sample so that losses and metrics
//!   can use it.
//!
//! `scripts/reference/export_diode_fixtures.py` implements exactly this with numpy and cv2, and
//! `tests/data.rs` checks the Rust implementation against its output.

pub mod augment;
pub mod bench;
pub mod crop;
pub mod diode;
pub(crate) mod figure;
pub(crate) mod loader;
pub mod sequence;
pub mod synth;
pub mod target;

pub use augment::{ColorAugment, ColorParams};
pub use diode::{load_raw, split, DiodeIndex, Domain, RawSample, Sample, ScanOptions, Warning};
pub use figure::sample_figure;
pub use loader::{BadSamplePolicy, Batch, Epoch, Loader, LoaderConfig, SkippedSample, TargetKind};
pub use synth::{generate, generate_stereo, StereoRig, SynthConfig, SynthReport};
pub use target::{load_sample, preprocess, Example, PreprocessConfig};

/// Default seed for every shuffle in this module (the tutorial's `random_state=42`).
pub const DEFAULT_SEED: u64 = 42;

/// Small deterministic random helpers shared by the index, the loader and the generator.
///
/// Everything here is built on `ChaCha8Rng::next_u64`, whose output is specified bit for bit, so
/// that a seed gives the same order and the same renders on every machine and with any number of
/// threads (no `usize`-width or thread-count dependence).
pub(crate) mod rng {
    use rand::{RngCore, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A ChaCha8 generator seeded from a `u64`.
    pub fn seeded(seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(seed)
    }

    /// Mixes several words into one seed (SplitMix64 finaliser over a running state).
    pub fn mix(words: &[u64]) -> u64 {
        let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
        for &w in words {
            h = splitmix(h ^ w);
        }
        h
    }

    /// SplitMix64's finaliser.
    pub fn splitmix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform integer in `0..n` (`n > 0`), without modulo bias.
    pub fn below(rng: &mut ChaCha8Rng, n: u64) -> u64 {
        if n <= 1 {
            return 0;
        }
        let zone = u64::MAX - (u64::MAX % n);
        loop {
            let x = rng.next_u64();
            if x < zone {
                return x % n;
            }
        }
    }

    /// A uniform float in `[0, 1)` with 24 random bits.
    pub fn unit(rng: &mut ChaCha8Rng) -> f32 {
        (rng.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// A uniform float in `[lo, hi)`.
    pub fn range(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * unit(rng)
    }

    /// Fisher–Yates shuffle driven by [`below`].
    pub fn shuffle<T>(rng: &mut ChaCha8Rng, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = below(rng, i as u64 + 1) as usize;
            items.swap(i, j);
        }
    }
}

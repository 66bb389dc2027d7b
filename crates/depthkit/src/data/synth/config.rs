//! What `depthkit synth` generates ([`SynthConfig`]) and its checks.

use std::path::PathBuf;

use crate::data::diode::Domain;
use crate::{Error, Result};

/// What `depthkit synth` generates.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Output folder (must not exist, or be empty).
    pub out: PathBuf,
    /// Split folder name (default `val`).
    pub split: String,
    /// Domains to generate (default both).
    pub domains: Vec<Domain>,
    /// Scenes per domain (default 2).
    pub scenes: usize,
    /// Scans (camera positions) per scene (default 2).
    pub scans_per_scene: usize,
    /// Images (view directions) per scan (default 4).
    pub images_per_scan: usize,
    /// Image width (default 1024).
    pub width: usize,
    /// Image height (default 768).
    pub height: usize,
    /// Seed (default 42).
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            out: PathBuf::from("synth-diode"),
            split: "val".into(),
            domains: Domain::ALL.to_vec(),
            scenes: 2,
            scans_per_scene: 2,
            images_per_scan: 4,
            width: 1024,
            height: 768,
            seed: crate::data::DEFAULT_SEED,
        }
    }
}

impl SynthConfig {
    /// Number of samples this configuration writes.
    pub fn sample_count(&self) -> usize {
        self.domains.len() * self.scenes * self.scans_per_scene * self.images_per_scan
    }

    /// Checks the configuration (sizes, counts, split name).
    pub fn validate(&self) -> Result<()> {
        if self.width < 8 || self.height < 8 || self.width > 8192 || self.height > 8192 {
            return Err(Error::bad_input(format!(
                "image size must be between 8 and 8192 pixels per side, got {}x{}",
                self.width, self.height
            )));
        }
        if self.scenes == 0 || self.scans_per_scene == 0 || self.images_per_scan == 0 {
            return Err(Error::bad_input(
                "scenes, scans per scene and images per scan must be >= 1",
            ));
        }
        if self.scenes > 99_999
            || self.scans_per_scene * self.scenes * 2 > 99_999
            || self.images_per_scan > 999
        {
            return Err(Error::bad_input(
                "too many scenes, scans or images for DIODE's 5-digit scene/scan and 3-digit view numbers",
            ));
        }
        if self.domains.is_empty() {
            return Err(Error::bad_input("at least one domain is needed (indoors, outdoor)"));
        }
        let mut seen = self.domains.clone();
        seen.sort();
        seen.dedup();
        if seen.len() != self.domains.len() {
            return Err(Error::bad_input("a domain is listed twice"));
        }
        let ok = !self.split.is_empty()
            && self.split.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !ok {
            return Err(Error::bad_input(format!(
                "split name {:?} must be a plain folder name such as val or train",
                self.split
            )));
        }
        Ok(())
    }
}

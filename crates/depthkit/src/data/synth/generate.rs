//! The whole tree: one job per view, its seeds and its place in DIODE's layout, rendered and
//! written in parallel.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::config::SynthConfig;
use super::render::{render_view, Render};
use super::write::write_render;
use crate::data::diode::Domain;
use crate::data::rng;
use crate::{Error, Result};

const SCENE_STREAM: u64 = 0x0053_4345_4E45; // "SCENE"
const SCAN_STREAM: u64 = 0x5343_414E; // "SCAN"
const VIEW_STREAM: u64 = 0x5649_4557; // "VIEW"

/// What [`generate`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthReport {
    /// The output folder.
    pub out: PathBuf,
    /// Samples written (each is three files).
    pub samples: usize,
    /// Valid-pixel share over all samples.
    pub valid_fraction: f64,
}

/// One view to render and where it goes.
#[derive(Debug, Clone)]
struct Job {
    domain: Domain,
    scene: u64,
    scan: u64,
    view: u64,
    dir: PathBuf,
    stem: String,
}

/// Generates a synthetic DIODE tree (see the module docs). Rendering and writing run in
/// parallel on rayon's pool; the files do not depend on its size.
pub fn generate(cfg: &SynthConfig) -> Result<SynthReport> {
    cfg.validate()?;
    check_empty_output(&cfg.out)?;
    let mut jobs = Vec::with_capacity(cfg.sample_count());
    for &domain in &cfg.domains {
        // DIODE numbers scenes and scans across domains; so do we.
        let domain_slot = Domain::ALL.iter().position(|&d| d == domain).unwrap_or(0);
        for s in 0..cfg.scenes {
            let scene_id = domain_slot * cfg.scenes + s;
            for m in 0..cfg.scans_per_scene {
                let scan_id = scene_id * cfg.scans_per_scene + m;
                let dir = cfg
                    .out
                    .join(&cfg.split)
                    .join(domain.as_str())
                    .join(format!("scene_{scene_id:05}"))
                    .join(format!("scan_{scan_id:05}"));
                for k in 0..cfg.images_per_scan {
                    jobs.push(Job {
                        domain,
                        scene: s as u64,
                        scan: m as u64,
                        view: k as u64,
                        dir: dir.clone(),
                        stem: format!("{scene_id:05}_{scan_id:05}_{}_{k:03}_000", domain.as_str()),
                    });
                }
            }
        }
    }
    let views = cfg.images_per_scan as u64;
    let results: Vec<Result<usize>> = jobs
        .par_iter()
        .map(|job| {
            let r = render_job(cfg.seed, job, views, cfg.width, cfg.height);
            write_render(&job.dir, &job.stem, &r)?;
            Ok(r.mask.iter().filter(|&&m| m > 0.0).count())
        })
        .collect();
    let mut valid = 0usize;
    for r in results {
        valid += r?;
    }
    let total = (jobs.len() * cfg.width * cfg.height).max(1);
    Ok(SynthReport {
        out: cfg.out.clone(),
        samples: jobs.len(),
        valid_fraction: valid as f64 / total as f64,
    })
}

pub(super) fn check_empty_output(out: &Path) -> Result<()> {
    match std::fs::metadata(out) {
        Ok(m) if !m.is_dir() => Err(Error::dataset(out, "output path exists and is not a folder")),
        Ok(_) => {
            let mut rd = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
            if rd.next().is_some() {
                Err(Error::dataset(
                    out,
                    "output folder exists and is not empty; choose a new folder (synth never \
                     overwrites data)",
                ))
            } else {
                Ok(())
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(Error::io(out, e)),
    }
}

fn render_job(seed: u64, job: &Job, views: u64, width: usize, height: usize) -> Render {
    // The domain itself (not its position in the list) keys the streams, so that generating
    // one domain alone gives the same scenes as generating both.
    let (d, s) = (job.domain as u64, job.scene);
    let scene_seed = rng::mix(&[seed, d, s, SCENE_STREAM]);
    let scan_seed = rng::mix(&[seed, d, s, job.scan, SCAN_STREAM]);
    let view_seed = rng::mix(&[seed, d, s, job.scan, job.view, VIEW_STREAM]);
    render_view(job.domain, scene_seed, scan_seed, view_seed, job.view, views, width, height)
}

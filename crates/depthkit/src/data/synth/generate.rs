//! The whole tree: one job per view, its seeds and its place in DIODE's layout, rendered and
//! written in parallel.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::config::SynthConfig;
use super::render::{render_view, Render};
use super::stereo::{self, StereoRig, RIGHT_DIR, STEREO_FILE};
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
    /// The scan folder, relative to the output folder.
    rel: PathBuf,
    stem: String,
}

/// Generates a synthetic DIODE tree (see the module docs). Rendering and writing run in
/// parallel on rayon's pool; the files do not depend on its size.
pub fn generate(cfg: &SynthConfig) -> Result<SynthReport> {
    generate_views(cfg, None)
}

/// [`generate`], and each view's right twin, the camera moved `baseline_m` metres to its right,
/// in the tree `<out>/right/<split>/...`, with the rig in `<out>/stereo.json` (written last).
/// The left views are the files [`generate`] writes. See `synth::stereo`.
///
/// # Errors
/// Those of [`generate`]; a baseline outside (0, [`MAX_BASELINE_M`](super::MAX_BASELINE_M)] or a split named
/// `right`; a view whose right camera would stand behind a surface (named).
pub fn generate_stereo(cfg: &SynthConfig, baseline_m: f32) -> Result<SynthReport> {
    generate_views(cfg, Some(baseline_m))
}

fn generate_views(cfg: &SynthConfig, baseline_m: Option<f32>) -> Result<SynthReport> {
    cfg.validate()?;
    if let Some(b) = baseline_m {
        stereo::check_baseline(b, &cfg.split)?;
    }
    check_empty_output(&cfg.out)?;
    let existed = cfg.out.exists();
    undo_on_error(&cfg.out, existed, write_views(cfg, baseline_m))
}

/// `result`, after removing everything written into `out` when it is an error: `out` was
/// checked empty (or absent, `existed` false) before the first file, so nothing in it is
/// anyone else's, and a failed run leaves no half-written dataset behind.
pub(super) fn undo_on_error<T>(out: &Path, existed: bool, result: Result<T>) -> Result<T> {
    if result.is_err() {
        if existed {
            if let Ok(entries) = std::fs::read_dir(out) {
                for e in entries.flatten() {
                    let p = e.path();
                    let _ = if p.is_dir() {
                        std::fs::remove_dir_all(&p)
                    } else {
                        std::fs::remove_file(&p)
                    };
                }
            }
        } else {
            let _ = std::fs::remove_dir_all(out);
        }
    }
    result
}

fn write_views(cfg: &SynthConfig, baseline_m: Option<f32>) -> Result<SynthReport> {
    let mut jobs = Vec::with_capacity(cfg.sample_count());
    for &domain in &cfg.domains {
        // DIODE numbers scenes and scans across domains; so do we.
        let domain_slot = Domain::ALL.iter().position(|&d| d == domain).unwrap_or(0);
        for s in 0..cfg.scenes {
            let scene_id = domain_slot * cfg.scenes + s;
            for m in 0..cfg.scans_per_scene {
                let scan_id = scene_id * cfg.scans_per_scene + m;
                let rel = PathBuf::from(&cfg.split)
                    .join(domain.as_str())
                    .join(format!("scene_{scene_id:05}"))
                    .join(format!("scan_{scan_id:05}"));
                for k in 0..cfg.images_per_scan {
                    jobs.push(Job {
                        domain,
                        scene: s as u64,
                        scan: m as u64,
                        view: k as u64,
                        rel: rel.clone(),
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
            let r = match baseline_m {
                None => render_job(cfg.seed, job, views, cfg.width, cfg.height),
                Some(b) => {
                    let (left, right) = render_stereo_job(cfg, job, views, b)?;
                    write_render(&cfg.out.join(RIGHT_DIR).join(&job.rel), &job.stem, &right)?;
                    left
                }
            };
            write_render(&cfg.out.join(&job.rel), &job.stem, &r)?;
            Ok(r.mask.iter().filter(|&&m| m > 0.0).count())
        })
        .collect();
    let mut valid = 0usize;
    for r in results {
        valid += r?;
    }
    if let Some(b) = baseline_m {
        let rig = StereoRig::new(b, cfg.width, cfg.height, &cfg.split);
        let path = cfg.out.join(STEREO_FILE);
        let json = serde_json::to_string_pretty(&rig)
            .map_err(|e| Error::dataset(&path, format!("cannot write the rig: {e}")))?;
        crate::fsutil::write_bytes_atomic(&path, format!("{json}\n").as_bytes())?;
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

/// The scene, scan and view seeds of a job.
fn job_seeds(seed: u64, job: &Job) -> (u64, u64, u64) {
    // The domain itself (not its position in the list) keys the streams, so that generating
    // one domain alone gives the same scenes as generating both.
    let (d, s) = (job.domain as u64, job.scene);
    let scene_seed = rng::mix(&[seed, d, s, SCENE_STREAM]);
    let scan_seed = rng::mix(&[seed, d, s, job.scan, SCAN_STREAM]);
    let view_seed = rng::mix(&[seed, d, s, job.scan, job.view, VIEW_STREAM]);
    (scene_seed, scan_seed, view_seed)
}

fn render_job(seed: u64, job: &Job, views: u64, width: usize, height: usize) -> Render {
    let (scene, scan, view) = job_seeds(seed, job);
    render_view(job.domain, scene, scan, view, job.view, views, width, height)
}

fn render_stereo_job(
    cfg: &SynthConfig,
    job: &Job,
    views: u64,
    baseline_m: f32,
) -> Result<(Render, Render)> {
    let (scene, scan, view) = job_seeds(cfg.seed, job);
    let (w, h) = (cfg.width, cfg.height);
    stereo::render_stereo_view(job.domain, scene, scan, view, job.view, views, w, h, baseline_m)
        .ok_or_else(|| {
            Error::bad_input(format!(
                "view {}: a surface lies within {baseline_m} m to the right of the camera, so \
                 the right camera would stand behind it; use a smaller --stereo baseline",
                job.stem
            ))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A failed run leaves the output as it found it: an empty folder empty, an absent one
    /// absent; a successful one keeps its files.
    #[test]
    fn a_failed_run_removes_what_it_wrote() {
        let tmp = tempfile::tempdir().unwrap();
        let write = |out: &Path| {
            std::fs::create_dir_all(out.join("train/indoors")).unwrap();
            std::fs::write(out.join("train/indoors/a.png"), b"x").unwrap();
            std::fs::write(out.join("stereo.json"), b"{}").unwrap();
        };
        let failed = || -> Result<()> { Err(Error::dataset("view 3", "a surface in the way")) };
        let empty = tmp.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        write(&empty);
        assert!(undo_on_error(&empty, true, failed()).is_err());
        assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 0);
        let absent = tmp.path().join("absent");
        write(&absent);
        assert!(undo_on_error(&absent, false, failed()).is_err());
        assert!(!absent.exists());
        write(&absent);
        assert!(undo_on_error(&absent, false, Ok(())).is_ok());
        assert!(absent.join("stereo.json").is_file());
    }
}

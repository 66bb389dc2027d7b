//! Video sequences (`depthkit synth --sequence`): a smooth camera path through a scene,
//! rendered frame by frame with exact depth, and the `sequence.json` that gives the
//! intrinsics and every frame's camera-to-world pose ([`crate::data::sequence`]).
//!
//! # Layout written
//! `<out>/<split>/<domain>/scene_SSSSS/seq_QQQQQ/` holds `sequence.json` and, per frame `F`,
//! `SSSSS_QQQQQ_<domain>_FFFF{.png,_depth.npy,_depth_mask.npy}` in DIODE's formats, so the
//! DIODE index reads the frames too. `sequence.json` is written last: a sequence without it
//! is incomplete.
//!
//! # The path
//! From a free spot in the scene the camera moves at constant speed along a straight line
//! (1.5–4 cm per frame indoors, 5–25 cm outdoors: walking or driving at about 30 frames per
//! second, any heading within ±70° of the view), pans (up to 0.012 rad per frame) and tilts
//! slowly, with a small sinusoidal wobble, every position clear of furniture and inside the
//! room (or near the road). Exposure is fixed per sequence;
//! sensor dropouts are left out (the mask still removes sky, out-of-range and grazing pixels).

use std::f32::consts::PI;
use std::path::PathBuf;

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::camera::{Camera, Intrinsics};
use super::indoor::indoor_scene;
use super::math::{v3, V3};
use super::outdoor::outdoor_scene;
use super::render::trace_image;
use super::scene::Scene;
use super::write::write_render;
use crate::data::diode::{Domain, DEPTH_SUFFIX, IMAGE_SUFFIX, MASK_SUFFIX};
use crate::data::rng::{self, range};
use crate::data::sequence::{FrameEntry, SequenceFile, SEQUENCE_FILE, SEQUENCE_FORMAT};
use crate::{Error, Result};

const SCENE_STREAM: u64 = 0x0053_4345_4E45; // "SCENE", as DIODE views: the same rooms
const PATH_STREAM: u64 = 0x5041_5448; // "PATH"

/// What `depthkit synth --sequence` generates.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceConfig {
    /// Output folder (must not exist, or be empty).
    pub out: PathBuf,
    /// Split folder name.
    pub split: String,
    /// Domains to generate.
    pub domains: Vec<Domain>,
    /// Scenes per domain.
    pub scenes: usize,
    /// Sequences (camera paths) per scene.
    pub sequences_per_scene: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Frame width.
    pub width: usize,
    /// Frame height.
    pub height: usize,
    /// Seed.
    pub seed: u64,
}

impl SequenceConfig {
    /// Checks the configuration: the DIODE options as [`SynthConfig`](super::SynthConfig)
    /// checks them, and 2 to 9999 frames.
    pub fn validate(&self) -> Result<()> {
        let diode = super::SynthConfig {
            out: self.out.clone(),
            split: self.split.clone(),
            domains: self.domains.clone(),
            scenes: self.scenes,
            scans_per_scene: self.sequences_per_scene,
            images_per_scan: 1,
            width: self.width,
            height: self.height,
            seed: self.seed,
        };
        diode.validate()?;
        if !(2..=9999).contains(&self.frames) {
            return Err(Error::bad_input(format!(
                "a sequence needs 2 to 9999 frames, got {}",
                self.frames
            )));
        }
        Ok(())
    }
}

/// What [`generate_sequences`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceReport {
    /// The output folder.
    pub out: PathBuf,
    /// Sequences written.
    pub sequences: usize,
    /// Frames written (each is three files).
    pub frames: usize,
    /// Valid-pixel share over all frames.
    pub valid_fraction: f64,
}

/// One sequence to render: its scene, path and place.
struct Job {
    domain: Domain,
    scene: Scene,
    cameras: Vec<Camera>,
    exposure: f32,
    dir: PathBuf,
    stem: String,
    noise_seed: u64,
}

/// Renders the sequences (see the module docs) in parallel over all frames; the files do not
/// depend on the number of threads.
pub fn generate_sequences(cfg: &SequenceConfig) -> Result<SequenceReport> {
    cfg.validate()?;
    super::generate::check_empty_output(&cfg.out)?;
    let existed = cfg.out.exists();
    super::generate::undo_on_error(&cfg.out, existed, write_sequences(cfg))
}

fn write_sequences(cfg: &SequenceConfig) -> Result<SequenceReport> {
    let k = Intrinsics::diode(cfg.width, cfg.height);
    let mut jobs = Vec::new();
    for &domain in &cfg.domains {
        let slot = Domain::ALL.iter().position(|&d| d == domain).unwrap_or(0);
        for s in 0..cfg.scenes {
            let scene_id = slot * cfg.scenes + s;
            for q in 0..cfg.sequences_per_scene {
                let seq_id = scene_id * cfg.sequences_per_scene + q;
                let (d, s64, q64) = (domain as u64, s as u64, q as u64);
                let scene_seed = rng::mix(&[cfg.seed, d, s64, SCENE_STREAM]);
                let path_seed = rng::mix(&[cfg.seed, d, s64, q64, PATH_STREAM]);
                let mut srng = rng::seeded(scene_seed);
                let scene = match domain {
                    Domain::Indoors => indoor_scene(&mut srng),
                    Domain::Outdoor => outdoor_scene(&mut srng),
                };
                let mut prng = rng::seeded(path_seed);
                let cameras = camera_path(&scene, domain, &mut prng, cfg.frames, k);
                let exposure = range(&mut prng, 0.85, 1.2);
                jobs.push(Job {
                    domain,
                    scene,
                    cameras,
                    exposure,
                    dir: cfg
                        .out
                        .join(&cfg.split)
                        .join(domain.as_str())
                        .join(format!("scene_{scene_id:05}"))
                        .join(format!("seq_{seq_id:05}")),
                    stem: format!("{scene_id:05}_{seq_id:05}_{}", domain.as_str()),
                    noise_seed: path_seed,
                });
            }
        }
    }
    let frames: Vec<(usize, usize)> =
        (0..jobs.len()).flat_map(|j| (0..cfg.frames).map(move |f| (j, f))).collect();
    let valid: Vec<Result<usize>> = frames
        .par_iter()
        .map(|&(j, f)| {
            let job = &jobs[j];
            let seed = rng::mix(&[job.noise_seed, f as u64]);
            let r =
                trace_image(&job.scene, &job.cameras[f], cfg.width, cfg.height, job.exposure, seed);
            write_render(&job.dir, &frame_stem(&job.stem, f), &r)?;
            Ok(r.mask.iter().filter(|&&m| m > 0.0).count())
        })
        .collect();
    let mut n_valid = 0usize;
    for v in valid {
        n_valid += v?;
    }
    for job in &jobs {
        write_sequence_file(job, cfg)?;
    }
    let total = (frames.len() * cfg.width * cfg.height).max(1);
    Ok(SequenceReport {
        out: cfg.out.clone(),
        sequences: jobs.len(),
        frames: frames.len(),
        valid_fraction: n_valid as f64 / total as f64,
    })
}

fn frame_stem(stem: &str, frame: usize) -> String {
    format!("{stem}_{frame:04}")
}

fn write_sequence_file(job: &Job, cfg: &SequenceConfig) -> Result<()> {
    let frames = job
        .cameras
        .iter()
        .enumerate()
        .map(|(f, cam)| {
            let stem = frame_stem(&job.stem, f);
            FrameEntry {
                image: format!("{stem}{IMAGE_SUFFIX}"),
                depth: format!("{stem}{DEPTH_SUFFIX}"),
                mask: format!("{stem}{MASK_SUFFIX}"),
                stem,
                camera_to_world: cam.camera_to_world(),
            }
        })
        .collect();
    let k = job.cameras.first().map(Camera::opencv_k).unwrap_or([[0.0; 3]; 3]);
    let file = SequenceFile {
        format: SEQUENCE_FORMAT.into(),
        version: 1,
        software: "depthkit".into(),
        domain: job.domain.as_str().into(),
        width: cfg.width,
        height: cfg.height,
        k,
        pose: "camera_to_world".into(),
        camera_axes: "x right, y down, z forward (OpenCV)".into(),
        world_axes: "fixed per scene, metres: x and z horizontal, y pointing down".into(),
        depth: "z-depth in metres along the optical axis; 0 where the mask is 0".into(),
        frames,
    };
    let path = job.dir.join(SEQUENCE_FILE);
    let json = serde_json::to_string_pretty(&file)
        .map_err(|e| Error::dataset(&path, format!("cannot serialise: {e}")))?;
    crate::fsutil::write_bytes_atomic(&path, (json + "\n").as_bytes())
}

/// The cameras of one sequence along a smooth path (see the module docs).
fn camera_path(
    scene: &Scene,
    domain: Domain,
    rng: &mut ChaCha8Rng,
    frames: usize,
    k: Intrinsics,
) -> Vec<Camera> {
    let taus: Vec<f32> = (0..frames).map(|i| i as f32 / (frames - 1).max(1) as f32).collect();
    // Per-frame speeds of a hand-held or vehicle camera at about 30 frames per second.
    let (slow, fast) = match domain {
        Domain::Indoors => (0.015, 0.04),
        Domain::Outdoor => (0.05, 0.25),
    };
    let steps = (frames - 1).max(1) as f32;
    let inside = |p: V3| {
        let (lo, hi) = scene.roam;
        (lo.x..=hi.x).contains(&p.x) && (lo.y..=hi.y).contains(&p.y) && (lo.z..=hi.z).contains(&p.z)
    };
    let (mut start, mut yaw0) = scene.camera_position(rng);
    let mut step = v3(0.0, 0.0, 0.0);
    for attempt in 0..48 {
        let (p0, y0) = if attempt == 0 { (start, yaw0) } else { scene.camera_position(rng) };
        let heading = y0 + range(rng, -1.2, 1.2);
        let dist = range(rng, slow, fast) * steps * (1.0 - attempt as f32 / 64.0);
        let rise = range(rng, -0.004, 0.004) * steps;
        let delta = v3(heading.sin() * dist, rise, heading.cos() * dist);
        if taus.iter().all(|&t| {
            let p = p0 + delta * t;
            inside(p) && scene.is_free(p)
        }) {
            (start, yaw0, step) = (p0, y0, delta);
            break;
        }
    }
    let pan = range(rng, -0.012, 0.012) * steps;
    let (pitch0, roll0) = match domain {
        Domain::Indoors => (range(rng, -0.3, 0.08), range(rng, -0.03, 0.03)),
        Domain::Outdoor => (range(rng, -0.12, 0.08), range(rng, -0.02, 0.02)),
    };
    let tilt = range(rng, -0.002, 0.002) * steps;
    let (phase, cycles) = (range(rng, 0.0, 2.0 * PI), range(rng, 0.5, 1.5));
    taus.iter()
        .map(|&t| {
            let wobble = (2.0 * PI * cycles * t + phase).sin();
            let yaw = yaw0 + pan * (t - 0.5) + 0.03 * wobble;
            let pitch = pitch0 + tilt * t + 0.02 * (2.0 * PI * cycles * t + 2.0 * phase).cos();
            let roll = roll0 + 0.01 * wobble;
            Camera::new(start + step * t, yaw, pitch, roll, k)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_unproject_pixels_onto_the_rendered_surface() {
        // Pixel (u, v) at its rendered depth, through K and camera_to_world, lands where the
        // renderer's ray hit (in its y-up world, y negated back).
        let mut r = rng::seeded(7);
        let scene = indoor_scene(&mut r);
        let k = Intrinsics::diode(32, 24);
        let cams = camera_path(&scene, Domain::Indoors, &mut r, 3, k);
        let cam = &cams[2];
        let img = trace_image(&scene, cam, 32, 24, 1.0, 0);
        let kk = cam.opencv_k();
        let p = cam.camera_to_world();
        for (u, v) in [(3usize, 4usize), (20, 10), (31, 23)] {
            let z = f64::from(img.depth[v * 32 + u]);
            if z == 0.0 {
                continue;
            }
            let xc =
                [(u as f64 - kk[0][2]) / kk[0][0] * z, (v as f64 - kk[1][2]) / kk[1][1] * z, z];
            let w: Vec<f64> =
                (0..3).map(|i| (0..3).map(|j| p[i][j] * xc[j]).sum::<f64>() + p[i][3]).collect();
            let ray = cam.ray(u, v);
            let hit = cam.o + ray * img.depth[v * 32 + u];
            let want = [f64::from(hit.x), -f64::from(hit.y), f64::from(hit.z)];
            for (g, w) in w.iter().zip(want) {
                assert!((g - w).abs() < 1e-4, "pixel ({u}, {v}): {g} vs {w}");
            }
        }
    }

    #[test]
    fn paths_are_smooth_and_free() {
        for seed in 0..8 {
            for domain in Domain::ALL {
                let mut r = rng::seeded(seed);
                let scene = match domain {
                    Domain::Indoors => indoor_scene(&mut r),
                    Domain::Outdoor => outdoor_scene(&mut r),
                };
                let cams = camera_path(&scene, domain, &mut r, 10, Intrinsics::diode(16, 12));
                for w in cams.windows(2) {
                    assert!((w[1].o - w[0].o).len() < 1.0, "{domain:?} seed {seed}");
                    assert!(w[1].forward.dot(w[0].forward) > 0.99);
                }
                assert!(cams.iter().all(|c| scene.is_free(c.o)));
            }
        }
    }
}

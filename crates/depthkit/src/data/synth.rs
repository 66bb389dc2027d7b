//! A synthetic DIODE generator: ray-cast indoor rooms and outdoor scenes written in DIODE's
//! exact layout and formats, so that every loader and test treats them like DIODE.
//!
//! # Scenes
//! - **indoors**: a box room (textured floor, walls and ceiling) furnished with boxes, tables
//!   and spheres, lit by 1–3 point lights with inverse-square falloff and hard shadows.
//! - **outdoor**: a textured ground plane with a road, buildings with window facades at tens to
//!   hundreds of metres, trees, boxes and spheres, a sun with shadows, sky with clouds, and
//!   aerial haze that grows with distance.
//!
//! Textures are procedural and filtered by the pixel footprint (box-filtered stripes, checkers
//! and windows; noise octaves faded out below a pixel), so distant surfaces do not alias.
//!
//! # Camera and ground truth
//! A pinhole camera with DIODE's intrinsics (`fx 886.81, fy 927.06, cx 512, cy 384` at
//! 1024 × 768, scaled with the output size), random position, yaw, pitch and roll. Rays are
//! `forward + x·right − y·up` with `x = (u + ½ − cx)/fx`, `y = (v + ½ − cy)/fy`, so the ray
//! parameter of a hit *is* its z-depth (distance along the optical axis), which is written as
//! depth in metres. The mask is 0 (and the depth 0) for sky, for surfaces beyond the scanner's
//! range (50 m indoors, 300 m outdoors), at grazing angles, and in a few random sensor dropouts.
//!
//! # Determinism
//! Every scene, scan and view draws from its own ChaCha8 stream seeded by
//! `(seed, domain, scene, scan, view)`, and per-pixel noise is a hash of the pixel index, so the
//! output is identical for a given seed whatever the number of threads.
//!
//! # Layout written
//! `<out>/<split>/<domain>/scene_SSSSS/scan_MMMMM/SSSSS_MMMMM_<domain>_KKK_000{.png,_depth.npy,
//! _depth_mask.npy}`, with scene and scan numbers unique across domains, as in DIODE.

use std::f32::consts::PI;
use std::path::{Path, PathBuf};

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::{Error, Result};

use super::diode::{Domain, DEPTH_SUFFIX, IMAGE_SUFFIX, MASK_SUFFIX};
use super::rng::{self, range, unit};

/// DIODE's focal lengths and principal point at 1024 × 768.
pub const DIODE_INTRINSICS: Intrinsics =
    Intrinsics { fx: 886.81, fy: 927.06, cx: 512.0, cy: 384.0 };
/// Scanner range indoors, metres: farther surfaces are masked out.
pub const INDOOR_RANGE: f32 = 50.0;
/// Scanner range outdoors, metres.
pub const OUTDOOR_RANGE: f32 = 300.0;

const SCENE_STREAM: u64 = 0x0053_4345_4E45; // "SCENE"
const SCAN_STREAM: u64 = 0x5343_414E; // "SCAN"
const VIEW_STREAM: u64 = 0x5649_4557; // "VIEW"

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Horizontal focal length.
    pub fx: f32,
    /// Vertical focal length.
    pub fy: f32,
    /// Principal point, x.
    pub cx: f32,
    /// Principal point, y.
    pub cy: f32,
}

impl Intrinsics {
    /// DIODE's intrinsics scaled to a `width × height` image.
    pub fn diode(width: usize, height: usize) -> Intrinsics {
        let sx = width as f32 / 1024.0;
        let sy = height as f32 / 768.0;
        let d = DIODE_INTRINSICS;
        Intrinsics { fx: d.fx * sx, fy: d.fy * sy, cx: d.cx * sx, cy: d.cy * sy }
    }
}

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
            seed: super::DEFAULT_SEED,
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

/// One rendered view.
///
/// # Shapes
/// `rgb` is interleaved `[height, width, 3]`; `depth` and `mask` are `[height, width]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Render {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB8, interleaved.
    pub rgb: Vec<u8>,
    /// z-depth in metres; 0 where the mask is 0.
    pub depth: Vec<f32>,
    /// 1 where the depth is valid, else 0.
    pub mask: Vec<f32>,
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

fn check_empty_output(out: &Path) -> Result<()> {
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

/// Writes `<stem>.png`, `<stem>_depth.npy` ([h, w, 1]) and `<stem>_depth_mask.npy` ([h, w]).
pub fn write_render(dir: &Path, stem: &str, r: &Render) -> Result<()> {
    use image::ImageEncoder;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let png_path = dir.join(format!("{stem}{IMAGE_SUFFIX}"));
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&r.rgb, r.width as u32, r.height as u32, image::ExtendedColorType::Rgb8)
    .map_err(|e| Error::image(&png_path, format!("cannot encode PNG: {e}")))?;
    crate::fsutil::write_bytes_atomic(&png_path, &png)?;
    let depth_path = dir.join(format!("{stem}{DEPTH_SUFFIX}"));
    crate::npy::write_npy_f32(&depth_path, &[r.height, r.width, 1], &r.depth)?;
    let mask_path = dir.join(format!("{stem}{MASK_SUFFIX}"));
    crate::npy::write_npy_f32(&mask_path, &[r.height, r.width], &r.mask)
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

/// Renders one view: the scene comes from `scene_seed`, the camera position from `scan_seed`,
/// the view direction (view `view` of `views` around the scan position) and the sensor from
/// `view_seed`.
#[allow(clippy::too_many_arguments)]
pub fn render_view(
    domain: Domain,
    scene_seed: u64,
    scan_seed: u64,
    view_seed: u64,
    view: u64,
    views: u64,
    width: usize,
    height: usize,
) -> Render {
    let mut srng = rng::seeded(scene_seed);
    let scene = match domain {
        Domain::Indoors => indoor_scene(&mut srng),
        Domain::Outdoor => outdoor_scene(&mut srng),
    };
    let mut crng = rng::seeded(scan_seed);
    let (origin, base_yaw) = scene.camera_position(&mut crng);
    let mut vrng = rng::seeded(view_seed);
    let yaw = base_yaw + 2.0 * PI * view as f32 / views.max(1) as f32 + range(&mut vrng, -0.2, 0.2);
    let (pitch, roll) = match domain {
        Domain::Indoors => (range(&mut vrng, -0.35, 0.12), range(&mut vrng, -0.04, 0.04)),
        Domain::Outdoor => (range(&mut vrng, -0.14, 0.12), range(&mut vrng, -0.03, 0.03)),
    };
    let cam = Camera::new(origin, yaw, pitch, roll, Intrinsics::diode(width, height));
    let exposure = range(&mut vrng, 0.85, 1.2);
    let mut out = trace_image(&scene, &cam, width, height, exposure, view_seed);
    add_dropouts(&mut out, &mut vrng);
    out
}

// ---------------------------------------------------------------------------------------------
// Vector maths.

#[derive(Debug, Clone, Copy, PartialEq)]
struct V3 {
    x: f32,
    y: f32,
    z: f32,
}

const fn v3(x: f32, y: f32, z: f32) -> V3 {
    V3 { x, y, z }
}

impl V3 {
    fn dot(self, o: V3) -> f32 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    fn cross(self, o: V3) -> V3 {
        v3(self.y * o.z - self.z * o.y, self.z * o.x - self.x * o.z, self.x * o.y - self.y * o.x)
    }
    fn len(self) -> f32 {
        self.dot(self).sqrt()
    }
    fn norm(self) -> V3 {
        let l = self.len();
        if l > 0.0 {
            self * (1.0 / l)
        } else {
            self
        }
    }
    fn mul(self, o: V3) -> V3 {
        v3(self.x * o.x, self.y * o.y, self.z * o.z)
    }
    fn lerp(self, o: V3, t: f32) -> V3 {
        self + (o - self) * t
    }
}

impl std::ops::Add for V3 {
    type Output = V3;
    fn add(self, o: V3) -> V3 {
        v3(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl std::ops::Sub for V3 {
    type Output = V3;
    fn sub(self, o: V3) -> V3 {
        v3(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl std::ops::Mul<f32> for V3 {
    type Output = V3;
    fn mul(self, s: f32) -> V3 {
        v3(self.x * s, self.y * s, self.z * s)
    }
}
impl std::ops::Neg for V3 {
    type Output = V3;
    fn neg(self) -> V3 {
        v3(-self.x, -self.y, -self.z)
    }
}

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

// ---------------------------------------------------------------------------------------------
// Procedural textures.

fn hash3(x: i32, y: i32, z: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ (z as u32).wrapping_mul(0xCB1A_B31F)
        ^ seed.wrapping_mul(0x1656_67B1);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// Trilinear value noise in `[0, 1]`.
fn value_noise(p: V3, seed: u32) -> f32 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i32, fy as i32, fz as i32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let c = |dx, dy, dz| hash3(ix + dx, iy + dy, iz + dz, seed);
    let x00 = c(0, 0, 0) + (c(1, 0, 0) - c(0, 0, 0)) * tx;
    let x10 = c(0, 1, 0) + (c(1, 1, 0) - c(0, 1, 0)) * tx;
    let x01 = c(0, 0, 1) + (c(1, 0, 1) - c(0, 0, 1)) * tx;
    let x11 = c(0, 1, 1) + (c(1, 1, 1) - c(0, 1, 1)) * tx;
    let y0 = x00 + (x10 - x00) * ty;
    let y1 = x01 + (x11 - x01) * ty;
    y0 + (y1 - y0) * tz
}

/// Fractal noise in about `[0, 1]`; octaves finer than the footprint `fw` fade to their mean.
fn fbm(p: V3, freq: f32, octaves: u32, fw: f32, seed: u32) -> f32 {
    let (mut sum, mut amp, mut f, mut norm) = (0.0, 1.0, freq, 0.0);
    for o in 0..octaves {
        let keep = 1.0 - smoothstep(0.25, 1.0, fw * f);
        let n = if keep > 0.0 { value_noise(p * f, seed.wrapping_add(o * 7919)) } else { 0.5 };
        sum += amp * (0.5 + (n - 0.5) * keep);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// A box-filtered pulse train of period 1 and duty `k` (1 inside `[n, n + k)`), filter width `w`.
fn pulse(x: f32, k: f32, w: f32) -> f32 {
    let integral = |x: f32| x.floor() * k + (x - x.floor()).min(k);
    if w < 1e-4 {
        return if x - x.floor() < k { 1.0 } else { 0.0 };
    }
    ((integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w).clamp(0.0, 1.0)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Pattern {
    /// Base colour modulated by noise.
    Plain,
    /// Checkerboard of `base` and `alt` with cells of `scale` metres.
    Checker,
    /// Vertical stripes (wallpaper).
    Stripes,
    /// Wooden planks along x of width `scale`.
    Planks,
    /// Tiles of `scale` metres with grout of colour `alt`.
    Tiles,
    /// A facade of windows (`alt`) on `base`, `scale` metres per storey.
    Windows,
    /// Grass and dirt, with a road along z at x in `[-scale, scale]`.
    Ground,
}

#[derive(Debug, Clone, Copy)]
struct Material {
    base: V3,
    alt: V3,
    pattern: Pattern,
    scale: f32,
    /// Relative strength of the noise modulation.
    rough: f32,
    /// Blinn-Phong specular weight.
    spec: f32,
    seed: u32,
}

impl Material {
    fn new(base: V3, pattern: Pattern, scale: f32, rng: &mut ChaCha8Rng) -> Material {
        Material {
            base,
            alt: base * 0.55,
            pattern,
            scale,
            rough: range(rng, 0.1, 0.35),
            spec: 0.0,
            seed: (rng::below(rng, 1 << 30)) as u32,
        }
    }

    /// Albedo at a surface point `p` with normal `n` (both in the object's frame), for a pixel
    /// footprint of `fw` metres.
    fn albedo(&self, p: V3, n: V3, fw: f32) -> V3 {
        let (u, v) = if n.y.abs() > n.x.abs() && n.y.abs() > n.z.abs() {
            (p.x, p.z)
        } else if n.x.abs() > n.z.abs() {
            (p.z, p.y)
        } else {
            (p.x, p.y)
        };
        let s = self.scale.max(1e-3);
        let noise = fbm(p, 1.5 / s, 4, fw, self.seed);
        let modulate = 1.0 + self.rough * (noise - 0.5) * 2.0;
        let c = match self.pattern {
            Pattern::Plain => self.base,
            Pattern::Checker => {
                let (a, b) = (pulse(u / s, 0.5, fw / s), pulse(v / s, 0.5, fw / s));
                self.base.lerp(self.alt, a + b - 2.0 * a * b)
            }
            Pattern::Stripes => self.base.lerp(self.alt, 0.6 * pulse(u / s, 0.5, fw / s)),
            Pattern::Planks => {
                let row = (v / s).floor();
                let shade = 0.8 + 0.4 * hash3(row as i32, 0, 0, self.seed);
                let offset = hash3(row as i32, 1, 0, self.seed) * 3.0;
                let gap = pulse((u + offset * s) / (6.0 * s), 0.985, fw / (6.0 * s))
                    * pulse(v / s, 0.94, fw / s);
                let grain = fbm(v3(u * 0.4, v * 12.0 / s, 0.0), 1.0, 3, fw * 12.0 / s, self.seed);
                (self.base * (shade * (0.85 + 0.3 * grain))).lerp(self.alt * 0.5, 1.0 - gap)
            }
            Pattern::Tiles => {
                let grout = pulse(u / s, 0.94, fw / s) * pulse(v / s, 0.94, fw / s);
                let tile =
                    0.9 + 0.2 * hash3((u / s).floor() as i32, (v / s).floor() as i32, 3, self.seed);
                self.alt.lerp(self.base * tile, grout)
            }
            Pattern::Windows => {
                if n.y.abs() > 0.5 {
                    self.base * 0.8 // roof
                } else {
                    let win = pulse(u / (0.9 * s), 0.55, fw / (0.9 * s))
                        * pulse(v / s - 0.3, 0.5, fw / s);
                    self.base.lerp(self.alt, win)
                }
            }
            Pattern::Ground => {
                let patches = fbm(p, 0.05, 3, fw, self.seed);
                let grass = v3(0.16, 0.27, 0.08)
                    .lerp(v3(0.32, 0.27, 0.16), smoothstep(0.45, 0.65, patches));
                let road_half = s;
                let road = 1.0 - smoothstep(road_half - 0.2 - fw, road_half + 0.2 + fw, p.x.abs());
                let lane = pulse(p.z / 6.0, 0.5, fw / 6.0)
                    * (1.0 - smoothstep(0.06, 0.12 + fw, p.x.abs()));
                let asphalt = v3(0.13, 0.13, 0.14).lerp(v3(0.8, 0.78, 0.6), lane);
                grass.lerp(asphalt, road)
            }
        };
        let c = c * modulate;
        v3(c.x.clamp(0.0, 1.0), c.y.clamp(0.0, 1.0), c.z.clamp(0.0, 1.0))
    }
}

// ---------------------------------------------------------------------------------------------
// Geometry.

#[derive(Debug, Clone, Copy)]
enum Shape {
    /// `n · p = d`.
    Plane {
        n: V3,
        d: f32,
    },
    /// A box rotated by `yaw` about the vertical axis through `c`.
    Cuboid {
        c: V3,
        half: V3,
        cos: f32,
        sin: f32,
    },
    Sphere {
        c: V3,
        r: f32,
    },
}

#[derive(Debug, Clone, Copy)]
struct Object {
    shape: Shape,
    mat: Material,
    /// Bounding sphere (centre, radius); radius infinite for planes.
    bound: (V3, f32),
}

struct Hit {
    t: f32,
    /// World normal (unit).
    n: V3,
    /// Hit point and normal in the object's own frame (for texturing).
    local: V3,
    local_n: V3,
    obj: usize,
}

impl Object {
    fn new(shape: Shape, mat: Material) -> Object {
        let bound = match shape {
            Shape::Plane { .. } => (v3(0.0, 0.0, 0.0), f32::INFINITY),
            Shape::Cuboid { c, half, .. } => (c, half.len()),
            Shape::Sphere { c, r } => (c, r),
        };
        Object { shape, mat, bound }
    }

    /// The nearest hit with `t` in `(t_min, t_max)` along `o + t·d` (`d` need not be unit).
    fn intersect(&self, o: V3, d: V3, t_min: f32, t_max: f32) -> Option<(f32, V3, V3, V3)> {
        match self.shape {
            Shape::Plane { n, d: off } => {
                let den = n.dot(d);
                if den.abs() < 1e-9 {
                    return None;
                }
                let t = (off - n.dot(o)) / den;
                (t > t_min && t < t_max).then(|| {
                    let p = o + d * t;
                    (t, n, p, n)
                })
            }
            Shape::Sphere { c, r } => {
                let oc = o - c;
                let a = d.dot(d);
                let b = oc.dot(d);
                let cc = oc.dot(oc) - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let mut t = (-b - sq) / a;
                if t <= t_min {
                    t = (-b + sq) / a;
                }
                (t > t_min && t < t_max).then(|| {
                    let p = o + d * t;
                    let n = (p - c) * (1.0 / r);
                    (t, n, p - c, n)
                })
            }
            Shape::Cuboid { c, half, cos, sin } => {
                // Into the box frame: rotate by -yaw about y.
                let to_local = |v: V3| v3(cos * v.x - sin * v.z, v.y, sin * v.x + cos * v.z);
                let lo = to_local(o - c);
                let ld = to_local(d);
                let (mut t0, mut t1) = (t_min, t_max);
                let mut axis_n = v3(0.0, 0.0, 0.0);
                for (oa, da, h, axis) in [
                    (lo.x, ld.x, half.x, v3(1.0, 0.0, 0.0)),
                    (lo.y, ld.y, half.y, v3(0.0, 1.0, 0.0)),
                    (lo.z, ld.z, half.z, v3(0.0, 0.0, 1.0)),
                ] {
                    if da.abs() < 1e-12 {
                        if oa.abs() > h {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / da;
                    let (mut ta, mut tb) = ((-h - oa) * inv, (h - oa) * inv);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t0 {
                        t0 = ta;
                        axis_n = if da > 0.0 { -axis } else { axis };
                    }
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                if t0 <= t_min || axis_n.dot(axis_n) == 0.0 {
                    return None; // starts inside: no front face (cameras are kept outside)
                }
                let lp = lo + ld * t0;
                let wn =
                    v3(cos * axis_n.x + sin * axis_n.z, axis_n.y, -sin * axis_n.x + cos * axis_n.z);
                Some((t0, wn, lp + half, axis_n))
            }
        }
    }
}

struct Light {
    /// Position (point light) or direction towards the light (sun).
    pos: V3,
    color: V3,
    directional: bool,
}

struct Scene {
    domain: Domain,
    objects: Vec<Object>,
    lights: Vec<Light>,
    ambient: V3,
    sky_zenith: V3,
    sky_horizon: V3,
    haze: f32,
    range: f32,
    /// Where cameras may stand: (min corner, max corner) in x/z, and the height range.
    stand: (V3, V3),
    cloud_seed: u32,
}

impl Scene {
    fn hit(&self, o: V3, d: V3, t_max: f32, skip: Option<&[usize]>) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut t_best = t_max;
        for (i, obj) in self.objects.iter().enumerate() {
            if skip.is_some_and(|s| s.contains(&i)) {
                continue;
            }
            if let Some((t, n, local, local_n)) = obj.intersect(o, d, 1e-4, t_best) {
                t_best = t;
                best = Some(Hit { t, n, local, local_n, obj: i });
            }
        }
        best
    }

    fn occluded(&self, o: V3, d: V3, t_max: f32) -> bool {
        self.objects.iter().any(|obj| obj.intersect(o, d, 1e-3, t_max).is_some())
    }

    /// A free camera position and a base yaw.
    fn camera_position(&self, rng: &mut ChaCha8Rng) -> (V3, f32) {
        let (lo, hi) = self.stand;
        let mut best = v3((lo.x + hi.x) * 0.5, lo.y, (lo.z + hi.z) * 0.5);
        for _ in 0..64 {
            let p = v3(range(rng, lo.x, hi.x), range(rng, lo.y, hi.y), range(rng, lo.z, hi.z));
            let free = self.objects.iter().all(|o| match o.shape {
                Shape::Plane { .. } => true,
                _ => (p - o.bound.0).len() > o.bound.1 + 0.35,
            });
            if free {
                best = p;
                break;
            }
        }
        (best, range(rng, 0.0, 2.0 * PI))
    }

    fn sky(&self, d: V3) -> V3 {
        let up = d.y.max(0.0);
        let mut c = self.sky_horizon.lerp(self.sky_zenith, up.powf(0.6));
        if let Some(sun) = self.lights.first().filter(|l| l.directional) {
            let s = d.dot(sun.pos).max(0.0);
            c = c + v3(1.0, 0.9, 0.7) * (0.25 * s.powi(8) + 2.0 * s.powi(400));
        }
        if d.y > 0.01 {
            let q = v3(d.x / d.y, 0.0, d.z / d.y) * 0.8;
            let cloud = smoothstep(0.5, 0.75, fbm(q, 1.0, 5, 0.002 / d.y, self.cloud_seed));
            c = c.lerp(v3(0.95, 0.95, 0.97), cloud * smoothstep(0.01, 0.15, d.y));
        }
        c
    }

    fn shade(&self, o: V3, dn: V3, hit: &Hit, dist: f32, fw: f32) -> V3 {
        let Some(obj) = self.objects.get(hit.obj) else { return self.ambient };
        let p = o + dn * dist;
        let mut n = hit.n;
        if n.dot(dn) > 0.0 {
            n = -n;
        }
        let albedo = obj.mat.albedo(hit.local, hit.local_n, fw);
        let mut light = self.ambient * (0.75 + 0.25 * n.y);
        let p_off = p + n * 2e-3;
        for l in &self.lights {
            let (dir, dist_l, falloff) = if l.directional {
                (l.pos, f32::INFINITY, 1.0)
            } else {
                let to = l.pos - p;
                let dl = to.len().max(1e-3);
                (to * (1.0 / dl), dl, 1.0 / (0.6 + dl * dl * 0.12))
            };
            let ndl = n.dot(dir);
            if ndl <= 0.0 || self.occluded(p_off, dir, dist_l) {
                continue;
            }
            light = light + l.color * (ndl * falloff);
            if obj.mat.spec > 0.0 {
                let h = (dir - dn).norm();
                let s = n.dot(h).max(0.0).powi(40) * obj.mat.spec * falloff;
                light = light + l.color * (s / albedo.dot(v3(0.33, 0.33, 0.33)).max(0.05));
            }
        }
        let mut c = albedo.mul(light);
        if self.domain == Domain::Outdoor {
            let f = 1.0 - (-dist / self.haze).exp();
            c = c.lerp(self.sky_horizon, f);
        }
        c
    }
}

fn yaw_box(c: V3, half: V3, yaw: f32, mat: Material) -> Object {
    Object::new(Shape::Cuboid { c, half, cos: yaw.cos(), sin: yaw.sin() }, mat)
}

fn random_color(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> V3 {
    v3(range(rng, lo, hi), range(rng, lo, hi), range(rng, lo, hi))
}

fn indoor_scene(rng: &mut ChaCha8Rng) -> Scene {
    let w = range(rng, 3.5, 9.0);
    let dp = range(rng, 3.5, 11.0);
    let h = range(rng, 2.4, 3.3);
    let mut objects = Vec::new();
    let floor_pattern =
        [Pattern::Planks, Pattern::Tiles, Pattern::Checker][rng::below(rng, 3) as usize];
    let floor_color = match floor_pattern {
        Pattern::Planks => v3(range(rng, 0.45, 0.7), range(rng, 0.3, 0.45), range(rng, 0.15, 0.25)),
        _ => random_color(rng, 0.45, 0.85),
    };
    let mut floor = Material::new(floor_color, floor_pattern, range(rng, 0.15, 0.6), rng);
    floor.spec = range(rng, 0.0, 0.25);
    objects.push(Object::new(Shape::Plane { n: v3(0.0, 1.0, 0.0), d: 0.0 }, floor));
    let ceiling = Material::new(random_color(rng, 0.8, 0.95), Pattern::Plain, 1.0, rng);
    objects.push(Object::new(Shape::Plane { n: v3(0.0, -1.0, 0.0), d: -h }, ceiling));
    let wall_color = random_color(rng, 0.5, 0.9);
    let wall_pattern = if unit(rng) < 0.35 { Pattern::Stripes } else { Pattern::Plain };
    let mut wall = Material::new(wall_color, wall_pattern, range(rng, 0.08, 0.3), rng);
    wall.alt = wall_color * 0.75;
    let accent = Material::new(random_color(rng, 0.3, 0.8), Pattern::Plain, 1.0, rng);
    let accent_wall = rng::below(rng, 4);
    let walls = [
        (v3(1.0, 0.0, 0.0), 0.0),
        (v3(-1.0, 0.0, 0.0), -w),
        (v3(0.0, 0.0, 1.0), 0.0),
        (v3(0.0, 0.0, -1.0), -dp),
    ];
    for (i, (n, d)) in walls.into_iter().enumerate() {
        let m = if i as u64 == accent_wall { accent } else { wall };
        objects.push(Object::new(Shape::Plane { n, d }, m));
    }
    // Furniture: cabinets against walls, free boxes, tables, spheres.
    let mut tops: Vec<(V3, f32)> = Vec::new(); // (top centre, half size) to put spheres on
    for _ in 0..(3 + rng::below(rng, 6)) {
        let half = v3(range(rng, 0.2, 1.0), range(rng, 0.15, 1.0), range(rng, 0.2, 0.6));
        let against = unit(rng) < 0.5;
        let (c, yaw) = if against {
            match rng::below(rng, 4) {
                0 => (
                    v3(half.z + 0.02, half.y, range(rng, half.x, (dp - half.x).max(half.x))),
                    PI / 2.0,
                ),
                1 => (
                    v3(w - half.z - 0.02, half.y, range(rng, half.x, (dp - half.x).max(half.x))),
                    PI / 2.0,
                ),
                2 => (v3(range(rng, half.x, (w - half.x).max(half.x)), half.y, half.z + 0.02), 0.0),
                _ => (
                    v3(range(rng, half.x, (w - half.x).max(half.x)), half.y, dp - half.z - 0.02),
                    0.0,
                ),
            }
        } else {
            (v3(range(rng, 0.8, w - 0.8), half.y, range(rng, 0.8, dp - 0.8)), range(rng, 0.0, PI))
        };
        let pattern = [Pattern::Plain, Pattern::Plain, Pattern::Checker, Pattern::Stripes]
            [rng::below(rng, 4) as usize];
        let mut m = Material::new(random_color(rng, 0.15, 0.9), pattern, range(rng, 0.1, 0.4), rng);
        m.spec = range(rng, 0.0, 0.3);
        objects.push(yaw_box(c, half, yaw, m));
        tops.push((c + v3(0.0, half.y, 0.0), half.x.min(half.z)));
    }
    for _ in 0..rng::below(rng, 3) {
        let (tw, td, th) = (range(rng, 0.4, 0.9), range(rng, 0.3, 0.6), range(rng, 0.65, 0.8));
        let c = v3(range(rng, 1.0, w - 1.0), th, range(rng, 1.0, dp - 1.0));
        let yaw = range(rng, 0.0, PI);
        let wood = Material::new(
            v3(range(rng, 0.35, 0.6), range(rng, 0.22, 0.35), range(rng, 0.1, 0.2)),
            Pattern::Planks,
            0.12,
            rng,
        );
        objects.push(yaw_box(c, v3(tw, 0.025, td), yaw, wood));
        let (cs, sn) = (yaw.cos(), yaw.sin());
        for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let lx = sx * (tw - 0.06);
            let lz = sz * (td - 0.06);
            // local -> world: inverse of the box's rotation
            let off = v3(cs * lx + sn * lz, 0.0, -sn * lx + cs * lz);
            objects.push(yaw_box(
                v3(c.x + off.x, th * 0.5, c.z + off.z),
                v3(0.03, th * 0.5, 0.03),
                yaw,
                wood,
            ));
        }
        tops.push((c + v3(0.0, 0.025, 0.0), tw.min(td)));
    }
    for _ in 0..(1 + rng::below(rng, 4)) {
        let r = range(rng, 0.1, 0.5);
        let c = if !tops.is_empty() && unit(rng) < 0.5 {
            let k = rng::below(rng, tops.len() as u64) as usize;
            let (top, size) = tops.get(k).copied().unwrap_or((v3(w * 0.5, 0.0, dp * 0.5), 0.0));
            let r2 = r.min(size.max(0.1));
            v3(top.x, top.y + r2, top.z)
        } else {
            v3(range(rng, r + 0.3, w - r - 0.3), r, range(rng, r + 0.3, dp - r - 0.3))
        };
        let mut m = Material::new(random_color(rng, 0.2, 0.95), Pattern::Plain, 0.3, rng);
        m.spec = range(rng, 0.1, 0.8);
        objects.push(Object::new(Shape::Sphere { c, r }, m));
    }
    let mut lights = Vec::new();
    let n_lights = 1 + rng::below(rng, 3);
    for _ in 0..n_lights {
        let warm = range(rng, 0.0, 1.0);
        let color = v3(1.0, 0.92 - 0.1 * warm, 0.85 - 0.25 * warm)
            * (range(rng, 1.2, 2.2) / n_lights as f32).max(0.6);
        lights.push(Light {
            pos: v3(range(rng, 0.5, w - 0.5), h - 0.3, range(rng, 0.5, dp - 0.5)),
            color,
            directional: false,
        });
    }
    Scene {
        domain: Domain::Indoors,
        objects,
        lights,
        ambient: v3(0.16, 0.16, 0.17) * range(rng, 0.7, 1.3),
        sky_zenith: v3(0.0, 0.0, 0.0),
        sky_horizon: v3(0.0, 0.0, 0.0),
        haze: f32::INFINITY,
        range: INDOOR_RANGE,
        // Stand in the middle half of the room, so that views see the room and not one wall.
        stand: (v3(w * 0.25, 1.2, dp * 0.25), v3(w * 0.75, 1.75, dp * 0.75)),
        cloud_seed: 0,
    }
}

fn outdoor_scene(rng: &mut ChaCha8Rng) -> Scene {
    let mut objects = Vec::new();
    // The road runs along z at x = 0; the camera stands on or beside it.
    let road_half = range(rng, 3.0, 7.0);
    let road_x = 0.0;
    let ground = Material::new(v3(0.3, 0.3, 0.2), Pattern::Ground, road_half, rng);
    objects.push(Object::new(Shape::Plane { n: v3(0.0, 1.0, 0.0), d: 0.0 }, ground));
    let keep_clear = |c: V3, r: f32| (v3(c.x, 0.0, c.z) - v3(road_x, 0.0, 0.0)).len() > r + 6.0;
    for _ in 0..(6 + rng::below(rng, 12)) {
        let half = v3(range(rng, 4.0, 20.0), range(rng, 3.0, 35.0), range(rng, 4.0, 15.0));
        let u = unit(rng);
        let dist = 20.0 + 220.0 * u * u; // more buildings near than far
        let ang = range(rng, 0.0, 2.0 * PI);
        let c = v3(road_x + dist * ang.cos(), half.y, dist * ang.sin());
        if c.x.abs() < half.x.max(half.z) + road_half + 1.0 {
            continue; // not on the road
        }
        let tone = range(rng, 0.35, 0.85);
        let base = v3(tone, tone * range(rng, 0.85, 1.0), tone * range(rng, 0.75, 1.0));
        let mut m = Material::new(base, Pattern::Windows, range(rng, 3.0, 3.8), rng);
        m.alt = v3(0.08, 0.1, 0.14) * range(rng, 0.7, 1.6);
        m.spec = range(rng, 0.0, 0.15);
        objects.push(yaw_box(c, half, range(rng, -0.4, 0.4) + ang, m));
    }
    for _ in 0..(8 + rng::below(rng, 18)) {
        let dist = range(rng, 7.0, 150.0);
        let ang = range(rng, 0.0, 2.0 * PI);
        let (x, z) = (road_x + dist * ang.cos(), dist * ang.sin());
        match rng::below(rng, 3) {
            0 => {
                // A tree: trunk and crown.
                let th = range(rng, 1.5, 4.0);
                let r = range(rng, 1.2, 3.5);
                if !keep_clear(v3(x, 0.0, z), r) || x.abs() < road_half + r {
                    continue;
                }
                let bark = Material::new(v3(0.3, 0.2, 0.12), Pattern::Plain, 0.3, rng);
                objects.push(yaw_box(v3(x, th * 0.5, z), v3(0.2, th * 0.5, 0.2), ang, bark));
                let leaf = Material::new(
                    v3(range(rng, 0.08, 0.2), range(rng, 0.25, 0.45), range(rng, 0.05, 0.15)),
                    Pattern::Plain,
                    0.4,
                    rng,
                );
                objects.push(Object::new(Shape::Sphere { c: v3(x, th + r * 0.8, z), r }, leaf));
            }
            1 => {
                // A car-sized box, often on the road.
                let half = v3(2.2, range(rng, 0.7, 1.0), 0.95);
                let on_road = unit(rng) < 0.6;
                let cx = if on_road { range(rng, -road_half + 1.2, road_half - 1.2) } else { x };
                if !keep_clear(v3(cx, 0.0, z), 2.5) {
                    continue;
                }
                let mut m = Material::new(random_color(rng, 0.1, 0.9), Pattern::Plain, 0.5, rng);
                m.spec = 0.6;
                let yaw = if on_road { PI / 2.0 + range(rng, -0.1, 0.1) } else { ang };
                objects.push(yaw_box(v3(cx, half.y + 0.2, z), half, yaw, m));
            }
            _ => {
                let r = range(rng, 0.5, 3.0);
                if !keep_clear(v3(x, 0.0, z), r) || x.abs() < road_half + r {
                    continue;
                }
                let pattern = if unit(rng) < 0.5 { Pattern::Checker } else { Pattern::Plain };
                let m = Material::new(random_color(rng, 0.2, 0.9), pattern, r * 0.5, rng);
                objects.push(Object::new(Shape::Sphere { c: v3(x, r, z), r }, m));
            }
        }
    }
    let elev = range(rng, 0.25, 1.1);
    let az = range(rng, 0.0, 2.0 * PI);
    let sun_dir = v3(elev.cos() * az.cos(), elev.sin(), elev.cos() * az.sin());
    let warm = 1.0 - smoothstep(0.2, 0.8, elev);
    let sun = Light {
        pos: sun_dir,
        color: v3(1.35, 1.22 - 0.2 * warm, 1.05 - 0.4 * warm),
        directional: true,
    };
    let zenith = v3(0.22, 0.4, range(rng, 0.7, 0.9));
    let horizon = v3(0.7, 0.78, 0.88).lerp(v3(0.85, 0.75, 0.65), warm * 0.5);
    Scene {
        domain: Domain::Outdoor,
        objects,
        lights: vec![sun],
        ambient: zenith.lerp(horizon, 0.5) * 0.45,
        sky_zenith: zenith,
        sky_horizon: horizon,
        haze: range(rng, 250.0, 1500.0),
        range: OUTDOOR_RANGE,
        stand: (v3(road_x - road_half - 3.0, 1.4, -3.0), v3(road_x + road_half + 3.0, 2.2, 3.0)),
        cloud_seed: rng::below(rng, 1 << 30) as u32,
    }
}

// ---------------------------------------------------------------------------------------------
// Camera and tracing.

struct Camera {
    o: V3,
    forward: V3,
    right: V3,
    up: V3,
    k: Intrinsics,
}

impl Camera {
    fn new(o: V3, yaw: f32, pitch: f32, roll: f32, k: Intrinsics) -> Camera {
        let forward = v3(yaw.sin() * pitch.cos(), pitch.sin(), yaw.cos() * pitch.cos());
        let world_up = v3(0.0, 1.0, 0.0);
        let right0 = world_up.cross(forward).norm();
        let up0 = forward.cross(right0);
        let (c, s) = (roll.cos(), roll.sin());
        let right = right0 * c + up0 * s;
        let up = up0 * c - right0 * s;
        Camera { o, forward, right, up, k }
    }

    /// The ray through pixel centre `(u, v)`, scaled so that its forward component is 1.
    fn ray(&self, u: usize, v: usize) -> V3 {
        let x = (u as f32 + 0.5 - self.k.cx) / self.k.fx;
        let y = (v as f32 + 0.5 - self.k.cy) / self.k.fy;
        self.forward + self.right * x - self.up * y
    }
}

fn trace_image(
    scene: &Scene,
    cam: &Camera,
    w: usize,
    h: usize,
    exposure: f32,
    seed: u64,
) -> Render {
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let mut mask = vec![0f32; w * h];
    let px_angle = 1.0 / cam.k.fx.max(1e-3);
    let noise_seed = (seed & 0xFFFF_FFFF) as u32;
    let pixels = rgb.chunks_exact_mut(3).zip(depth.iter_mut()).zip(mask.iter_mut()).enumerate();
    for (i, ((px, dv), mv)) in pixels {
        let (u, v) = (i % w, i / w);
        let d = cam.ray(u, v);
        let dlen = d.len();
        let dn = d * (1.0 / dlen);
        let color = match scene.hit(cam.o, d, f32::INFINITY, None) {
            Some(hit) => {
                let dist = hit.t * dlen;
                let cos = hit.n.dot(dn).abs().max(0.05);
                let fw = dist * px_angle / cos;
                let c = scene.shade(cam.o, dn, &hit, dist, fw);
                if hit.t <= scene.range && cos > 0.06 {
                    *dv = hit.t;
                    *mv = 1.0;
                }
                c
            }
            None => scene.sky(dn),
        };
        let grain = (hash3(i as i32, 17, 5, noise_seed) - 0.5) * (2.5 / 255.0);
        let tone = |x: f32| {
            let x = x * exposure;
            let mapped = x / (1.0 + 0.15 * x);
            ((mapped.max(0.0).powf(1.0 / 2.2) + grain) * 255.0).round().clamp(0.0, 255.0) as u8
        };
        px[0] = tone(color.x);
        px[1] = tone(color.y);
        px[2] = tone(color.z);
    }
    Render { width: w, height: h, rgb, depth, mask }
}

/// A few elliptical sensor dropouts and scattered missing pixels (mask and depth set to 0).
fn add_dropouts(r: &mut Render, rng: &mut ChaCha8Rng) {
    let (w, h) = (r.width as f32, r.height as f32);
    for _ in 0..rng::below(rng, 4) {
        let (cx, cy) = (range(rng, 0.0, w), range(rng, 0.0, h));
        let (rx, ry) = (range(rng, 0.01, 0.05) * w, range(rng, 0.01, 0.05) * h);
        let (x0, x1) = ((cx - rx).max(0.0) as usize, ((cx + rx) as usize).min(r.width));
        let (y0, y1) = ((cy - ry).max(0.0) as usize, ((cy + ry) as usize).min(r.height));
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = ((x as f32 + 0.5 - cx) / rx, (y as f32 + 0.5 - cy) / ry);
                if dx * dx + dy * dy <= 1.0 {
                    if let (Some(m), Some(d)) =
                        (r.mask.get_mut(y * r.width + x), r.depth.get_mut(y * r.width + x))
                    {
                        *m = 0.0;
                        *d = 0.0;
                    }
                }
            }
        }
    }
    let rate = range(rng, 0.0, 0.004);
    let salt = rng::below(rng, 1 << 30) as u32;
    for (i, (m, d)) in r.mask.iter_mut().zip(r.depth.iter_mut()).enumerate() {
        if hash3(i as i32, 3, 11, salt) < rate {
            *m = 0.0;
            *d = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_scale_with_size() {
        let k = Intrinsics::diode(256, 192);
        assert!((k.fx - 886.81 / 4.0).abs() < 1e-4 && (k.fy - 927.06 / 4.0).abs() < 1e-4);
        assert_eq!((k.cx, k.cy), (128.0, 96.0));
    }

    #[test]
    fn depth_is_z_depth_of_the_geometry() {
        // A camera looking down +z at a wall z = 5: every pixel's depth is exactly 5.
        let mut r = rng::seeded(1);
        let m = Material::new(v3(0.5, 0.5, 0.5), Pattern::Plain, 1.0, &mut r);
        let wall = Object::new(Shape::Plane { n: v3(0.0, 0.0, 1.0), d: 5.0 }, m);
        let scene = Scene {
            domain: Domain::Indoors,
            objects: vec![wall],
            lights: vec![],
            ambient: v3(0.5, 0.5, 0.5),
            sky_zenith: v3(0.0, 0.0, 0.0),
            sky_horizon: v3(0.0, 0.0, 0.0),
            haze: f32::INFINITY,
            range: 50.0,
            stand: (v3(0.0, 0.0, 0.0), v3(0.0, 0.0, 0.0)),
            cloud_seed: 0,
        };
        let cam = Camera::new(v3(0.0, 1.0, 0.0), 0.0, 0.0, 0.0, Intrinsics::diode(32, 24));
        let out = trace_image(&scene, &cam, 32, 24, 1.0, 0);
        assert!(out.depth.iter().all(|&d| (d - 5.0).abs() < 1e-5));
        assert!(out.mask.iter().all(|&m| m == 1.0));
    }

    #[test]
    fn filtered_pulse_tends_to_its_duty() {
        assert_eq!(pulse(0.25, 0.5, 0.0), 1.0);
        assert_eq!(pulse(0.75, 0.5, 0.0), 0.0);
        assert!((pulse(0.3, 0.5, 10.0) - 0.5).abs() < 0.05);
    }
}

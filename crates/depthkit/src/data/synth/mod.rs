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
//!
//! # Sequences
//! [`generate_sequences`] renders camera paths through the same scenes instead of scans: see
//! `sequence` and `docs/video.md`.
//!
//! # Stereo pairs
//! [`generate_stereo`] also renders each view's right twin (the camera moved by a baseline
//! along its x axis: a rectified pair, disparity `fx · B / Z` exactly) into `<out>/right/`, and
//! records the rig in `<out>/stereo.json` ([`StereoRig`]); see `stereo`.
//!
//! # Files
//! [`generate()`] (the tree, the seeds, the layout) renders each view ([`render_view`]) and
//! writes it ([`write_render`]); `stereo` renders a view's right twin and describes the rig.
//! A view is a scene from `indoor` or `outdoor` (built from `geometry` shapes with
//! `material`s, textured by `texture`, all on the `math` vectors), seen by a `camera` and
//! traced by `render` against the `scene`.

mod camera;
mod config;
mod generate;
mod geometry;
mod indoor;
mod material;
mod math;
mod outdoor;
mod render;
mod scene;
mod sequence;
mod stereo;
mod texture;
mod write;

pub use camera::{Intrinsics, DIODE_INTRINSICS};
pub use config::SynthConfig;
pub use generate::{generate, generate_stereo, SynthReport};
pub use indoor::INDOOR_RANGE;
pub use outdoor::OUTDOOR_RANGE;
pub use render::{render_view, Render};
pub use sequence::{generate_sequences, SequenceConfig, SequenceReport};
pub use stereo::{render_stereo_view, StereoRig, MAX_BASELINE_M, RIGHT_DIR, STEREO_FILE};
pub use write::write_render;

//! Video sequences with ground truth: frames in DIODE's file format plus a `sequence.json`
//! holding the camera (intrinsics and one pose per frame), as `depthkit synth --sequence`
//! writes them and `depthkit eval` reads them. The format is documented in
//! `docs/video.md` ("The sequence format").
//!
//! - [`SequenceFile`]: the JSON, field for field (written by the generator, read here).
//! - [`Sequence`]: one opened and checked sequence, its frames as DIODE [`Sample`]s (so the
//!   DIODE loader reads each frame) with their camera-to-world poses.
//! - [`find_sequences`]: every `sequence.json` below a folder.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::diode::{Domain, Sample};
use crate::{Error, Result};

/// The file name of a sequence's description, in the folder of its frames.
pub const SEQUENCE_FILE: &str = "sequence.json";

/// The value of [`SequenceFile::format`].
pub const SEQUENCE_FORMAT: &str = "depthkit-sequence";

/// How deep [`find_sequences`] looks below its folder.
const MAX_DEPTH: usize = 8;

/// A 4 × 4 rigid transform, row-major: `[R t; 0 0 0 1]`.
pub type Pose = [[f64; 4]; 4];

/// `sequence.json`, as written and read (see `docs/video.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceFile {
    /// Always [`SEQUENCE_FORMAT`].
    pub format: String,
    /// The format version: 1.
    pub version: u32,
    /// The writer (`depthkit`); depthkit's `--overwrite` replaces only its own files.
    pub software: String,
    /// The DIODE domain of the frames (`indoors` or `outdoor`).
    pub domain: String,
    /// Frame width in pixels.
    pub width: usize,
    /// Frame height in pixels.
    pub height: usize,
    /// The intrinsic matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` in pixels, OpenCV's
    /// convention: the centre of the top-left pixel is (0, 0).
    #[serde(rename = "K")]
    pub k: [[f64; 3]; 3],
    /// Always `camera_to_world`: each frame's pose maps camera coordinates to world ones.
    pub pose: String,
    /// The camera frame's axes (OpenCV's: x right, y down, z forward).
    pub camera_axes: String,
    /// What the world frame is.
    pub world_axes: String,
    /// What the depth files hold.
    pub depth: String,
    /// The frames, in time order.
    pub frames: Vec<FrameEntry>,
}

/// One frame of a [`SequenceFile`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameEntry {
    /// The DIODE stem of its three files.
    pub stem: String,
    /// `<stem>.png`, relative to the sequence's folder.
    pub image: String,
    /// `<stem>_depth.npy` (float32 metres, `[H, W, 1]`, 0 where invalid).
    pub depth: String,
    /// `<stem>_depth_mask.npy` (float32 0/1, `[H, W]`).
    pub mask: String,
    /// The camera-to-world transform, row-major 4 × 4.
    pub camera_to_world: Pose,
}

/// One frame of an opened [`Sequence`].
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceFrame {
    /// Its files, as a DIODE sample.
    pub sample: Sample,
    /// Its camera-to-world pose.
    pub camera_to_world: Pose,
}

/// An opened, checked sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// Its `sequence.json`.
    pub file: PathBuf,
    /// Its name in reports: the folder's path below the folder searched (or the folder).
    pub name: String,
    /// The frames' domain.
    pub domain: Domain,
    /// Frame width.
    pub width: usize,
    /// Frame height.
    pub height: usize,
    /// `fx, fy, cx, cy` in pixels (OpenCV's pixel centres).
    pub intrinsics: [f64; 4],
    /// The frames in time order.
    pub frames: Vec<SequenceFrame>,
}

impl Sequence {
    /// Opens a `sequence.json` (or the folder holding one) and checks it: the format and
    /// version, a positive size, an intrinsic matrix with positive focal lengths, and rigid
    /// poses (orthonormal rotation with determinant 1, last row `0 0 0 1`).
    ///
    /// # Errors
    /// An unreadable or malformed file, or any failed check, naming the file and the frame.
    pub fn open(path: &Path) -> Result<Sequence> {
        let file = if path.is_dir() { path.join(SEQUENCE_FILE) } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&file).map_err(|e| Error::io(&file, e))?;
        let parsed: SequenceFile = serde_json::from_str(&text)
            .map_err(|e| Error::dataset(&file, format!("not a depthkit sequence file: {e}")))?;
        let dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
        let name = dir.display().to_string();
        Self::from_file(parsed, &file, &dir, name)
    }

    fn from_file(f: SequenceFile, file: &Path, dir: &Path, name: String) -> Result<Sequence> {
        let bad = |m: String| Error::dataset(file, m);
        if f.format != SEQUENCE_FORMAT || f.version != 1 {
            return Err(bad(format!(
                "format {:?} version {} is not {SEQUENCE_FORMAT:?} version 1",
                f.format, f.version
            )));
        }
        if f.pose != "camera_to_world" {
            return Err(bad(format!("pose {:?}: only \"camera_to_world\" is known", f.pose)));
        }
        let domain: Domain = f.domain.parse().map_err(|e: Error| bad(e.to_string()))?;
        if f.width == 0 || f.height == 0 {
            return Err(bad(format!("frame size {}x{} has no pixels", f.width, f.height)));
        }
        let k = f.k;
        let finite = k.iter().flatten().all(|v| v.is_finite());
        if !finite || k[0][0] <= 0.0 || k[1][1] <= 0.0 || k[2] != [0.0, 0.0, 1.0] {
            return Err(bad(format!(
                "K {k:?} is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
            )));
        }
        if f.frames.is_empty() {
            return Err(bad("the sequence has no frame".into()));
        }
        let mut frames = Vec::with_capacity(f.frames.len());
        for (i, fr) in f.frames.into_iter().enumerate() {
            check_pose(&fr.camera_to_world)
                .map_err(|m| bad(format!("frame {i} ({}): camera_to_world {m}", fr.stem)))?;
            let sample = Sample {
                stem: fr.stem,
                split: String::new(),
                domain,
                image: dir.join(fr.image),
                depth: dir.join(fr.depth),
                mask: dir.join(fr.mask),
            };
            frames.push(SequenceFrame { sample, camera_to_world: fr.camera_to_world });
        }
        Ok(Sequence {
            file: file.to_path_buf(),
            name,
            domain,
            width: f.width,
            height: f.height,
            intrinsics: [k[0][0], k[1][1], k[0][2], k[1][2]],
            frames,
        })
    }

    /// The transform from frame `from`'s camera to frame `to`'s: `inv(P_to) · P_from` (what
    /// Video Depth Anything's benchmark calls `T_2_1`), or `None` for an index out of range.
    pub fn relative_pose(&self, from: usize, to: usize) -> Option<Pose> {
        let a = self.frames.get(from)?.camera_to_world;
        let b = self.frames.get(to)?.camera_to_world;
        Some(mul(&invert_rigid(&b), &a))
    }
}

/// Checks that `p` is a rigid transform; the message says what is wrong.
fn check_pose(p: &Pose) -> std::result::Result<(), String> {
    if !p.iter().flatten().all(|v| v.is_finite()) {
        return Err("has a value that is not finite".into());
    }
    if p[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("has last row {:?}, not [0, 0, 0, 1]", p[3]));
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|r| p[r][i] * p[r][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-4 {
                return Err("has a rotation part that is not orthonormal".into());
            }
        }
    }
    let r = |i: usize, j: usize| p[i][j];
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    if det < 0.0 {
        return Err("is a reflection (determinant −1), not a rotation".into());
    }
    Ok(())
}

/// `a · b` for 4 × 4 matrices.
pub fn mul(a: &Pose, b: &Pose) -> Pose {
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// The inverse of a rigid transform: `[Rᵀ, −Rᵀt]`.
pub fn invert_rigid(p: &Pose) -> Pose {
    let mut out = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = p[j][i];
        }
        out[i][3] = -(0..3).map(|k| p[k][i] * p[k][3]).sum::<f64>();
    }
    out[3][3] = 1.0;
    out
}

/// Every sequence below `root` (a folder, or one `sequence.json`), in path order, named by
/// their folder's path below `root`.
///
/// # Errors
/// `root` unreadable, or a `sequence.json` that fails [`Sequence::open`].
pub fn find_sequences(root: &Path) -> Result<Vec<Sequence>> {
    if root.is_file() {
        return Ok(vec![Sequence::open(root)?]);
    }
    let mut files = Vec::new();
    collect(root, 0, &mut files)?;
    files.sort();
    let mut out = Vec::with_capacity(files.len());
    for file in files {
        let mut seq = Sequence::open(&file)?;
        if let Some(dir) = file.parent() {
            let rel = dir.strip_prefix(root).unwrap_or(dir);
            if !rel.as_os_str().is_empty() {
                seq.name = rel.display().to_string();
            }
        }
        out.push(seq);
    }
    Ok(out)
}

/// True when `root` is a `sequence.json` or holds one at any depth [`find_sequences`] reads.
pub fn has_sequences(root: &Path) -> bool {
    let mut files = Vec::new();
    root.is_file() && root.file_name().is_some_and(|n| n == SEQUENCE_FILE)
        || (collect(root, 0, &mut files).is_ok() && !files.is_empty())
}

fn collect(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in rd {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let hidden = path.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if hidden {
            continue;
        }
        if path.is_dir() {
            if depth < MAX_DEPTH {
                collect(&path, depth + 1, out)?;
            }
        } else if path.file_name().is_some_and(|n| n == SEQUENCE_FILE) {
            out.push(path);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(yaw: f64, t: [f64; 3]) -> Pose {
        let (c, s) = (yaw.cos(), yaw.sin());
        [[c, 0.0, s, t[0]], [0.0, 1.0, 0.0, t[1]], [-s, 0.0, c, t[2]], [0.0, 0.0, 0.0, 1.0]]
    }

    #[test]
    fn relative_pose_maps_camera_one_into_camera_two() {
        let (a, b) = (pose(0.3, [1.0, 2.0, 3.0]), pose(-0.2, [0.5, 2.0, 4.0]));
        let rel = mul(&invert_rigid(&b), &a);
        // A point at (0.1, 0.2, 2) in camera one, through the world, into camera two.
        let p = [0.1, 0.2, 2.0, 1.0];
        let world: Vec<f64> = (0..4).map(|i| (0..4).map(|k| a[i][k] * p[k]).sum()).collect();
        let bi = invert_rigid(&b);
        let want: Vec<f64> = (0..4).map(|i| (0..4).map(|k| bi[i][k] * world[k]).sum()).collect();
        let got: Vec<f64> = (0..4).map(|i| (0..4).map(|k| rel[i][k] * p[k]).sum()).collect();
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-12, "{got:?} {want:?}");
        }
        assert!(check_pose(&rel).is_ok());
    }

    #[test]
    fn bad_poses_are_named() {
        let mut p = pose(0.1, [0.0; 3]);
        p[0][0] = 2.0;
        assert!(check_pose(&p).unwrap_err().contains("orthonormal"));
        let mut p = pose(0.1, [0.0; 3]);
        p[1][1] = -1.0;
        assert!(check_pose(&p).unwrap_err().contains("reflection"));
        let mut p = pose(0.1, [0.0; 3]);
        p[3][3] = 2.0;
        assert!(check_pose(&p).unwrap_err().contains("last row"));
    }
}

//! The DIODE index: walk a tree, pair files by stem, order and split reproducibly, and load one
//! validated sample at full resolution.
//!
//! DIODE's layout is `<root>/{train,val}/{indoors,outdoor}/scene_XXXXX/scan_XXXXX/` holding, per
//! view, `<stem>.png` (RGB, 1024 × 768), `<stem>_depth.npy` (float32 metres, `[768, 1024, 1]`) and
//! `<stem>_depth_mask.npy` (float32 0/1, `[768, 1024]`). [`DiodeIndex::scan`] accepts the root, a
//! split (`val/`) or a single domain (`val/indoors`).
//!
//! **Pairing** is by `(directory, stem)`, never by zipping sorted file lists; a stem that lacks one
//! of its three files is an orphan, reported as a [`Warning`] naming the files that exist and the
//! ones that are missing.
//!
//! **Order** (the tutorial's, made reproducible): samples are grouped by split then domain
//! (`train` before `val`, `indoors` before `outdoor`); inside a group they are sorted by image
//! path and then shuffled with a ChaCha8 generator seeded by the seed (42 by default; the same
//! fresh generator for each group, so adding a domain never reorders another). [`split`] then
//! draws a seeded train/validation partition. Neither depends on the machine, the file system's
//! listing order or the number of threads.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use crate::npy::NpyArray;
use crate::{Error, Result};

use super::rng;

/// Suffix of a depth file: `<stem>_depth.npy`.
pub const DEPTH_SUFFIX: &str = "_depth.npy";
/// Suffix of a mask file: `<stem>_depth_mask.npy`.
pub const MASK_SUFFIX: &str = "_depth_mask.npy";
/// Extension of an image file: `<stem>.png`.
pub const IMAGE_SUFFIX: &str = ".png";

/// How deep [`DiodeIndex::scan`] descends below a domain folder (DIODE needs 2: scene, scan).
const MAX_WALK_DEPTH: usize = 6;

/// Stream constant mixed into the split seed, so that the split and the per-domain shuffle
/// draw different permutations from the same seed.
const SPLIT_STREAM: u64 = 0x0053_504C_4954; // "SPLIT"

/// One of DIODE's two domains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Domain {
    /// `indoors/`: scanner range up to about 50 m.
    Indoors,
    /// `outdoor/`: scanner range up to about 300 m, with sky.
    Outdoor,
}

impl Domain {
    /// Both domains, in DIODE's (and the index's) order.
    pub const ALL: [Domain; 2] = [Domain::Indoors, Domain::Outdoor];

    /// The folder name: `indoors` or `outdoor`.
    pub fn as_str(self) -> &'static str {
        match self {
            Domain::Indoors => "indoors",
            Domain::Outdoor => "outdoor",
        }
    }

    /// Parses a folder name (`indoors`/`outdoor`; `indoor` and `outdoors` are accepted too).
    pub fn parse(name: &str) -> Option<Domain> {
        match name {
            "indoors" | "indoor" => Some(Domain::Indoors),
            "outdoor" | "outdoors" => Some(Domain::Outdoor),
            _ => None,
        }
    }
}

impl fmt::Display for Domain {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Domain {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Domain::parse(s.trim()).ok_or_else(|| {
            Error::bad_input(format!("unknown DIODE domain {s:?}: expected indoors or outdoor"))
        })
    }
}

/// One DIODE view: its three files and where it sits in the tree.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sample {
    /// The shared file stem, e.g. `00019_00183_indoors_000_010`.
    pub stem: String,
    /// The split folder it was found under (`train`, `val`), or empty when unknown.
    pub split: String,
    /// Its domain.
    pub domain: Domain,
    /// `<stem>.png`.
    pub image: PathBuf,
    /// `<stem>_depth.npy`.
    pub depth: PathBuf,
    /// `<stem>_depth_mask.npy`.
    pub mask: PathBuf,
}

/// A non-fatal problem found while indexing or loading, with the file it concerns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Warning {
    /// The file (or folder) concerned.
    pub path: PathBuf,
    /// What is wrong with it.
    pub message: String,
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", crate::fsutil::shown(&self.path), self.message)
    }
}

/// Options for [`DiodeIndex::scan_with`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanOptions {
    /// Seed of the per-domain shuffle (default 42).
    pub seed: u64,
    /// Shuffle each domain after sorting (default true); false keeps the sorted order.
    pub shuffle: bool,
    /// Keep only these domains (default: all that exist).
    pub domains: Option<Vec<Domain>>,
}

impl Default for ScanOptions {
    fn default() -> Self {
        Self { seed: super::DEFAULT_SEED, shuffle: true, domains: None }
    }
}

/// An ordered list of paired DIODE samples.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DiodeIndex {
    root: PathBuf,
    samples: Vec<Sample>,
}

/// One `(split, domain)` folder to walk.
struct Group {
    split: String,
    domain: Domain,
    dir: PathBuf,
}

/// The three files of a stem, as found.
#[derive(Default)]
struct Found {
    image: Option<PathBuf>,
    depth: Option<PathBuf>,
    mask: Option<PathBuf>,
}

impl DiodeIndex {
    /// Indexes the DIODE tree at `root` (the dataset root, a split folder or a domain folder)
    /// with the default options: all domains, shuffled per domain with seed 42.
    ///
    /// Returns the index and the warnings (orphan files, unreadable folders). An empty dataset
    /// is an error.
    pub fn scan(root: impl AsRef<Path>) -> Result<(DiodeIndex, Vec<Warning>)> {
        Self::scan_with(root, &ScanOptions::default())
    }

    /// Indexes the DIODE tree at `root` with explicit options; see [`DiodeIndex::scan`].
    pub fn scan_with(
        root: impl AsRef<Path>,
        opts: &ScanOptions,
    ) -> Result<(DiodeIndex, Vec<Warning>)> {
        let root = root.as_ref();
        let meta = std::fs::metadata(root).map_err(|e| Error::io(root, e))?;
        if !meta.is_dir() {
            return Err(Error::dataset(root, "not a directory"));
        }
        let mut groups = find_groups(root)?;
        if let Some(keep) = &opts.domains {
            groups.retain(|g| keep.contains(&g.domain));
        }
        if groups.is_empty() {
            let wanted = match &opts.domains {
                Some(d) => d.iter().map(|d| d.as_str()).collect::<Vec<_>>().join(", "),
                None => "indoors, outdoor".into(),
            };
            return Err(Error::dataset(
                root,
                format!(
                    "not a DIODE folder: expected a dataset root with train/ or val/, a split \
                     folder with indoors/ or outdoor/, or a domain folder (looked for: {wanted})"
                ),
            ));
        }
        let mut warnings = Vec::new();
        let mut samples = Vec::new();
        let mut orphans = 0usize;
        // Folders already walked, by canonical path: a symlinked folder (`outdoor -> indoors`,
        // a loop back to the root) is read once, under the first name met in walk order.
        let mut visited: HashMap<PathBuf, PathBuf> = HashMap::new();
        // Image files already taken, by canonical path, so that no file is two samples.
        let mut taken: HashMap<PathBuf, PathBuf> = HashMap::new();
        for group in &groups {
            let mut found: BTreeMap<(PathBuf, String), Found> = BTreeMap::new();
            walk(&group.dir, 0, &mut found, &mut visited, &mut warnings);
            let mut items = Vec::new();
            for ((dir, stem), f) in found {
                match (f.image, f.depth, f.mask) {
                    (Some(image), Some(_), Some(_))
                        if !claim(&mut taken, &image, &mut warnings) => {}
                    (Some(image), Some(depth), Some(mask)) => items.push(Sample {
                        stem,
                        split: group.split.clone(),
                        domain: group.domain,
                        image,
                        depth,
                        mask,
                    }),
                    (image, depth, mask) => {
                        orphans += 1;
                        warnings.push(orphan_warning(&dir, &stem, image, depth, mask));
                    }
                }
            }
            items.sort_by(|a, b| a.image.cmp(&b.image));
            if opts.shuffle {
                rng::shuffle(&mut rng::seeded(opts.seed), &mut items);
            }
            samples.extend(items);
        }
        warn_duplicate_stems(&samples, &mut warnings);
        if samples.is_empty() {
            let dirs: Vec<String> = groups.iter().map(|g| g.dir.display().to_string()).collect();
            return Err(Error::dataset(
                root,
                format!(
                    "empty DIODE dataset: no complete sample (<stem>.png + <stem>_depth.npy + \
                     <stem>_depth_mask.npy) under {}; {orphans} incomplete stem(s)",
                    dirs.join(", ")
                ),
            ));
        }
        Ok((DiodeIndex { root: root.to_path_buf(), samples }, warnings))
    }

    /// Builds an index from samples already paired (e.g. a subset of another index).
    pub fn from_samples(root: impl Into<PathBuf>, samples: Vec<Sample>) -> DiodeIndex {
        DiodeIndex { root: root.into(), samples }
    }

    /// The folder the index was scanned from.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The samples, in index order.
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    /// Consumes the index, returning its samples.
    pub fn into_samples(self) -> Vec<Sample> {
        self.samples
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True when the index holds no sample (never the case for a scanned index).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Number of samples per domain, in [`Domain::ALL`] order.
    pub fn domain_counts(&self) -> Vec<(Domain, usize)> {
        Domain::ALL
            .iter()
            .map(|&d| (d, self.samples.iter().filter(|s| s.domain == d).count()))
            .filter(|&(_, n)| n > 0)
            .collect()
    }
}

/// A seeded train/validation split: `round(val_fraction · n)` samples go to validation, chosen
/// by a ChaCha8 permutation of the indices seeded with `seed`; both parts keep the input order.
/// Samples that share a stem count as one (n counts stems) and go to the same side.
///
/// The tutorial uses an 80/20 split (`val_fraction = 0.2`). The same inputs and seed give the
/// same split on every machine. `val_fraction` must lie in `[0, 1]`.
pub fn split(
    samples: &[Sample],
    val_fraction: f64,
    seed: u64,
) -> Result<(Vec<Sample>, Vec<Sample>)> {
    if !(0.0..=1.0).contains(&val_fraction) {
        return Err(Error::bad_input(format!(
            "validation fraction must be in [0, 1], got {val_fraction}"
        )));
    }
    // Samples that share a stem (copies of one view) are drawn as one unit, so that a view is
    // never on both sides. With unique stems, as in DIODE, the units are the samples.
    let mut unit_of_stem: HashMap<&str, usize> = HashMap::new();
    let unit: Vec<usize> = samples
        .iter()
        .map(|s| {
            let next = unit_of_stem.len();
            *unit_of_stem.entry(s.stem.as_str()).or_insert(next)
        })
        .collect();
    let n = unit_of_stem.len();
    let n_val = (((n as f64) * val_fraction).round() as usize).min(n);
    let mut perm: Vec<usize> = (0..n).collect();
    rng::shuffle(&mut rng::seeded(rng::mix(&[seed, SPLIT_STREAM])), &mut perm);
    let mut is_val = vec![false; n];
    for &i in perm.iter().take(n_val) {
        is_val[i] = true;
    }
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (s, u) in samples.iter().zip(unit) {
        if is_val[u] {
            val.push(s.clone());
        } else {
            train.push(s.clone());
        }
    }
    Ok((train, val))
}

/// Decides what `root` is and lists the `(split, domain)` folders below it.
fn find_groups(root: &Path) -> Result<Vec<Group>> {
    let name = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // A domain folder: `val/indoors`.
    if let Some(domain) = Domain::parse(&name) {
        let split = root
            .parent()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        return Ok(vec![Group { split, domain, dir: root.to_path_buf() }]);
    }
    let domains_in = |dir: &Path, split: &str| -> Vec<Group> {
        Domain::ALL
            .iter()
            .filter_map(|&d| {
                let p = dir.join(d.as_str());
                p.is_dir().then(|| Group { split: split.to_string(), domain: d, dir: p })
            })
            .collect()
    };
    // A split folder: `val/` holding `indoors/`, `outdoor/`.
    let here = domains_in(root, &name);
    if !here.is_empty() {
        return Ok(here);
    }
    // The dataset root: `train/`, `val/` (and any other split-like folder, sorted).
    let mut splits: Vec<String> = read_dir_sorted(root)?
        .into_iter()
        .filter(|p| p.is_dir())
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect();
    splits.sort_by_key(|s| match s.as_str() {
        "train" => (0, s.clone()),
        "val" => (1, s.clone()),
        _ => (2, s.clone()),
    });
    Ok(splits.iter().flat_map(|s| domains_in(&root.join(s), s)).collect())
}

fn read_dir_sorted(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        out.push(entry.path());
    }
    out.sort();
    Ok(out)
}

/// Records `image` as taken; false (with a warning) when the same file, reached through
/// another path (a symlink), is a sample already.
fn claim(taken: &mut HashMap<PathBuf, PathBuf>, image: &Path, warnings: &mut Vec<Warning>) -> bool {
    let key = std::fs::canonicalize(image).unwrap_or_else(|_| image.to_path_buf());
    match taken.get(&key) {
        Some(first) => {
            warnings.push(Warning {
                path: image.to_path_buf(),
                message: format!(
                    "skipped: the same file as {} (reached through a symbolic link)",
                    crate::fsutil::shown(first)
                ),
            });
            false
        }
        None => {
            taken.insert(key, image.to_path_buf());
            true
        }
    }
}

/// Warns once per stem that names more than one sample (copies under `train/` and `val/`, say):
/// they are kept, but a score over both counts that view twice.
fn warn_duplicate_stems(samples: &[Sample], warnings: &mut Vec<Warning>) {
    let mut by_stem: BTreeMap<&str, Vec<&Path>> = BTreeMap::new();
    for s in samples {
        by_stem.entry(&s.stem).or_default().push(&s.image);
    }
    for (stem, mut paths) in by_stem.into_iter().filter(|(_, p)| p.len() > 1) {
        paths.sort();
        let others: Vec<String> = paths[1..].iter().map(|p| crate::fsutil::shown(p)).collect();
        warnings.push(Warning {
            path: paths[0].to_path_buf(),
            message: format!(
                "stem {} also names {} other sample(s): {} (kept; they stay on one side of a \
                 train/validation split)",
                crate::fsutil::escape(stem),
                others.len(),
                others.join(", ")
            ),
        });
    }
}

/// Collects the DIODE files below `dir` by `(folder, stem)`.
fn walk(
    dir: &Path,
    depth: usize,
    found: &mut BTreeMap<(PathBuf, String), Found>,
    visited: &mut HashMap<PathBuf, PathBuf>,
    warnings: &mut Vec<Warning>,
) {
    if let Ok(canonical) = std::fs::canonicalize(dir) {
        if let Some(first) = visited.get(&canonical) {
            warnings.push(Warning {
                path: dir.to_path_buf(),
                message: format!(
                    "skipped: the same folder as {} (a symbolic link)",
                    crate::fsutil::shown(first)
                ),
            });
            return;
        }
        visited.insert(canonical, dir.to_path_buf());
    }
    let entries = match read_dir_sorted(dir) {
        Ok(e) => e,
        Err(e) => {
            warnings.push(Warning { path: dir.to_path_buf(), message: format!("skipped: {e}") });
            return;
        }
    };
    for path in entries {
        let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
            continue;
        };
        if name.starts_with('.') {
            continue; // hidden files, including our own atomic-write temporaries
        }
        if path.is_dir() {
            if depth < MAX_WALK_DEPTH {
                walk(&path, depth + 1, found, visited, warnings);
            }
            continue;
        }
        if !path.is_file() {
            warnings.push(Warning {
                path: path.clone(),
                message: "skipped: not a regular file (a FIFO, socket or device)".into(),
            });
            continue;
        }
        let key = |stem: &str| (dir.to_path_buf(), stem.to_string());
        if let Some(stem) = name.strip_suffix(MASK_SUFFIX) {
            found.entry(key(stem)).or_default().mask = Some(path);
        } else if let Some(stem) = name.strip_suffix(DEPTH_SUFFIX) {
            found.entry(key(stem)).or_default().depth = Some(path);
        } else if let Some(stem) = name.strip_suffix(IMAGE_SUFFIX) {
            found.entry(key(stem)).or_default().image = Some(path);
        }
    }
}

fn orphan_warning(
    dir: &Path,
    stem: &str,
    image: Option<PathBuf>,
    depth: Option<PathBuf>,
    mask: Option<PathBuf>,
) -> Warning {
    let names = [
        (format!("{stem}{IMAGE_SUFFIX}"), image.is_some()),
        (format!("{stem}{DEPTH_SUFFIX}"), depth.is_some()),
        (format!("{stem}{MASK_SUFFIX}"), mask.is_some()),
    ];
    let has: Vec<&str> = names.iter().filter(|n| n.1).map(|n| n.0.as_str()).collect();
    let missing: Vec<&str> = names.iter().filter(|n| !n.1).map(|n| n.0.as_str()).collect();
    // Name an existing file so that the user can find it.
    let path = image.or(depth).or(mask).unwrap_or_else(|| dir.join(stem));
    Warning {
        path,
        message: format!(
            "orphan sample skipped: has {}, missing {}",
            has.join(", "),
            missing.join(", ")
        ),
    }
}

/// One sample at full resolution, validated.
///
/// # Shapes
/// `image` is `height × width` RGB8; `depth` and `mask` are row-major `[height, width]`.
#[derive(Debug, Clone, PartialEq)]
pub struct RawSample {
    /// The sample's stem.
    pub stem: String,
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// The image as RGB8.
    pub image: image::RgbImage,
    /// Depth in metres (finite), `[height, width]`, with DIODE's trailing channel squeezed.
    pub depth: Vec<f32>,
    /// Validity, `[height, width]`: true where the mask file is `> 0`.
    pub mask: Vec<bool>,
}

impl RawSample {
    /// Number of valid pixels.
    pub fn valid_count(&self) -> usize {
        self.mask.iter().filter(|&&v| v).count()
    }
}

/// Loads and validates one sample at full resolution (for `show`, `eval` and preprocessing).
///
/// Errors name the offending file: an unreadable or corrupt image or `.npy`, a dtype other than
/// float32, a shape other than `[h, w, 1]` / `[h, w]` for depth or `[h, w]` (or `[h, w, 1]`)
/// for the mask, an image/depth/mask size mismatch, NaN or infinite depth or mask values, or a
/// mask without any valid pixel.
pub fn load_raw(sample: &Sample) -> Result<RawSample> {
    let image = decode_rgb(&sample.image)?;
    let (width, height) = (image.width() as usize, image.height() as usize);
    let depth = read_plane(&sample.depth)?;
    let depth = check_plane(&sample.depth, depth, "depth", height, width, &sample.image)?;
    if let Some(i) = depth.iter().position(|v| !v.is_finite()) {
        let bad = depth.iter().filter(|v| !v.is_finite()).count();
        return Err(Error::dataset(
            &sample.depth,
            format!(
                "{bad} non-finite depth value(s) (NaN or inf), the first at row {}, column {}",
                i / width,
                i % width
            ),
        ));
    }
    let mask = read_plane(&sample.mask)?;
    let mask = check_plane(&sample.mask, mask, "mask", height, width, &sample.image)?;
    if let Some(i) = mask.iter().position(|v| !v.is_finite()) {
        return Err(Error::dataset(
            &sample.mask,
            format!("non-finite mask value at row {}, column {}", i / width, i % width),
        ));
    }
    let mask: Vec<bool> = mask.iter().map(|&m| m > 0.0).collect();
    if !mask.iter().any(|&v| v) {
        return Err(Error::dataset(&sample.mask, "mask has no valid pixel"));
    }
    Ok(RawSample { stem: sample.stem.clone(), height, width, image, depth, mask })
}

/// Reads a `.npy` plane (any supported dtype, converted to f32; errors name the file).
fn read_plane(path: &Path) -> Result<NpyArray> {
    crate::npy::read_npy(path)
}

/// Decodes an image file to RGB8 (grey is replicated, alpha dropped, 16-bit scaled down).
pub(crate) fn decode_rgb(path: &Path) -> Result<image::RgbImage> {
    let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?;
    let reader = reader.with_guessed_format().map_err(|e| Error::io(path, e))?;
    let img =
        reader.decode().map_err(|e| Error::image(path, format!("cannot decode image: {e}")))?;
    if img.width() == 0 || img.height() == 0 {
        return Err(Error::image(path, "image has no pixels"));
    }
    Ok(img.into_rgb8())
}

/// Checks dtype and shape of a DIODE plane (`[h, w]` or `[h, w, 1]`) and returns its data.
fn check_plane(
    path: &Path,
    arr: NpyArray,
    what: &str,
    height: usize,
    width: usize,
    image: &Path,
) -> Result<Vec<f32>> {
    if arr.dtype != "<f4" && arr.dtype != ">f4" {
        return Err(Error::npy(
            path,
            format!("{what} must be float32 (<f4), found dtype {:?}", arr.dtype),
        ));
    }
    let (h, w) = match arr.shape.as_slice() {
        [h, w] | [h, w, 1] => (*h, *w),
        other => {
            return Err(Error::npy(
                path,
                format!("{what} must have shape [H, W, 1] or [H, W], found {other:?}"),
            ))
        }
    };
    if (h, w) != (height, width) {
        return Err(Error::dataset(
            path,
            format!(
                "{what} is {w}×{h} (W×H) but the image {} is {width}×{height}",
                image.display()
            ),
        ));
    }
    Ok(arr.data)
}

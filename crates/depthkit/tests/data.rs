//! DIODE data pipeline: pairing, orphans, empty datasets, split reproducibility, target parity
//! against numpy/cv2, mask handling, bad samples, the loader, and the synthetic generator.

mod common;

use std::path::{Path, PathBuf};

use candle::Device;
use depthkit::data::target::{load_sample, PreprocessConfig};
use depthkit::data::{
    generate, load_raw, split, BadSamplePolicy, ColorAugment, DiodeIndex, Domain, Loader,
    LoaderConfig, Sample, ScanOptions, SynthConfig,
};
use depthkit::npy::{read_npy, write_npy_f32};

/// Writes one DIODE sample of `w × h` into `dir`: a gradient image, `depth(x, y)` and
/// `valid(x, y)`.
fn write_sample(
    dir: &Path,
    stem: &str,
    w: usize,
    h: usize,
    depth: impl Fn(usize, usize) -> f32,
    valid: impl Fn(usize, usize) -> bool,
) {
    std::fs::create_dir_all(dir).unwrap();
    let img = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        image::Rgb([(x * 255 / w as u32) as u8, (y * 255 / h as u32) as u8, ((x + y) % 256) as u8])
    });
    img.save(dir.join(format!("{stem}.png"))).unwrap();
    let d: Vec<f32> = (0..w * h).map(|i| depth(i % w, i / w)).collect();
    let m: Vec<f32> = (0..w * h).map(|i| if valid(i % w, i / w) { 1.0 } else { 0.0 }).collect();
    write_npy_f32(&dir.join(format!("{stem}_depth.npy")), &[h, w, 1], &d).unwrap();
    write_npy_f32(&dir.join(format!("{stem}_depth_mask.npy")), &[h, w], &m).unwrap();
}

fn ramp(x: usize, y: usize) -> f32 {
    1.0 + 0.1 * x as f32 + 0.05 * y as f32
}

fn all(_: usize, _: usize) -> bool {
    true
}

/// A DIODE tree with `n` samples per domain under `root/val/<domain>/scene_0000k/scan_0000k`.
fn tree(root: &Path, n: usize) {
    for (di, domain) in ["indoors", "outdoor"].iter().enumerate() {
        for i in 0..n {
            let dir = root.join(format!("val/{domain}/scene_{di:05}/scan_{:05}", i % 2));
            write_sample(&dir, &format!("{di:05}_{i:05}_{domain}_000_000"), 12, 8, ramp, all);
        }
    }
}

#[test]
fn target_parity_with_numpy_cv2_reference() {
    let (index, warnings) = DiodeIndex::scan(common::fixtures("diode").join("data")).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(index.len(), 3);
    let refs = common::fixtures("diode").join("reference");
    let mut cases = 0;
    let (mut worst_img, mut worst_t) = (0f32, 0f32);
    for entry in std::fs::read_dir(&refs).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        let Some(base) = name.strip_suffix("_image.npy") else { continue };
        let (stem, size) = base.rsplit_once('_').unwrap();
        let (w, h) = size.split_once('x').unwrap();
        let cfg = PreprocessConfig { width: w.parse().unwrap(), height: h.parse().unwrap() };
        let sample = index.samples().iter().find(|s| s.stem == stem).unwrap();
        let ex = load_sample(sample, &cfg).unwrap();
        let image = read_npy(&refs.join(format!("{base}_image.npy"))).unwrap();
        let target = read_npy(&refs.join(format!("{base}_target.npy"))).unwrap();
        let mask = read_npy(&refs.join(format!("{base}_mask.npy"))).unwrap();
        assert_eq!(image.shape, vec![3, cfg.height, cfg.width]);
        // The resized mask is a threshold of exactly computed bilinear weights: bit-identical.
        assert_eq!(ex.mask, mask.data, "{base}: mask differs");
        let ei = common::max_abs_diff(&ex.image, &image.data);
        let et = common::max_abs_diff(&ex.target, &target.data);
        eprintln!(
            "{base}: image max |diff| {ei:e}, target max |diff| {et:e}, valid {}",
            ex.valid_count()
        );
        // float32 rounding only: a few ulps from cv2 summing in another order and from logf.
        assert!(ei <= 5e-7, "{base}: image max |diff| {ei}");
        assert!(et <= 1.5e-6, "{base}: target max |diff| {et}");
        worst_img = worst_img.max(ei);
        worst_t = worst_t.max(et);
        cases += 1;
    }
    assert_eq!(cases, 7);
    eprintln!("worst: image {worst_img:e}, target {worst_t:e}");
}

#[test]
fn max_depth_is_capped_and_targets_are_in_range() {
    let (index, _) = DiodeIndex::scan(common::fixtures("diode").join("data")).unwrap();
    let cfg = PreprocessConfig { width: 16, height: 16 };
    for s in index.samples() {
        let ex = load_sample(s, &cfg).unwrap();
        if s.domain == Domain::Outdoor {
            assert_eq!(ex.max_depth, 300.0, "P99 of the outdoor fixture exceeds 300 m");
        }
        let ln_m = ex.max_depth.ln();
        for (&t, &m) in ex.target.iter().zip(&ex.mask) {
            if m > 0.0 {
                assert!((0.1 - 1e-6..=ln_m + 1e-6).contains(&t), "{}: target {t}", s.stem);
            } else {
                assert_eq!(t, 0.0);
            }
        }
    }
}

#[test]
fn invalid_pixels_do_not_leak_into_targets() {
    // The same sample twice, with different garbage under the mask (below the 99th percentile,
    // so that m is unchanged): the targets and masks must be bit-identical.
    let tmp = tempfile::tempdir().unwrap();
    let valid = |x: usize, y: usize| !(8..20).contains(&x) || !(4..12).contains(&y);
    let a = tmp.path().join("a/val/indoors/scene_00000/scan_00000");
    let b = tmp.path().join("b/val/indoors/scene_00000/scan_00000");
    write_sample(&a, "s", 32, 24, |x, y| if valid(x, y) { ramp(x, y) } else { 0.0 }, valid);
    write_sample(
        &b,
        "s",
        32,
        24,
        |x, y| if valid(x, y) { ramp(x, y) } else { 0.3 + 0.01 * x as f32 },
        valid,
    );
    let cfg = PreprocessConfig { width: 13, height: 11 };
    let load = |root: PathBuf| {
        let (idx, _) = DiodeIndex::scan(root).unwrap();
        load_sample(&idx.samples()[0], &cfg).unwrap()
    };
    let ea = load(tmp.path().join("a"));
    let eb = load(tmp.path().join("b"));
    assert_eq!(ea.max_depth, eb.max_depth);
    assert_eq!(ea.target, eb.target);
    assert_eq!(ea.mask, eb.mask);
    assert!(ea.valid_count() > 0 && ea.valid_count() < 13 * 11);
    // Every valid target is a convex combination of valid source targets.
    let lo = ramp(0, 0).ln();
    let hi = ramp(31, 23).ln();
    for (&t, &m) in ea.target.iter().zip(&ea.mask) {
        if m > 0.0 {
            assert!(t >= lo - 1e-6 && t <= hi + 1e-6, "{t}");
        }
    }
}

#[test]
fn pairs_by_stem_and_reports_orphans() {
    let tmp = tempfile::tempdir().unwrap();
    let scan = tmp.path().join("val/indoors/scene_00001/scan_00002");
    // Stems whose sorted file lists would mis-pair if zipped: "a" lacks its mask.
    write_sample(&scan, "b", 6, 4, ramp, all);
    write_sample(&scan, "c", 6, 4, ramp, all);
    write_sample(&scan, "a", 6, 4, ramp, all);
    std::fs::remove_file(scan.join("a_depth_mask.npy")).unwrap();
    // A mask without image or depth, and an unrelated file.
    std::fs::write(scan.join("z_depth_mask.npy"), b"junk").unwrap();
    std::fs::write(scan.join("notes.txt"), b"hello").unwrap();
    let (index, warnings) = DiodeIndex::scan_with(
        tmp.path(),
        &ScanOptions { shuffle: false, ..ScanOptions::default() },
    )
    .unwrap();
    let stems: Vec<&str> = index.samples().iter().map(|s| s.stem.as_str()).collect();
    assert_eq!(stems, ["b", "c"]);
    for s in index.samples() {
        assert_eq!(s.depth, scan.join(format!("{}_depth.npy", s.stem)));
        assert_eq!(s.mask, scan.join(format!("{}_depth_mask.npy", s.stem)));
        assert_eq!((s.split.as_str(), s.domain), ("val", Domain::Indoors));
    }
    assert_eq!(warnings.len(), 2, "{warnings:?}");
    assert_eq!(warnings[0].path, scan.join("a.png"));
    assert!(warnings[0].message.contains("missing a_depth_mask.npy"), "{}", warnings[0]);
    assert_eq!(warnings[1].path, scan.join("z_depth_mask.npy"));
    assert!(warnings[1].message.contains("missing z.png, z_depth.npy"), "{}", warnings[1]);
}

#[test]
fn scans_root_split_or_domain() {
    let tmp = tempfile::tempdir().unwrap();
    tree(tmp.path(), 3);
    write_sample(&tmp.path().join("train/indoors/scene_00009/scan_00009"), "t", 6, 4, ramp, all);
    let count = |p: PathBuf| DiodeIndex::scan(p).unwrap().0.len();
    assert_eq!(count(tmp.path().to_path_buf()), 7);
    assert_eq!(count(tmp.path().join("val")), 6);
    assert_eq!(count(tmp.path().join("val/outdoor")), 3);
    let (idx, _) = DiodeIndex::scan(tmp.path()).unwrap();
    // train before val, indoors before outdoor
    let groups: Vec<(String, Domain)> =
        idx.samples().iter().map(|s| (s.split.clone(), s.domain)).collect();
    assert_eq!(groups[0], ("train".into(), Domain::Indoors));
    assert!(groups[1..4].iter().all(|g| *g == ("val".into(), Domain::Indoors)));
    assert!(groups[4..].iter().all(|g| *g == ("val".into(), Domain::Outdoor)));
    let only = ScanOptions { domains: Some(vec![Domain::Outdoor]), ..ScanOptions::default() };
    assert_eq!(DiodeIndex::scan_with(tmp.path().join("val"), &only).unwrap().0.len(), 3);
}

#[test]
fn empty_or_foreign_datasets_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(tmp.path().join("val/indoors/scene_00000/scan_00000")).unwrap();
    std::fs::write(tmp.path().join("val/indoors/scene_00000/scan_00000/x.png"), b"").unwrap();
    let err = DiodeIndex::scan(tmp.path()).unwrap_err().to_string();
    assert!(err.contains("empty DIODE dataset") && err.contains("1 incomplete"), "{err}");
    let other = tempfile::tempdir().unwrap();
    let err = DiodeIndex::scan(other.path()).unwrap_err().to_string();
    assert!(err.contains("not a DIODE folder"), "{err}");
    let err = DiodeIndex::scan(other.path().join("missing")).unwrap_err().to_string();
    assert!(err.contains("missing"), "{err}");
}

#[test]
fn order_and_split_are_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    tree(tmp.path(), 10);
    let stems = |idx: &DiodeIndex| idx.samples().iter().map(|s| s.stem.clone()).collect::<Vec<_>>();
    let a = DiodeIndex::scan(tmp.path()).unwrap().0;
    let b = DiodeIndex::scan(tmp.path()).unwrap().0;
    assert_eq!(stems(&a), stems(&b));
    let sorted =
        DiodeIndex::scan_with(tmp.path(), &ScanOptions { shuffle: false, ..Default::default() })
            .unwrap()
            .0;
    assert_ne!(stems(&a), stems(&sorted), "seed 42 shuffles each domain");
    // Domains are shuffled separately and concatenated.
    assert!(a.samples()[..10].iter().all(|s| s.domain == Domain::Indoors));
    let other = DiodeIndex::scan_with(tmp.path(), &ScanOptions { seed: 7, ..Default::default() })
        .unwrap()
        .0;
    assert_ne!(stems(&a), stems(&other));
    // The order for seed 42 is fixed on every machine (ChaCha8 + our own Fisher-Yates).
    let first: Vec<&str> = a.samples()[..3].iter().map(|s| &s.stem[6..11]).collect();
    let (train, val) = split(a.samples(), 0.2, 42).unwrap();
    assert_eq!((train.len(), val.len()), (16, 4));
    let (train2, val2) = split(a.samples(), 0.2, 42).unwrap();
    assert_eq!((&train, &val), (&train2, &val2));
    let (_, val3) = split(a.samples(), 0.2, 43).unwrap();
    assert_ne!(val, val3);
    let mut all: Vec<&Sample> = train.iter().chain(&val).collect();
    all.sort_by(|x, y| x.image.cmp(&y.image));
    all.dedup();
    assert_eq!(all.len(), 20);
    assert!(split(a.samples(), 1.5, 42).is_err());
    eprintln!(
        "seed-42 order starts with {first:?}; validation stems {:?}",
        val.iter().map(|s| &s.stem).collect::<Vec<_>>()
    );
}

#[test]
fn seed_42_order_is_pinned() {
    // Guards against any change of RNG or shuffle: the order must never change silently.
    let tmp = tempfile::tempdir().unwrap();
    tree(tmp.path(), 6);
    let idx = DiodeIndex::scan(tmp.path().join("val/indoors")).unwrap().0;
    let order: Vec<usize> = idx.samples().iter().map(|s| s.stem[6..11].parse().unwrap()).collect();
    let (_, val) = split(idx.samples(), 0.34, 42).unwrap();
    let val: Vec<usize> = val.iter().map(|s| s.stem[6..11].parse().unwrap()).collect();
    assert_eq!((order, val), (PINNED_ORDER.to_vec(), PINNED_VAL.to_vec()));
}

const PINNED_ORDER: [usize; 6] = [3, 5, 2, 0, 4, 1];
const PINNED_VAL: [usize; 2] = [5, 2];

/// Bad samples: every problem is a clear error naming the file, never a panic.
#[test]
fn bad_samples_are_named_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("val/indoors/scene_00000/scan_00000");
    let good = |stem: &str| write_sample(&dir, stem, 8, 6, ramp, all);
    for s in ["png", "npy", "dtype", "shape", "size", "nan", "empty", "ok"] {
        good(s);
    }
    std::fs::write(dir.join("png.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    std::fs::write(dir.join("npy_depth.npy"), b"\x93NUMPY\x01\x00garbage").unwrap();
    // float64 depth: encode by hand (write_npy_f32 only writes f32).
    let mut f64npy = b"\x93NUMPY\x01\x00".to_vec();
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (6, 8, 1), }";
    let mut header = header.to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    f64npy.extend_from_slice(&(header.len() as u16).to_le_bytes());
    f64npy.extend_from_slice(header.as_bytes());
    f64npy.extend(std::iter::repeat_n(0u8, 48 * 8));
    std::fs::write(dir.join("dtype_depth.npy"), f64npy).unwrap();
    write_npy_f32(&dir.join("shape_depth.npy"), &[6, 8, 2], &[1.0; 96]).unwrap();
    write_npy_f32(&dir.join("size_depth_mask.npy"), &[5, 8], &[1.0; 40]).unwrap();
    let mut d = vec![1.0f32; 48];
    d[13] = f32::NAN;
    write_npy_f32(&dir.join("nan_depth.npy"), &[6, 8, 1], &d).unwrap();
    write_npy_f32(&dir.join("empty_depth_mask.npy"), &[6, 8], &[0.0; 48]).unwrap();
    let (idx, _) = DiodeIndex::scan(tmp.path()).unwrap();
    let cfg = PreprocessConfig { width: 4, height: 4 };
    let expect = [
        ("png", "png.png", "cannot decode image"),
        ("npy", "npy_depth.npy", ".npy"),
        ("dtype", "dtype_depth.npy", "float32"),
        ("shape", "shape_depth.npy", "[6, 8, 2]"),
        ("size", "size_depth_mask.npy", "is 8×5"),
        (
            "nan",
            "nan_depth.npy",
            "non-finite depth value(s) (NaN or inf), the first at row 1, column 5",
        ),
        ("empty", "empty_depth_mask.npy", "no valid pixel"),
    ];
    for (stem, file, what) in expect {
        let s = idx.samples().iter().find(|s| s.stem == stem).unwrap();
        let err = load_sample(s, &cfg).unwrap_err().to_string();
        assert!(err.contains(file) && err.contains(what), "{stem}: {err}");
    }
    let ok = idx.samples().iter().find(|s| s.stem == "ok").unwrap();
    assert!(load_raw(ok).is_ok());

    // The loader skips them (default) with a message per sample, or fails.
    let lcfg = LoaderConfig { batch_size: 3, preprocess: cfg, workers: 2, ..Default::default() };
    let loader = Loader::new(idx.samples().to_vec(), lcfg.clone(), &Device::Cpu).unwrap();
    let mut epoch = loader.epoch(0);
    let batches: Vec<_> = epoch.by_ref().map(|b| b.unwrap()).collect();
    assert_eq!(batches.len(), 1);
    assert_eq!(batches[0].stems, ["ok"]);
    assert_eq!(epoch.skipped().len(), 7);
    assert!(epoch.skipped().iter().all(|s| s.message.contains(&s.stem)));
    let fail = LoaderConfig { policy: BadSamplePolicy::Fail, ..lcfg };
    let loader = Loader::new(idx.samples().to_vec(), fail, &Device::Cpu).unwrap();
    let results: Vec<_> = loader.epoch(0).collect();
    assert!(results.last().unwrap().is_err());
}

#[test]
fn loader_batches_are_deterministic_and_bounded() {
    let tmp = tempfile::tempdir().unwrap();
    tree(tmp.path(), 7);
    let (idx, _) = DiodeIndex::scan(tmp.path()).unwrap();
    let cfg = LoaderConfig {
        batch_size: 4,
        preprocess: PreprocessConfig { width: 6, height: 5 },
        workers: 1,
        prefetch_batches: 1,
        flip: true,
        ..Default::default()
    };
    let collect = |cfg: &LoaderConfig, epoch: u64| {
        let loader = Loader::new(idx.samples().to_vec(), cfg.clone(), &Device::Cpu).unwrap();
        assert_eq!(loader.batches_per_epoch(), 4);
        loader.epoch(epoch).map(|b| b.unwrap()).collect::<Vec<_>>()
    };
    let one = collect(&cfg, 0);
    let three = collect(&LoaderConfig { workers: 3, prefetch_batches: 2, ..cfg.clone() }, 0);
    assert_eq!(one.len(), 4);
    assert_eq!(one[0].images.dims(), [4, 3, 5, 6]);
    assert_eq!(one[0].targets.dims(), [4, 1, 5, 6]);
    assert_eq!(one[0].masks.dims(), [4, 1, 5, 6]);
    assert_eq!(one[3].images.dims(), [2, 3, 5, 6]);
    for (a, b) in one.iter().zip(&three) {
        assert_eq!(a.stems, b.stems);
        let (ia, ib) = (a.images.flatten_all().unwrap(), b.images.flatten_all().unwrap());
        assert_eq!(ia.to_vec1::<f32>().unwrap(), ib.to_vec1::<f32>().unwrap());
    }
    let next = collect(&cfg, 1);
    let stems =
        |bs: &[depthkit::data::Batch]| bs.iter().flat_map(|b| b.stems.clone()).collect::<Vec<_>>();
    assert_ne!(stems(&one), stems(&next), "each epoch is reshuffled");
    let mut sorted = stems(&one);
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), 14);
    // Flips: every sample is either the plain example or its mirror, and both occur.
    let plain = PreprocessConfig { width: 6, height: 5 };
    let (mut flipped, mut kept) = (0, 0);
    for b in &one {
        let imgs = b.images.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (k, stem) in b.stems.iter().enumerate() {
            let s = idx.samples().iter().find(|s| &s.stem == stem).unwrap();
            let mut ex = load_sample(s, &plain).unwrap();
            let got = &imgs[k * 90..(k + 1) * 90];
            if got == ex.image.as_slice() {
                kept += 1;
            } else {
                ex.flip_horizontal();
                assert_eq!(got, ex.image.as_slice());
                flipped += 1;
            }
        }
    }
    assert!(flipped > 0 && kept > 0, "flipped {flipped}, kept {kept}");
    // Dropping an epoch half-way stops its workers.
    let loader = Loader::new(idx.samples().to_vec(), cfg, &Device::Cpu).unwrap();
    let mut e = loader.epoch(2);
    assert!(e.next().is_some());
    drop(e);
}

#[test]
fn colour_augmentation_is_seeded_changes_only_images_and_leaves_flips_alone() {
    let tmp = tempfile::tempdir().unwrap();
    tree(tmp.path(), 7);
    let (idx, _) = DiodeIndex::scan(tmp.path()).unwrap();
    let plain = LoaderConfig {
        batch_size: 4,
        preprocess: PreprocessConfig { width: 6, height: 5 },
        workers: 1,
        flip: true,
        ..Default::default()
    };
    let color = LoaderConfig { color: ColorAugment::STANDARD, ..plain.clone() };
    let collect = |cfg: &LoaderConfig, epoch: u64| {
        let loader = Loader::new(idx.samples().to_vec(), cfg.clone(), &Device::Cpu).unwrap();
        loader.epoch(epoch).map(|b| b.unwrap()).collect::<Vec<_>>()
    };
    let flat = |t: &candle::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (p, c) = (collect(&plain, 0), collect(&color, 0));
    let c3 = collect(&LoaderConfig { workers: 3, ..color.clone() }, 0);
    let c_next = collect(&color, 1);
    let (mut changed, mut same) = (0, 0);
    for ((a, b), b3) in p.iter().zip(&c).zip(&c3) {
        // The same order, flips, targets and masks; only (some) images change.
        assert_eq!(a.stems, b.stems);
        assert_eq!(flat(&a.targets), flat(&b.targets));
        assert_eq!(flat(&a.masks), flat(&b.masks));
        assert_eq!(flat(&b.images), flat(&b3.images), "any number of workers");
        let (ia, ib) = (flat(&a.images), flat(&b.images));
        assert!(ib.iter().all(|v| (0.0..=1.0).contains(v)));
        for k in 0..a.stems.len() {
            if ia[k * 90..(k + 1) * 90] == ib[k * 90..(k + 1) * 90] {
                same += 1;
            } else {
                changed += 1;
            }
        }
    }
    assert!(changed > 0 && same > 0, "changed {changed}, same {same}");
    let all =
        |bs: &[depthkit::data::Batch]| bs.iter().flat_map(|b| flat(&b.images)).collect::<Vec<_>>();
    assert_eq!(all(&c), all(&collect(&color, 0)), "the same epoch gives the same transforms");
    assert_ne!(all(&c), all(&c_next));
    let bad = LoaderConfig { color: ColorAugment { hue: 0.9, ..ColorAugment::STANDARD }, ..plain };
    let err = Loader::new(idx.samples().to_vec(), bad, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("color.hue"), "{err}");
}

fn files_of(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn synth_writes_diode_layout_deterministically() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = |out: PathBuf, seed: u64| SynthConfig {
        out,
        split: "val".into(),
        domains: vec![Domain::Indoors, Domain::Outdoor],
        scenes: 1,
        scans_per_scene: 1,
        images_per_scan: 2,
        width: 40,
        height: 30,
        seed,
    };
    let a = tmp.path().join("a");
    let report = generate(&cfg(a.clone(), 5)).unwrap();
    assert_eq!(report.samples, 4);
    // Same seed, a different thread pool: identical bytes.
    let b = tmp.path().join("b");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| generate(&cfg(b.clone(), 5))).unwrap();
    let (fa, fb) = (files_of(&a), files_of(&b));
    assert_eq!(fa.len(), 12);
    assert!(fa == fb, "two runs with the same seed differ");
    let c = tmp.path().join("c");
    generate(&cfg(c.clone(), 6)).unwrap();
    assert!(files_of(&c) != fa, "another seed gives other data");
    // The layout and formats are DIODE's.
    assert!(a.join("val/indoors/scene_00000/scan_00000/00000_00000_indoors_001_000.png").is_file());
    assert!(a
        .join("val/outdoor/scene_00001/scan_00001/00001_00001_outdoor_000_000_depth_mask.npy")
        .is_file());
    let (idx, warnings) = DiodeIndex::scan(&a).unwrap();
    assert!(warnings.is_empty());
    assert_eq!(idx.domain_counts(), vec![(Domain::Indoors, 2), (Domain::Outdoor, 2)]);
    let mut outdoor_valid = Vec::new();
    for s in idx.samples() {
        assert_eq!(read_npy(&s.depth).unwrap().shape, vec![30, 40, 1]);
        assert_eq!(read_npy(&s.mask).unwrap().shape, vec![30, 40]);
        let raw = load_raw(s).unwrap();
        let valid = raw.valid_count() as f32 / (40.0 * 30.0);
        for (&d, &m) in raw.depth.iter().zip(&raw.mask) {
            assert!(if m { d > 0.0 && d <= 300.0 } else { d == 0.0 });
        }
        match s.domain {
            Domain::Indoors => assert!(valid > 0.9, "{}: {valid}", s.stem),
            Domain::Outdoor => outdoor_valid.push(valid),
        }
    }
    // Outdoors the sky is masked out (a view may look at the ground and a building only).
    assert!(outdoor_valid.iter().any(|&v| v < 0.9), "{outdoor_valid:?}");
    // Refuses a non-empty output folder.
    let err = generate(&cfg(a.clone(), 5)).unwrap_err().to_string();
    assert!(err.contains("not empty"), "{err}");
}

/// A symlinked folder is read once, under its first name: no sample counted twice, none filed
/// under the link's domain, none on both sides of the split.
#[cfg(unix)]
#[test]
fn symlinked_folders_and_duplicate_stems_never_double_count() {
    let tmp = tempfile::tempdir().unwrap();
    tree(tmp.path(), 6);
    let val = tmp.path().join("val");
    std::fs::rename(val.join("outdoor"), tmp.path().join("outdoor-moved")).unwrap();
    std::os::unix::fs::symlink("indoors", val.join("outdoor")).unwrap();
    std::os::unix::fs::symlink("..", val.join("indoors/scene_00000/loop")).unwrap();
    let (idx, warnings) = DiodeIndex::scan(tmp.path()).unwrap();
    assert_eq!(idx.len(), 6, "{warnings:?}");
    assert!(idx.samples().iter().all(|s| s.domain == Domain::Indoors));
    assert!(warnings.iter().any(|w| w.message.contains("symbolic link")), "{warnings:?}");

    // Copies of the same views under train/: kept, reported, and split as one unit each.
    let copy = tmp.path().join("train/indoors/scene_00000/scan_00000");
    for s in idx.samples().iter().take(3) {
        write_sample(&copy, &s.stem, 12, 8, ramp, all);
    }
    let (idx, warnings) = DiodeIndex::scan(tmp.path()).unwrap();
    assert_eq!(idx.len(), 9);
    let dups = warnings.iter().filter(|w| w.message.contains("other sample")).count();
    assert_eq!(dups, 3, "{warnings:?}");
    for seed in 0..20 {
        let (train, val) = split(idx.samples(), 0.3, seed).unwrap();
        assert_eq!(train.len() + val.len(), 9);
        assert!(train.iter().all(|t| val.iter().all(|v| v.stem != t.stem)), "seed {seed}");
    }
}

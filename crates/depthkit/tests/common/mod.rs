//! Helpers shared by the library's integration tests (`mod common;` in each): fixture paths,
//! error measures, hashes, and the Depth Anything fixtures' computed inputs and sampled outputs.
//!
//! Each test binary uses a part of this module, so unused items are allowed here.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use candle::{DType, Device, Tensor};
use serde_json::Value;
use sha2::{Digest, Sha256};

// ---------------------------------------------------------------------------------------------
// Paths and files

/// `tests/fixtures/<sub>`.
pub fn fixtures(sub: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(sub)
}

/// `tests/fixtures/depth_anything`, made by `scripts/reference/export_depth_anything.py`.
pub fn depth_anything() -> PathBuf {
    fixtures("depth_anything")
}

/// A tiny Depth Anything model folder (`tiny-relative`, `tiny-metric`, `micro-relative`, ...).
pub fn tiny_model(name: &str) -> PathBuf {
    depth_anything().join("models").join(name)
}

pub fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `tests/fixtures/<sub>/manifest.json`.
pub fn manifest(sub: &str) -> Value {
    read_json(&fixtures(sub).join("manifest.json"))
}

// ---------------------------------------------------------------------------------------------
// Error measures

/// max |a − b| over two slices of equal length.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
}

/// max |a − b| / max |b|.
pub fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    let num = max_abs_diff(a, b);
    let den = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
    num / den
}

/// max |t| of a tensor of any float dtype, in f64.
pub fn tensor_max_abs(t: &Tensor) -> f64 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// max |ours − theirs| / max |theirs| of two tensors of the same shape, in f64.
pub fn tensor_rel_err(ours: &Tensor, theirs: &Tensor) -> f64 {
    assert_eq!(ours.dims(), theirs.dims());
    let d = tensor_max_abs(
        &(ours.to_dtype(DType::F64).unwrap() - theirs.to_dtype(DType::F64).unwrap()).unwrap(),
    );
    d / tensor_max_abs(theirs).max(f64::MIN_POSITIVE)
}

/// [`gradient_errors`] reported on stderr and asserted within `tol`, messages prefixed by
/// `label` (empty for none).
pub fn assert_gradients(
    label: &str,
    manifest: &serde_json::Value,
    expected: &std::collections::HashMap<String, Tensor>,
    vars: &[(String, candle::Var)],
    grads: &candle::backprop::GradStore,
    tol: f64,
) {
    let (selected, all) = gradient_errors(manifest, expected, vars, grads);
    eprintln!("{label}selected gradients: worst relative error {:e} ({})", selected.0, selected.1);
    assert!(selected.0 <= tol, "{label}gradient {} relative error {}", selected.1, selected.0);
    eprintln!(
        "{label}all {} gradients (L1, L2): worst relative error {:e} ({})",
        vars.len(),
        all.0,
        all.1
    );
    assert!(all.0 <= tol, "{label}gradient norm of {} relative error {}", all.1, all.0);
}

/// The worst relative error of a fixture's gradients against `grads`: the `selected` ones in
/// full (`grad.NAME` in `expected`), and every variable's L2 norm and L1 sum against
/// `grad_stats` (`l2`, `abs_sum`), as `(selected, all)` with the variable's name.
pub fn gradient_errors(
    manifest: &serde_json::Value,
    expected: &std::collections::HashMap<String, Tensor>,
    vars: &[(String, candle::Var)],
    grads: &candle::backprop::GradStore,
) -> ((f64, String), (f64, String)) {
    let grad = |name: &str, var: &candle::Var| {
        grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"))
            .to_dtype(DType::F64)
            .unwrap()
    };
    let worse = |w: &mut (f64, String), err: f64, name: &str| {
        if err > w.0 {
            *w = (err, name.to_string());
        }
    };
    let mut selected = (0f64, String::new());
    for name in manifest["selected"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()) {
        let var = &vars.iter().find(|(n, _)| n == name).unwrap().1;
        worse(
            &mut selected,
            tensor_rel_err(&grad(name, var), &expected[&format!("grad.{name}")]),
            name,
        );
    }
    let stats = manifest["grad_stats"].as_object().unwrap();
    assert_eq!(stats.len(), vars.len(), "one gradient per parameter");
    let mut all = (0f64, String::new());
    for (name, var) in vars {
        let (g, s) = (grad(name, var), &stats[name]);
        let l2 = g.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f64>().unwrap();
        let l1 = g.abs().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
        for (ours, theirs) in
            [(l2, s["l2"].as_f64().unwrap()), (l1, s["abs_sum"].as_f64().unwrap())]
        {
            worse(&mut all, (ours - theirs).abs() / theirs.abs().max(f64::MIN_POSITIVE), name);
        }
    }
    (selected, all)
}

/// The fixture scripts' `hash_uniform`: `n` values of u in [0, 1) for the tensor `name`.
pub fn hash_uniform(name: &str, seed: u64, n: usize) -> impl Iterator<Item = f64> {
    let key = fnv1a64(name.as_bytes()) ^ seed;
    (1..=n as u64).map(move |i| {
        let mut z = key.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 * 2f64.powi(-53)
    })
}

/// The initial parameters a fixture script made by hash (its manifest's `init_spec`: per
/// tensor `offset + scale · (2u − 1)`, in float64, with `init.seed`), in `dtype`.
pub fn hashed_init(m: &Value, dtype: DType) -> std::collections::HashMap<String, Tensor> {
    let seed = m["init"]["seed"].as_u64().unwrap();
    let mut out = std::collections::HashMap::new();
    for spec in m["init_spec"].as_array().unwrap() {
        let name = spec["name"].as_str().unwrap();
        let shape: Vec<usize> = spec["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let (offset, scale) = (spec["offset"].as_f64().unwrap(), spec["scale"].as_f64().unwrap());
        let vals: Vec<f64> = hash_uniform(name, seed, shape.iter().product())
            .map(|u| offset + scale * (2.0 * u - 1.0))
            .collect();
        let t = Tensor::from_vec(vals, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
        out.insert(name.to_string(), t);
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Hashes

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The sha256 of `bytes`, as lowercase hex (what the export scripts record).
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// The little-endian bytes of f32 values (numpy's `<f4`).
pub fn f32_le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// 64-bit FNV-1a.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// FNV-1a of the little-endian bytes of f32 values, as 16 hex digits.
pub fn fnv1a64_f32_hex(values: &[f32]) -> String {
    format!("{:016x}", fnv1a64(&f32_le_bytes(values)))
}

// ---------------------------------------------------------------------------------------------
// Depth Anything fixtures: computed model inputs

/// The export script's `mix32`: an integer hash of a u32.
pub fn mix32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The export script's `input_pattern`: element i is (b0+b1+b2+b3 − 510) / 128, b0..b3 the bytes
/// of `mix32(i ^ mix32(seed))`. Exact in f32 (and f16).
pub fn input_pattern(n: usize, seed: u32) -> Vec<f32> {
    let key = mix32(seed);
    (0..n)
        .map(|i| {
            let i = u32::try_from(i).expect("index fits u32");
            let s: i32 = mix32(i ^ key).to_le_bytes().iter().map(|&b| i32::from(b)).sum();
            (s - 510) as f32 / 128.0
        })
        .collect()
}

/// The model-only input of `case` (`manifest.cases.forward_inputs`), computed and checked
/// against the sha256 of the values the script fed to the model.
pub fn forward_input(manifest: &Value, case: &str) -> Tensor {
    let entry = &manifest["cases"]["forward_inputs"][case];
    let shape = usizes(&entry["shape"]);
    let seed = u32::try_from(entry["seed"].as_u64().unwrap()).unwrap();
    let values = input_pattern(shape.iter().product(), seed);
    assert_eq!(
        sha256_hex(&f32_le_bytes(&values)),
        entry["pixel_values_sha256"].as_str().unwrap(),
        "{case}: the computed input differs from the script's (first values {:?}, want {})",
        &values[..8],
        entry["first"]
    );
    Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
}

pub fn usizes(v: &Value) -> Vec<usize> {
    v.as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect()
}

// ---------------------------------------------------------------------------------------------
// Depth Anything fixtures: sampled model outputs

/// A model output recorded by the export script's `save_sample`: its shape and whole-array
/// statistics, and its values at the sample positions (full rows and columns plus a strided
/// grid over the last two dimensions).
pub struct Sampled {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
    pub abs_max: f32,
    rows: Vec<usize>,
    cols: Vec<usize>,
    stride: usize,
    stats: Value,
}

/// The statistics the script records, in the order compared.
const STATS: [&str; 7] = ["min", "max", "mean", "std", "p01", "p50", "p99"];

impl Sampled {
    /// Reads the manifest entry `entry` of a case whose files are in `dir`.
    pub fn read(dir: &Path, entry: &Value) -> Self {
        let sample = &entry["sample"];
        let file = dir.join(sample["file"].as_str().unwrap());
        let values = depthkit::npy::read_npy(&file).unwrap().data;
        assert_eq!(values.len() as u64, sample["count"].as_u64().unwrap(), "{}", file.display());
        let s = Self {
            shape: usizes(&entry["shape"]),
            values,
            abs_max: entry["abs_max"].as_f64().unwrap() as f32,
            rows: usizes(&sample["rows"]),
            cols: usizes(&sample["cols"]),
            stride: sample["stride"].as_u64().unwrap() as usize,
            stats: entry.clone(),
        };
        assert_eq!(s.positions().len(), s.values.len(), "{}: sample positions", file.display());
        s
    }

    /// Flat indices into the whole array of the sampled values, in the script's order: leading
    /// dimensions outermost, then row-major over the positions of the last two.
    pub fn positions(&self) -> Vec<usize> {
        let (h, w) = (self.shape[self.shape.len() - 2], self.shape[self.shape.len() - 1]);
        let planes: usize = self.shape[..self.shape.len() - 2].iter().product();
        let mut out = Vec::new();
        for p in 0..planes {
            for y in 0..h {
                for x in 0..w {
                    let on_grid = y % self.stride == 0 && x % self.stride == 0;
                    if on_grid || self.rows.contains(&y) || self.cols.contains(&x) {
                        out.push((p * h + y) * w + x);
                    }
                }
            }
        }
        out
    }

    /// The relative error of a whole output `got` (flattened, of `self.shape`) against the
    /// recorded one: max |got − want| / max |want| over the sampled values, and |s(got) − s(want)|
    /// / max |want| for each whole-array statistic s (min, max, mean, std, p01, p50, p99). Each of
    /// those statistics moves by at most max |got − want| when the values do, so this is at most
    /// the relative error over all values.
    pub fn rel_err(&self, got: &[f32]) -> f32 {
        assert_eq!(got.len(), self.shape.iter().product::<usize>(), "length mismatch");
        let taken: Vec<f32> = self.positions().iter().map(|&i| got[i]).collect();
        let sample_err = max_abs_diff(&taken, &self.values) / self.abs_max;
        let ours = stats(got);
        let stat_err = STATS
            .iter()
            .zip(ours)
            .map(|(k, v)| (v - self.stats[k].as_f64().unwrap()).abs())
            .fold(0f64, f64::max)
            / f64::from(self.abs_max);
        sample_err.max(stat_err as f32)
    }
}

/// min, max, mean, std (population), p01, p50, p99 (numpy's linear percentile) in f64.
pub fn stats(values: &[f32]) -> [f64; 7] {
    let mut v: Vec<f64> = values.iter().map(|&x| f64::from(x)).collect();
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    let pct = |q: f64| {
        let at = q / 100.0 * (n - 1.0);
        let lo = at.floor() as usize;
        let hi = (lo + 1).min(v.len() - 1);
        v[lo] + (v[hi] - v[lo]) * (at - lo as f64)
    };
    [v[0], v[v.len() - 1], mean, var.sqrt(), pct(1.0), pct(50.0), pct(99.0)]
}

// ---------------------------------------------------------------------------------------------
// Trainable models

/// The Depth Anything model in `dir` (`config.json`, `model.safetensors`) with every tensor of
/// the checkpoint a trainable variable of `dtype` in a `VarMap` under the checkpoint's names,
/// and the checkpoint's tensor count (a model that asked for any other name would have added
/// it to the map, zero-initialised).
pub fn trainable_model(
    dir: &Path,
    dtype: DType,
) -> (depthkit::models::DepthAnythingV2, candle_nn::VarMap, usize) {
    trainable_model_as(dir, dtype, |_| {})
}

/// [`trainable_model`] with its configuration edited first (e.g. the other head).
pub fn trainable_model_as(
    dir: &Path,
    dtype: DType,
    edit: impl FnOnce(&mut depthkit::models::DepthAnythingConfig),
) -> (depthkit::models::DepthAnythingV2, candle_nn::VarMap, usize) {
    use depthkit::models::{DepthAnythingConfig, DepthAnythingV2};
    let mut config = DepthAnythingConfig::from_file(&dir.join("config.json")).unwrap();
    edit(&mut config);
    let tensors = candle::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let varmap = candle_nn::VarMap::new();
    {
        let mut data = varmap.data().lock().unwrap();
        for (k, t) in &tensors {
            let v = candle::Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap();
            data.insert(k.clone(), v);
        }
    }
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu);
    let model = DepthAnythingV2::new(&config, vb).unwrap();
    (model, varmap, tensors.len())
}

//! `depthkit._native`: the Rust half of the `depthkit` Python package.
//!
//! The Python half (`python/depthkit/__init__.py`) turns what users pass (paths, PIL images,
//! arrays) into what this module takes (paths, encoded bytes, `H × W × 3` uint8 arrays) and
//! wraps the results. Everything here releases the GIL while it computes, turns every depthkit
//! error into a Python exception with depthkit's message, and catches panics, so that none
//! reaches the interpreter.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use depthkit::device::DeviceChoice;
use depthkit::eval::{Alignment, PredKind};
use depthkit::metrics::DepthRange;
use depthkit::ops::Precision;
use depthkit::pipeline::{DepthMap, LoadOptions};
use depthkit::{DepthKind, Error, ImageLimits, Predictor};
use image::RgbImage;
use numpy::ndarray::{Array2, Array4};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArray4, PyArrayMethods, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::{
    PyException, PyFileExistsError, PyFileNotFoundError, PyOSError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyString};

create_exception!(
    _native,
    DepthkitError,
    PyException,
    "A depthkit error that is not about a missing file or a bad argument: a model that cannot \
     be loaded, a checkpoint that does not match, a hub failure, an internal error."
);

/// A depthkit error as the Python exception a Python user expects.
fn py_err(e: Error) -> PyErr {
    let msg = format!("{e}");
    match &e {
        Error::Io { cause, .. } if cause.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(msg)
        }
        Error::Io { .. } => PyOSError::new_err(msg),
        Error::Image { .. }
        | Error::Npy { .. }
        | Error::Shape { .. }
        | Error::BadInput(_)
        | Error::Alignment { .. } => PyValueError::new_err(msg),
        _ => DepthkitError::new_err(msg),
    }
}

/// Runs `f`, turning a panic into a `DepthkitError` (a panic would abort the interpreter or
/// surface as pyo3's `PanicException`, which is not an `Exception`).
fn guarded<T>(what: &str, f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let detail = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("no message");
            Err(DepthkitError::new_err(format!(
                "{what}: internal error ({detail}); please report it"
            )))
        }
    }
}

/// One image as the Python half hands it over.
enum Input {
    Path(PathBuf),
    Encoded(Vec<u8>),
    Pixels(RgbImage),
}

impl Input {
    /// Takes a `str` (a path), `bytes` (an encoded file) or an `H × W × 3` uint8 array (any
    /// strides: a C-contiguous one is read as one slice). The pixels are copied while the GIL
    /// is held: computing runs without it, when another thread could write into the array.
    fn from_py(item: &Bound<'_, PyAny>, index: usize) -> PyResult<Self> {
        if let Ok(s) = item.cast::<PyString>() {
            return Ok(Input::Path(PathBuf::from(s.to_cow()?.into_owned())));
        }
        if let Ok(b) = item.cast::<PyBytes>() {
            return Ok(Input::Encoded(b.as_bytes().to_vec()));
        }
        let Ok(array) = item.cast::<PyArray3<u8>>() else {
            return Err(PyValueError::new_err(format!(
                "image {index}: expected a path, encoded bytes, a PIL image or an H x W x 3 \
                 uint8 numpy array, got {}",
                item.get_type().name()?
            )));
        };
        let array = array.readonly();
        let &[h, w, c] = array.shape() else { unreachable!("a 3-D array has three dimensions") };
        if c != 3 || h == 0 || w == 0 {
            return Err(PyValueError::new_err(format!(
                "image {index}: expected an H x W x 3 RGB array, got shape ({h}, {w}, {c})"
            )));
        }
        let (Ok(hh), Ok(ww)) = (u32::try_from(h), u32::try_from(w)) else {
            return Err(PyValueError::new_err(format!("image {index}: {h} x {w} is too large")));
        };
        let bytes = match array.as_slice() {
            Ok(s) => s.to_vec(),
            Err(_) => array.as_array().iter().copied().collect(),
        };
        let image = RgbImage::from_raw(ww, hh, bytes)
            .ok_or_else(|| PyValueError::new_err(format!("image {index}: size mismatch")))?;
        Ok(Input::Pixels(image))
    }

    fn decode(self, limits: &ImageLimits, index: usize) -> depthkit::Result<RgbImage> {
        match self {
            Input::Path(p) => depthkit::load_rgb(&p, limits),
            Input::Encoded(bytes) => {
                let name = PathBuf::from(format!("<bytes of image {index}>"));
                depthkit::image_io::load_rgb_from_memory(&bytes, &name, limits)
            }
            Input::Pixels(image) => {
                let pixels = u64::from(image.width()) * u64::from(image.height());
                if pixels > limits.max_pixels {
                    return Err(Error::Image {
                        path: PathBuf::from(format!("<array of image {index}>")),
                        message: format!(
                            "{} x {} is {pixels} pixels, more than the limit of {} \
                             (max_image_pixels)",
                            image.width(),
                            image.height(),
                            limits.max_pixels
                        ),
                    });
                }
                Ok(image)
            }
        }
    }
}

/// A loaded model: a Depth Anything V2 checkpoint or a `depthkit train` run.
#[pyclass(frozen, module = "depthkit._native", name = "Model")]
struct Model {
    predictor: Predictor,
    /// The model's own threads, when asked for; the process-wide pool otherwise.
    pool: Option<rayon::ThreadPool>,
    limits: ImageLimits,
}

impl Model {
    fn run<T: Send>(&self, f: impl FnOnce() -> T + Send) -> T {
        match &self.pool {
            Some(pool) => pool.install(f),
            None => f(),
        }
    }
}

fn depth_array<'py>(py: Python<'py>, d: DepthMap) -> PyResult<Bound<'py, PyArray2<f32>>> {
    // The values move into numpy without a copy.
    let a = Array2::from_shape_vec((d.height, d.width), d.data)
        .map_err(|e| DepthkitError::new_err(format!("depth map shape: {e}")))?;
    Ok(a.into_pyarray(py))
}

#[pymethods]
impl Model {
    /// Loads a model: a hub id (`org/name[@revision]`), a local folder with config.json and
    /// model.safetensors, an original `.pth` checkpoint, or a `depthkit train` run folder.
    #[staticmethod]
    #[pyo3(signature = (spec, device = "cpu", threads = None, dtype = "f32", max_image_pixels = None))]
    fn open(
        py: Python<'_>,
        spec: &str,
        device: &str,
        threads: Option<usize>,
        dtype: &str,
        max_image_pixels: Option<u64>,
    ) -> PyResult<Model> {
        let choice: DeviceChoice = device.parse().map_err(PyValueError::new_err)?;
        let precision = match dtype {
            "f32" | "float32" => Precision::F32,
            "bf16" | "bfloat16" => Precision::Bf16.resolved(),
            other => {
                return Err(PyValueError::new_err(format!(
                    "dtype {other:?}: expected \"f32\" or \"bf16\""
                )))
            }
        };
        let pool = match threads {
            None => None,
            Some(0) => return Err(PyValueError::new_err("threads must be at least 1")),
            Some(n) => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n.min(std::thread::available_parallelism().map_or(n, |c| c.get())))
                    .thread_name(|i| format!("depthkit-{i}"))
                    .build()
                    .map_err(|e| DepthkitError::new_err(format!("threads: {e}")))?,
            ),
        };
        let mut limits = ImageLimits::default();
        if let Some(n) = max_image_pixels {
            limits.max_pixels = n;
        }
        let spec = spec.to_string();
        let predictor = py.detach(|| {
            guarded("loading the model", || {
                let device = depthkit::device::device(choice).map_err(py_err)?;
                let opts = LoadOptions { device, precision, ..Default::default() };
                Predictor::open(&spec, &opts).map_err(py_err)
            })
        })?;
        Ok(Model { predictor, pool, limits })
    }

    /// `predicted_depth` of each image, float32 `[H, W]` at the image's own size; images are
    /// run `batch_size` at a time (equal preprocessed sizes share one forward pass), with
    /// Ctrl-C checked between batches.
    #[pyo3(signature = (images, batch_size = 1))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        images: Vec<Bound<'py, PyAny>>,
        batch_size: usize,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f32>>>> {
        let batch_size = batch_size.max(1);
        let inputs: Vec<Input> = images
            .iter()
            .enumerate()
            .map(|(i, x)| Input::from_py(x, i))
            .collect::<PyResult<_>>()?;
        let mut out = Vec::with_capacity(inputs.len());
        let mut inputs = inputs.into_iter().enumerate().peekable();
        while inputs.peek().is_some() {
            let chunk: Vec<(usize, Input)> = inputs.by_ref().take(batch_size).collect();
            let maps = py.detach(|| {
                guarded("predict", || {
                    self.run(|| {
                        let decoded = chunk
                            .into_iter()
                            .map(|(i, x)| x.decode(&self.limits, i))
                            .collect::<depthkit::Result<Vec<_>>>()
                            .map_err(py_err)?;
                        self.predictor.predict_batch(&decoded).map_err(py_err)
                    })
                })
            })?;
            for d in maps {
                out.push(depth_array(py, d)?);
            }
            py.check_signals()?;
        }
        Ok(out)
    }

    /// The processor's `pixel_values` of one image, float32 `[1, 3, H, W]` (Depth Anything
    /// models only): what transformers' `DPTImageProcessor` gives, to the bit.
    fn preprocess<'py>(
        &self,
        py: Python<'py>,
        image: Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray4<f32>>> {
        let Predictor::DepthAnything(model) = &self.predictor else {
            return Err(PyValueError::new_err(
                "preprocess: a depthkit train run has no Depth Anything processor",
            ));
        };
        let input = Input::from_py(&image, 0)?;
        let (dims, values) = py.detach(|| {
            guarded("preprocess", || {
                self.run(|| {
                    let rgb = input.decode(&self.limits, 0).map_err(py_err)?;
                    let x = model.pixel_values(&rgb).map_err(py_err)?;
                    let dims = x.dims().to_vec();
                    let values = x
                        .flatten_all()
                        .and_then(|t| t.to_vec1::<f32>())
                        .map_err(|e| py_err(e.into()))?;
                    Ok((dims, values))
                })
            })
        })?;
        let &[n, c, h, w] = dims.as_slice() else {
            return Err(DepthkitError::new_err(format!("pixel_values shape {dims:?}")));
        };
        let a = Array4::from_shape_vec((n, c, h, w), values)
            .map_err(|e| DepthkitError::new_err(format!("pixel_values shape: {e}")))?;
        Ok(a.into_pyarray(py))
    }

    /// Where the model came from (hub id, folder, checkpoint or run).
    #[getter]
    fn source(&self) -> String {
        self.predictor.source()
    }

    /// `"relative"` (disparity-like, larger = nearer) or `"metric"` (metres).
    #[getter]
    fn kind(&self) -> &'static str {
        match self.predictor.kind() {
            DepthKind::Relative => "relative",
            DepthKind::Metric => "metric",
        }
    }

    /// A metric Depth Anything model's `max_depth` (metres); `None` otherwise.
    #[getter]
    fn max_depth(&self) -> Option<f64> {
        self.predictor.depth_ceiling()
    }

    /// The arithmetic of the matrix products in force: `"f32"` or `"bf16"`.
    #[getter]
    fn dtype(&self) -> &'static str {
        match self.predictor.precision() {
            Precision::Bf16 => "bf16",
            _ => "f32",
        }
    }

    /// Whether the model is a `depthkit train` run (the tutorial's ResNet U-Net).
    #[getter]
    fn is_run(&self) -> bool {
        self.predictor.run().is_some()
    }

    fn __repr__(&self) -> String {
        format!("depthkit.Model({:?}, kind={:?})", self.predictor.source(), self.kind())
    }
}

/// The pipeline's 8-bit `depth` image of a `predicted_depth`: min–max normalised, × 255,
/// truncated, as transformers computes it.
#[pyfunction]
fn depth_image<'py>(
    py: Python<'py>,
    predicted_depth: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyArray2<u8>>> {
    let &[h, w] = predicted_depth.shape() else { unreachable!("a 2-D array") };
    let values: Vec<f32> = match predicted_depth.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => predicted_depth.as_array().iter().copied().collect(),
    };
    let bytes = py.detach(|| depthkit::transform::depth_to_u8(&values));
    let a = Array2::from_shape_vec((h, w), bytes)
        .map_err(|e| DepthkitError::new_err(format!("depth image shape: {e}")))?;
    Ok(a.into_pyarray(py))
}

/// Writes `<base>.npy` and `<base>.png` exactly as `depthkit predict` does (the same bytes,
/// each file written to a temporary name and renamed into place). An existing output is
/// replaced only with `overwrite` and only if depthkit wrote it; returns the two paths.
#[pyfunction]
#[pyo3(signature = (predicted_depth, base, overwrite = false))]
fn save_outputs<'py>(
    py: Python<'py>,
    predicted_depth: PyReadonlyArray2<'py, f32>,
    base: PathBuf,
    overwrite: bool,
) -> PyResult<(PathBuf, PathBuf)> {
    let &[h, w] = predicted_depth.shape() else { unreachable!("a 2-D array") };
    let data = flat(&predicted_depth);
    let with = |suffix: &str| {
        let mut name = base.file_name().unwrap_or_default().to_os_string();
        name.push(suffix);
        base.with_file_name(name)
    };
    let (npy, png) = (with(".npy"), with(".png"));
    for p in [&npy, &png] {
        if p.symlink_metadata().is_ok() {
            let shown = depthkit::fsutil::shown(p);
            if !overwrite {
                return Err(PyFileExistsError::new_err(format!(
                    "{shown} already exists (pass overwrite=True to replace it)"
                )));
            }
            let link = p.symlink_metadata().is_ok_and(|m| m.file_type().is_symlink());
            if link || !depthkit::output::is_own_output(p) {
                return Err(PyFileExistsError::new_err(format!(
                    "{shown} exists and was not written by depthkit; it is not replaced"
                )));
            }
        }
    }
    py.detach(|| {
        guarded("save_outputs", || {
            let map = DepthMap { width: w, height: h, data, kind: DepthKind::Relative };
            let gray = map.to_gray().map_err(py_err)?;
            depthkit::output::write_npy(&map, &npy).map_err(py_err)?;
            depthkit::output::write_gray_png(&gray, &png).map_err(py_err)
        })
    })?;
    Ok((npy, png))
}

fn flat<T: Copy + numpy::Element>(a: &PyReadonlyArray2<'_, T>) -> Vec<T> {
    match a.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => a.as_array().iter().copied().collect(),
    }
}

/// The standard depth metrics of one prediction against its ground truth, after an alignment
/// (`none`, `median`, `lsq-depth`, `lsq-disparity`), as `depthkit eval` computes them.
#[pyfunction]
#[pyo3(signature = (pred, gt, mask, align, pred_kind, min_depth, max_depth))]
#[allow(clippy::too_many_arguments)]
fn metrics<'py>(
    py: Python<'py>,
    pred: PyReadonlyArray2<'py, f32>,
    gt: PyReadonlyArray2<'py, f32>,
    mask: Option<PyReadonlyArray2<'py, bool>>,
    align: &str,
    pred_kind: &str,
    min_depth: f32,
    max_depth: f32,
) -> PyResult<Bound<'py, PyDict>> {
    if pred.shape() != gt.shape() {
        return Err(PyValueError::new_err(format!(
            "metrics: pred has shape {:?}, gt {:?}",
            pred.shape(),
            gt.shape()
        )));
    }
    if let Some(m) = &mask {
        if m.shape() != gt.shape() {
            return Err(PyValueError::new_err(format!(
                "metrics: mask has shape {:?}, gt {:?}",
                m.shape(),
                gt.shape()
            )));
        }
    }
    let alignment = match align {
        "none" => Alignment::None,
        "median" => Alignment::Median,
        "lsq-depth" => Alignment::LsqDepth,
        "lsq-disparity" => Alignment::LsqDisparity,
        other => {
            return Err(PyValueError::new_err(format!(
                "align {other:?}: expected none, median, lsq-depth or lsq-disparity"
            )))
        }
    };
    let kind = match pred_kind {
        "depth" => PredKind::Depth,
        "disparity" => PredKind::Disparity,
        other => {
            return Err(PyValueError::new_err(format!(
                "pred_kind {other:?}: expected depth or disparity"
            )))
        }
    };
    let range = DepthRange::new(min_depth, max_depth).map_err(py_err)?;
    let (p, g) = (flat(&pred), flat(&gt));
    let valid = mask.as_ref().map_or_else(|| vec![true; g.len()], flat);
    let (fit, m) = py
        .detach(|| {
            let fit = depthkit::eval::align(&p, &g, &valid, alignment, kind, range)?;
            let m = depthkit::metrics::compute_metrics(&fit.depth, &g, &valid, range);
            Ok::<_, Error>((fit, m))
        })
        .map_err(py_err)?;
    let Some(m) = m else {
        return Err(PyValueError::new_err(format!(
            "metrics: no valid pixel (mask set, ground truth finite and within [{min_depth}, \
             {max_depth}])"
        )));
    };
    let out = PyDict::new(py);
    for (k, v) in depthkit::DepthMetrics::KEYS.iter().zip(m.values()) {
        out.set_item(*k, v)?;
    }
    out.set_item("scale", fit.scale)?;
    out.set_item("shift", fit.shift)?;
    Ok(out)
}

#[pymodule]
#[pyo3(name = "_native")]
fn depthkit_native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // What the `depthkit` binary does first (candle's worker spin, freed memory kept), each
    // step skipped where the user set the variable it would override.
    depthkit::process::tune_for_kernels();
    m.add("DepthkitError", m.py().get_type::<DepthkitError>())?;
    m.add_class::<Model>()?;
    m.add_function(wrap_pyfunction!(depth_image, m)?)?;
    m.add_function(wrap_pyfunction!(metrics, m)?)?;
    m.add_function(wrap_pyfunction!(save_outputs, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

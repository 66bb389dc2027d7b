//! Trainable parameters: a [`VarBuilder`] that fills a [`VarMap`] from a checkpoint where it
//! has the tensor, and with **seeded** initialisation otherwise.
//!
//! candle's own `VarMap` initialises with the CPU's thread RNG, which cannot be seeded, so two
//! runs with `--seed 42` would differ. Here each fresh variable draws from its own ChaCha8
//! stream seeded by `(seed, name)`, so the result depends neither on the thread RNG nor on the
//! order in which the model asks for its parameters.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex};

use candle::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Where the initial values of trainable parameters come from.
#[derive(Debug, Clone, Default)]
pub struct ParamSource {
    /// Seed for every parameter not found in `tensors`.
    pub seed: u64,
    /// Pretrained tensors by full model name (e.g. `encoder.conv1.weight`); see [`prefixed`].
    pub tensors: HashMap<String, Tensor>,
    /// Every parameter whose name starts with this prefix must come from `tensors` (e.g.
    /// `Some("encoder.")` for ImageNet weights): a missing one is an error instead of a silent
    /// random initialisation.
    pub require_prefix: Option<String>,
    /// Parameters whose name starts with this prefix are variables of the `VarMap` (saved with
    /// it) but reach the model detached, so that no gradient is computed for them or through
    /// them into earlier layers (a frozen encoder).
    pub frozen_prefix: Option<String>,
}

/// Which names a build took from the checkpoint and which it initialised.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InitReport {
    /// Names copied from [`ParamSource::tensors`].
    pub loaded: BTreeSet<String>,
    /// Names initialised from the seed.
    pub initialised: BTreeSet<String>,
}

impl InitReport {
    /// Checkpoint tensors nobody asked for (e.g. `fc.*`, `*.num_batches_tracked`).
    pub fn unused<'a>(&self, source: &'a ParamSource) -> Vec<&'a str> {
        let mut v: Vec<&str> = source
            .tensors
            .keys()
            .map(String::as_str)
            .filter(|k| !self.loaded.contains(*k))
            .collect();
        v.sort_unstable();
        v
    }
}

/// `tensors` with `prefix` prepended to every name (a torchvision ResNet state dict becomes the
/// `encoder.` of a [`crate::models::unet::ResNetUNet`]).
pub fn prefixed(tensors: HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    tensors.into_iter().map(|(k, v)| (format!("{prefix}{k}"), v)).collect()
}

struct Backend {
    varmap: VarMap,
    source: ParamSource,
    report: Arc<Mutex<InitReport>>,
}

fn poisoned() -> candle::Error {
    candle::Error::Msg("parameter store lock poisoned".into())
}

impl SimpleBackend for Backend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle::Result<Tensor> {
        let mut data = self.varmap.data().lock().map_err(|_| poisoned())?;
        let frozen = self.source.frozen_prefix.as_deref().is_some_and(|p| name.starts_with(p));
        let handed =
            |var: &Var| if frozen { var.as_detached_tensor() } else { var.as_tensor().clone() };
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle::bail!(
                    "shape mismatch for {name}: model wants {s:?}, store has {:?}",
                    var.shape()
                )
            }
            return Ok(handed(var));
        }
        let loaded = self.source.tensors.get(name);
        let value = match loaded {
            Some(t) => {
                if t.shape() != &s {
                    candle::bail!(
                        "checkpoint tensor {name} has shape {:?}, the model expects {s:?}",
                        t.shape()
                    )
                }
                t.to_device(dev)?.to_dtype(dtype)?
            }
            None => {
                if let Some(prefix) = &self.source.require_prefix {
                    if name.starts_with(prefix.as_str()) {
                        candle::bail!("checkpoint has no tensor {name} (every {prefix}* parameter must be loaded)")
                    }
                }
                seeded_init(&s, h, self.source.seed, name)?.to_dtype(dtype)?.to_device(dev)?
            }
        };
        // `Var::from_tensor` copies a non-variable tensor, so the checkpoint stays untouched.
        let var = Var::from_tensor(&value)?;
        let tensor = handed(&var);
        data.insert(name.to_string(), var);
        let mut report = self.report.lock().map_err(|_| poisoned())?;
        if loaded.is_some() {
            report.loaded.insert(name.to_string());
        } else {
            report.initialised.insert(name.to_string());
        }
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle::Result<Tensor> {
        let data = self.varmap.data().lock().map_err(|_| poisoned())?;
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => match self.source.tensors.get(name) {
                Some(t) => t.to_device(dev)?.to_dtype(dtype),
                None => candle::bail!("no tensor {name}"),
            },
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        let in_map = self.varmap.data().lock().map(|d| d.contains_key(name)).unwrap_or(false);
        in_map || self.source.tensors.contains_key(name)
    }
}

/// A [`VarBuilder`] whose every requested tensor becomes a variable of `varmap`: copied from
/// `source.tensors` when present, else drawn from the hint with a seeded RNG. The returned
/// report is filled as the model is built.
///
/// Names already in `varmap` are returned as they are (building a second model on the same map
/// shares its variables).
pub fn trainable_var_builder(
    varmap: &VarMap,
    source: ParamSource,
    dtype: DType,
    device: &Device,
) -> (VarBuilder<'static>, Arc<Mutex<InitReport>>) {
    let report = Arc::new(Mutex::new(InitReport::default()));
    let backend = Backend { varmap: varmap.clone(), source, report: report.clone() };
    let boxed: Box<dyn SimpleBackend + 'static> = Box::new(backend);
    (VarBuilder::from_backend(boxed, dtype, device.clone()), report)
}

/// 64-bit FNV-1a of a name, mixed into the seed.
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// A tensor (f64, CPU) drawn from `init` with a stream private to `(seed, name)`.
pub fn seeded_init(shape: &Shape, init: Init, seed: u64, name: &str) -> candle::Result<Tensor> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name));
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f64> {
        // Box–Muller, two values per pair of uniforms.
        let mut out = Vec::with_capacity(n + 1);
        while out.len() < n {
            let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
            let u2: f64 = rng.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt();
            let t = std::f64::consts::TAU * u2;
            out.push(mean + std * r * t.cos());
            out.push(mean + std * r * t.sin());
        }
        out.truncate(n);
        out
    };
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f64> {
        (0..n).map(|_| lo + (up - lo) * rng.random::<f64>()).collect()
    };
    let values = match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
        Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape).max(1) as f64).sqrt();
            match dist {
                NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(&mut rng, -bound, bound)
                }
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), &Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::init::{FanInOut, NonLinearity};

    #[test]
    fn seeded_init_is_reproducible_and_scaled() {
        let shape = Shape::from((64, 32, 3, 3));
        let init = Init::Kaiming {
            dist: NormalOrUniform::Normal,
            fan: FanInOut::FanOut,
            non_linearity: NonLinearity::ReLU,
        };
        let a = seeded_init(&shape, init, 42, "w")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let b = seeded_init(&shape, init, 42, "w")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let c = seeded_init(&shape, init, 42, "v")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let n = a.len() as f64;
        let mean = a.iter().sum::<f64>() / n;
        let std = (a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        let expected = (2.0f64 / (64.0 * 9.0)).sqrt();
        assert!(mean.abs() < 0.01 * expected * 10.0, "mean {mean}");
        assert!((std / expected - 1.0).abs() < 0.03, "std {std} vs {expected}");
    }

    #[test]
    fn builder_loads_initialises_and_enforces_prefix() {
        let dev = Device::Cpu;
        let mut tensors = HashMap::new();
        tensors.insert("enc.w".to_string(), Tensor::ones(3, DType::F32, &dev).unwrap());
        tensors.insert("enc.extra".to_string(), Tensor::ones(1, DType::F32, &dev).unwrap());
        let source = ParamSource {
            seed: 1,
            tensors,
            require_prefix: Some("enc.".into()),
            ..Default::default()
        };
        let varmap = VarMap::new();
        let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, &dev);
        let w = vb.get_with_hints(3, "enc.w", Init::Const(0.0)).unwrap();
        assert_eq!(w.to_vec1::<f32>().unwrap(), vec![1.0; 3]);
        let d = vb.get_with_hints(2, "dec.b", Init::Const(0.5)).unwrap();
        assert_eq!(d.to_vec1::<f32>().unwrap(), vec![0.5; 2]);
        assert!(vb.get_with_hints(2, "enc.missing", Init::Const(0.0)).is_err());
        assert!(vb.get_with_hints(4, "enc.w", Init::Const(0.0)).is_err());
        let report = report.lock().unwrap().clone();
        assert_eq!(report.unused(&source), vec!["enc.extra"]);
        assert_eq!(varmap.all_vars().len(), 2);
        // The variable is a copy: updating it leaves the checkpoint alone.
        let var = varmap.data().lock().unwrap().get("enc.w").unwrap().clone();
        var.set(&Tensor::zeros(3, DType::F32, &dev).unwrap()).unwrap();
        assert_eq!(source.tensors["enc.w"].to_vec1::<f32>().unwrap(), vec![1.0; 3]);
    }
}

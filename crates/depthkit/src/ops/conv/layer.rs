//! The convolution layer the models hold: a weight, an optional bias and a configuration,
//! run through [`super::conv2d`] and [`super::conv2d_fused`].

use candle::{Module, Tensor};
use candle_nn::{Conv2dConfig, Init, VarBuilder};

/// A 2-D convolution layer (PyTorch's `nn.Conv2d`, candle-nn's `Conv2d`): `weight`
/// `[c_out, c_in / groups, k, k]` and `bias` `[c_out]` under those names, so checkpoints load
/// through `weights::build_audited` as they did with candle-nn's layer. Layers with
/// `dilation ≠ 1` or `groups ≠ 1` use candle's own convolution.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    config: Conv2dConfig,
}

impl Conv2d {
    /// A layer over the given tensors.
    pub fn new(weight: Tensor, bias: Option<Tensor>, config: Conv2dConfig) -> Self {
        Self { weight, bias, config }
    }

    /// `weight` (`[c_out, c_in / groups, k, k]`) and, if `bias`, `bias` (`[c_out]`) from `vb`,
    /// with candle-nn's initialisation for fresh weights (Kaiming normal; the bias uniform in
    /// `±1/√c_in`).
    ///
    /// # Errors
    /// If `vb` holds a tensor of another shape, or none where it must.
    pub fn load(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        k: usize,
        config: Conv2dConfig,
        bias: bool,
    ) -> candle::Result<Self> {
        let shape = (c_out, c_in / config.groups.max(1), k, k);
        let weight = vb.get_with_hints(shape, "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let bias = if bias {
            let bound = 1. / (c_in as f64).sqrt();
            Some(vb.get_with_hints(c_out, "bias", Init::Uniform { lo: -bound, up: bound })?)
        } else {
            None
        };
        Ok(Self { weight, bias, config })
    }

    /// The weight, `[c_out, c_in / groups, kh, kw]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, `[c_out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Stride, padding, dilation and groups.
    pub fn config(&self) -> &Conv2dConfig {
        &self.config
    }

    fn plain(&self) -> bool {
        self.config.dilation == 1 && self.config.groups == 1
    }

    /// `conv2d(x, weight) + bias` (the bias added as its own op).
    ///
    /// # Shapes
    /// `x`: `[b, c_in, h, w]` → `[b, c_out, ho, wo]`.
    ///
    /// # Errors
    /// On an input whose channels or size do not fit the layer.
    pub fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        if !self.plain() {
            return self.candle_forward(x);
        }
        let cfg = &self.config;
        super::conv2d(x, &self.weight, self.bias.as_ref(), cfg.stride, cfg.padding)
    }

    /// `act(conv2d(x, weight) + bias)` with `act` a ReLU if `relu`, else the identity: on the
    /// f32 kernel path bias and ReLU are applied per output tile ([`super::conv2d_fused`]).
    ///
    /// # Shapes
    /// As [`Conv2d::forward`].
    ///
    /// # Errors
    /// As [`Conv2d::forward`].
    pub fn forward_fused(&self, x: &Tensor, relu: bool) -> candle::Result<Tensor> {
        if !self.plain() {
            let y = self.candle_forward(x)?;
            return if relu { y.relu() } else { Ok(y) };
        }
        let cfg = &self.config;
        super::conv2d_fused(x, &self.weight, self.bias.as_ref(), cfg.stride, cfg.padding, relu)
    }

    /// candle-nn's forward, for dilated and grouped layers.
    fn candle_forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        let nn = candle_nn::Conv2d::new(self.weight.clone(), self.bias.clone(), self.config);
        nn.forward(x)
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        Conv2d::forward(self, x)
    }
}

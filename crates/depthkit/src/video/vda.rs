//! Video Depth Anything's inference around the network ([`crate::models::VideoDepthAnything`]),
//! as the official code runs it (github.com/DepthAnything/Video-Depth-Anything at 4f5ae23):
//!
//! - [`VideoDepth::windows`]: `infer_video_depth`. Clips of [`INFER_LEN`] frames, each starting
//!   [`INFER_LEN`] − [`OVERLAP`] frames after the previous one; the first [`OVERLAP`] inputs of a
//!   clip are the previous clip's [`KEYFRAMES`] (the video's first frame, the previous clip's
//!   12th, then the frames the two clips share); the end is padded with copies of the last
//!   frame. Each clip after the first gets one scale and shift, fitted by least squares from
//!   its two keyframe depths to the reference ones (the first clip's first frame, the previous
//!   clip's 12th frame as aligned), applied with negative values clipped to 0; over the
//!   [`INTERP_LEN`] frames both clips predict, the aligned depth is blended linearly from the old
//!   clip's to the new one's. Metric models are not rescaled.
//! - [`VideoDepth::streaming`]: `infer_video_depth_one`. One frame at a time: the motion
//!   modules attend from the new frame to cached inputs of earlier frames (the first frame's
//!   twice, then the latest 29), and no alignment.
//! - [`VideoDepth::predict`]: one image, the network on a clip of one frame (what the streaming
//!   mode does with a video's first frame).
//!
//! Frames are preprocessed as upstream ([`crate::transform::official`]: the lower-bound size rule
//! at `input_size`, 518 by default, reduced for frames more elongated than 16:9; OpenCV cubic),
//! and each depth map is resized to the frame's size (bilinear, `align_corners=True`).
//! Unlike upstream, both modes hold a bounded number of frames: the windows emit each aligned
//! frame as soon as no later clip can change it.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;

use candle::{Device, Tensor};
use image::RgbImage;

use crate::hub::{self, ModelFiles};
use crate::models::interp;
use crate::models::video_depth_anything::CACHE_TENSORS;
use crate::models::{DepthKind, VideoDepthAnything, VideoDepthAnythingConfig};
use crate::pipeline::{DepthMap, LoadOptions};
use crate::transform::official;
use crate::{weights, Error, Result};

/// Frames per clip (`INFER_LEN`).
pub const INFER_LEN: usize = 32;
/// Frames a clip shares with the previous one (`OVERLAP`).
pub const OVERLAP: usize = 10;
/// Positions of the previous clip that become a clip's first [`OVERLAP`] inputs.
pub const KEYFRAMES: [usize; OVERLAP] = [0, 12, 24, 25, 26, 27, 28, 29, 30, 31];
/// Frames blended between two clips (`INTERP_LEN`).
pub const INTERP_LEN: usize = 8;
/// The official default input size.
pub const DEFAULT_INPUT_SIZE: usize = 518;
/// The keyframes the scale and shift are fitted on (`KEYFRAMES[:OVERLAP − INTERP_LEN]`).
const ALIGN_LEN: usize = OVERLAP - INTERP_LEN;
/// Streaming keeps `GAP + 1` frames' caches (the official `gap`, asserted there to be 41).
const GAP: usize = (INFER_LEN - OVERLAP) * 2 - 1 - ALIGN_LEN;

/// The network input size for frames of `height × width`: the official lower-bound rule at
/// `input_size`, which is first reduced for frames more elongated than 1.78 : 1.
///
/// # Errors
/// An empty frame, or one so elongated that the size rounds to nothing.
pub fn network_size(height: usize, width: usize, input_size: usize) -> Result<(usize, usize)> {
    if height == 0 || width == 0 {
        return Err(Error::bad_input(format!("frame has no pixels ({width}x{height})")));
    }
    let ratio = height.max(width) as f64 / height.min(width) as f64;
    let mut size = input_size;
    if ratio > 1.78 {
        // Python: int(size · 1.777 / ratio), then round(· / 14) · 14 (half to even).
        let reduced = (input_size as f64 * 1.777 / ratio).trunc();
        size = ((reduced / 14.0).round_ties_even() * 14.0) as usize;
    }
    if size == 0 {
        return Err(Error::bad_input(format!(
            "a {width}x{height} frame is too elongated for Video Depth Anything's size rule"
        )));
    }
    Ok(official::resized_size(height, width, size, 14))
}

/// A loaded Video Depth Anything model and its preprocessing.
#[derive(Debug, Clone)]
pub struct VideoDepth {
    model: VideoDepthAnything,
    device: Device,
    source: String,
    input_size: usize,
}

impl VideoDepth {
    /// Loads `spec` when it names a Video Depth Anything model ([`hub::resolve_video`]);
    /// `Ok(None)` when it names another kind of model.
    pub fn open(spec: &str, opts: &LoadOptions) -> Result<Option<Self>> {
        match hub::resolve_video(spec)? {
            Some(files) => Self::from_files(&files, opts).map(Some),
            None => Ok(None),
        }
    }

    /// Loads a model from resolved files: the geometry from `config.json`, or from the
    /// checkpoint's official name; the official checkpoint layout, audited. f32 only.
    pub fn from_files(files: &ModelFiles, opts: &LoadOptions) -> Result<Self> {
        if opts.dtype != candle::DType::F32 || opts.precision != crate::ops::Precision::F32 {
            // Tested against the official model in f32 only; bf16 is not wired through it.
            return Err(Error::bad_input(
                "Video Depth Anything runs in f32 only (no bf16 weights or matrix products)",
            ));
        }
        let config = match &files.config {
            Some(path) => VideoDepthAnythingConfig::from_file(path)?,
            None => {
                let name = files.weights.file_name().and_then(|n| n.to_str()).unwrap_or("");
                VideoDepthAnythingConfig::from_checkpoint_name(name).ok_or_else(|| {
                    Error::config(
                        &files.weights,
                        "a Video Depth Anything checkpoint needs a config.json beside it, or \
                         its official name ([metric_]video_depth_anything_vit{s,b,l}.pth)",
                    )
                })?
            }
        };
        let model = Self::load(&files.weights, &config, opts)?;
        Ok(Self {
            model,
            device: opts.device.clone(),
            source: files.source.clone(),
            input_size: DEFAULT_INPUT_SIZE,
        })
    }

    fn load(
        path: &Path,
        config: &VideoDepthAnythingConfig,
        opts: &LoadOptions,
    ) -> Result<VideoDepthAnything> {
        let tensors = weights::read_tensors(path)?;
        let tensors = weights::canonical_video_depth_anything_names(tensors)
            .map_err(|e| Error::checkpoint(path, e.to_string()))?;
        weights::build_audited(path, tensors, opts.dtype, &opts.device, |vb| {
            VideoDepthAnything::new(config, vb)
        })
    }

    /// A model already built, on `device`.
    pub fn new(model: VideoDepthAnything, device: Device, source: impl Into<String>) -> Self {
        Self { model, device, source: source.into(), input_size: DEFAULT_INPUT_SIZE }
    }

    /// The same model at another input size (the official `--input_size`).
    pub fn with_input_size(self, input_size: usize) -> Self {
        Self { input_size, ..self }
    }

    /// The network.
    pub fn model(&self) -> &VideoDepthAnything {
        &self.model
    }

    /// Where the weights came from.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Relative (disparity-like) or metric (metres).
    pub fn kind(&self) -> DepthKind {
        if self.model.config().metric {
            DepthKind::Metric
        } else {
            DepthKind::Relative
        }
    }

    /// The `(H, W)` the network sees for a frame of `width × height`.
    ///
    /// # Errors
    /// As [`network_size`].
    pub fn input_size(&self, width: usize, height: usize) -> Result<(usize, usize)> {
        network_size(height, width, self.input_size)
    }

    /// The depth of one image: the network on a clip of that frame alone.
    ///
    /// # Errors
    /// An image the size rule refuses, or a failed forward.
    pub fn predict(&self, image: &RgbImage) -> Result<DepthMap> {
        let geometry = Geometry::of(self, image)?;
        let x = self.frame_tensor(image, &geometry)?.unsqueeze(0)?.unsqueeze(0)?;
        let depth = self.model.forward(&x)?;
        Ok(self.to_frames(&depth, &geometry)?.remove(0))
    }

    /// The windowed inference (`infer_video_depth`): push frames, collect the depth maps that
    /// are final, then [`Windows::finish`].
    pub fn windows(&self) -> Windows<'_> {
        Windows {
            vd: self,
            geometry: None,
            frames: VecDeque::new(),
            start: 0,
            seen: 0,
            previous: None,
            tail: Vec::new(),
            reference: Vec::new(),
            emitted: 0,
            fits: Vec::new(),
        }
    }

    /// The streaming inference (`infer_video_depth_one`): one depth map per pushed frame.
    pub fn streaming(&self) -> Streaming<'_> {
        Streaming { vd: self, geometry: None, caches: Vec::new(), id: 0 }
    }

    /// The normalised network input of one frame.
    ///
    /// # Shapes
    /// → [3, H, W].
    fn frame_tensor(&self, image: &RgbImage, g: &Geometry) -> Result<Tensor> {
        let (h, w) = g.input;
        let data = official::resize_normalize(image, h, w);
        Ok(Tensor::from_vec(data, (3, h, w), &self.device)?)
    }

    /// Depth maps of the network's `[1, T, H, W]` output at the frame size.
    fn to_frames(&self, depth: &Tensor, g: &Geometry) -> Result<Vec<DepthMap>> {
        let (_, t, h, w) = depth.dims4()?;
        let (fh, fw) = g.frame;
        let planes = depth.reshape((t, 1, h, w))?.to_dtype(candle::DType::F32)?;
        let resized = interp::upsample_bilinear_ac(&planes, fh, fw)?.to_device(&Device::Cpu)?;
        let values = resized.flatten_all()?.to_vec1::<f32>()?;
        let kind = self.kind();
        Ok(values
            .chunks(fh * fw)
            .map(|c| DepthMap { width: fw, height: fh, data: c.to_vec(), kind })
            .collect())
    }
}

/// The frame and network sizes of a video, fixed by its first frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geometry {
    /// (height, width) of the frames.
    frame: (usize, usize),
    /// (H, W) of the network input.
    input: (usize, usize),
}

impl Geometry {
    fn of(vd: &VideoDepth, image: &RgbImage) -> Result<Self> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        Ok(Self { frame: (h, w), input: vd.input_size(w, h)? })
    }

    /// The geometry of a video's next frame: the first frame's; other sizes are refused.
    fn check(slot: &mut Option<Self>, vd: &VideoDepth, image: &RgbImage) -> Result<Self> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        match slot {
            Some(g) if g.frame == (h, w) => Ok(*g),
            Some(g) => Err(Error::bad_input(format!(
                "frame is {w}x{h}, the video's first frame is {}x{}",
                g.frame.1, g.frame.0
            ))),
            None => {
                let g = Self::of(vd, image)?;
                *slot = Some(g);
                Ok(g)
            }
        }
    }
}

/// One clip's fitted alignment (scale, shift); (1, 0) for the first clip and metric models.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowFit {
    /// Multiplies the clip's depth.
    pub scale: f32,
    /// Added after scaling.
    pub shift: f32,
}

/// The windowed inference of one video (see the module docs).
pub struct Windows<'a> {
    vd: &'a VideoDepth,
    geometry: Option<Geometry>,
    /// Network inputs of the frames from `start` on.
    frames: VecDeque<Tensor>,
    /// The first frame of the next clip.
    start: usize,
    /// Frames pushed.
    seen: usize,
    /// The previous clip's inputs (its keyframes open the next clip).
    previous: Option<Vec<Tensor>>,
    /// The aligned frames that the next clip still blends.
    tail: Vec<Vec<f32>>,
    /// The reference keyframe depths of the next fit.
    reference: Vec<Vec<f32>>,
    /// Frames handed out.
    emitted: usize,
    fits: Vec<WindowFit>,
}

impl Windows<'_> {
    /// Adds the next frame; returns the depth maps that became final (in order, possibly none).
    ///
    /// # Errors
    /// A frame of another size than the first, or a failed forward.
    pub fn push(&mut self, frame: &RgbImage) -> Result<Vec<DepthMap>> {
        let g = Geometry::check(&mut self.geometry, self.vd, frame)?;
        self.frames.push_back(self.vd.frame_tensor(frame, &g)?);
        self.seen += 1;
        // A clip whose frames are all real runs now: the official loop runs it whatever follows.
        if self.seen >= self.start + INFER_LEN {
            // Every frame it hands out is before `seen`, so nothing is cut.
            return self.clip(usize::MAX);
        }
        Ok(Vec::new())
    }

    /// The video ended: the clips still to run (padded with the last frame), then every
    /// remaining depth map.
    ///
    /// # Errors
    /// A failed forward.
    pub fn finish(mut self) -> Result<(Vec<DepthMap>, Vec<WindowFit>)> {
        let mut out = Vec::new();
        let total = self.seen;
        while self.start < total {
            out.extend(self.clip(total)?);
        }
        let g = self.geometry;
        for data in std::mem::take(&mut self.tail) {
            if let Some(g) = g {
                out.extend(self.emit(data, &g, total));
            }
        }
        Ok((out, self.fits))
    }

    /// The fitted (scale, shift) of every clip run so far.
    pub fn fits(&self) -> &[WindowFit] {
        &self.fits
    }

    /// A depth map for output, unless it is a padding frame's.
    fn emit(&mut self, data: Vec<f32>, g: &Geometry, total: usize) -> Option<DepthMap> {
        let i = self.emitted;
        self.emitted += 1;
        (i < total).then(|| DepthMap {
            width: g.frame.1,
            height: g.frame.0,
            data,
            kind: self.vd.kind(),
        })
    }

    /// Runs the clip starting at `self.start` (frames past `total` are the last one again)
    /// and aligns it.
    fn clip(&mut self, total: usize) -> Result<Vec<DepthMap>> {
        let Some(g) = self.geometry else { return Ok(Vec::new()) };
        let last = match self.frames.back() {
            Some(t) => t.clone(),
            None => return Ok(Vec::new()),
        };
        let mut inputs: Vec<Tensor> = (0..INFER_LEN)
            .map(|i| self.frames.get(i).cloned().unwrap_or_else(|| last.clone()))
            .collect();
        if let Some(prev) = &self.previous {
            for (i, &k) in KEYFRAMES.iter().enumerate() {
                inputs[i] = prev[k].clone();
            }
        }
        let clip = Tensor::stack(&inputs, 0)?.unsqueeze(0)?;
        let depth = self.vd.model.forward(&clip)?;
        let depth: Vec<Vec<f32>> =
            self.vd.to_frames(&depth, &g)?.into_iter().map(|d| d.data).collect();
        self.previous = Some(inputs);
        let step = INFER_LEN - OVERLAP;
        for _ in 0..step.min(self.frames.len()) {
            self.frames.pop_front();
        }
        self.start += step;
        let mut out = Vec::new();
        if self.fits.is_empty() {
            self.fits.push(WindowFit { scale: 1.0, shift: 0.0 });
            self.reference = vec![depth[KEYFRAMES[0]].clone(), depth[KEYFRAMES[1]].clone()];
            let mut depth = depth;
            self.tail = depth.split_off(INFER_LEN - INTERP_LEN);
            for d in depth {
                out.extend(self.emit(d, &g, total));
            }
            return Ok(out);
        }
        let fit = if self.vd.model.config().metric {
            WindowFit { scale: 1.0, shift: 0.0 }
        } else {
            scale_and_shift(&depth[..ALIGN_LEN], &self.reference)
        };
        self.fits.push(fit);
        let aligned = |d: &[f32]| -> Vec<f32> {
            d.iter().map(|&v| (v * fit.scale + fit.shift).max(0.0)).collect()
        };
        let post: Vec<Vec<f32>> =
            depth[ALIGN_LEN..OVERLAP].iter().map(|d| aligned(d.as_slice())).collect();
        let blended = interpolate_frames(&std::mem::take(&mut self.tail), &post);
        for d in blended {
            out.extend(self.emit(d, &g, total));
        }
        let mut fresh: Vec<Vec<f32>> =
            depth[OVERLAP..].iter().map(|d| aligned(d.as_slice())).collect();
        self.tail = fresh.split_off(fresh.len() - INTERP_LEN);
        for d in fresh {
            out.extend(self.emit(d, &g, total));
        }
        self.reference.truncate(1);
        for &k in &KEYFRAMES[1..ALIGN_LEN] {
            self.reference.push(aligned(depth[k].as_slice()));
        }
        Ok(out)
    }
}

/// The official `compute_scale_and_shift` with every pixel valid: least squares of
/// `scale · prediction + shift` against `target`, (1, 0) when the system is singular. The sums
/// are in f64 (upstream: numpy's float32 pairwise sums; the two agree to about 1e-6).
pub fn scale_and_shift(prediction: &[Vec<f32>], target: &[Vec<f32>]) -> WindowFit {
    let (mut a00, mut a01, mut a11, mut b0, mut b1) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for (p, t) in prediction.iter().zip(target) {
        for (&p, &t) in p.iter().zip(t) {
            let (p, t) = (f64::from(p), f64::from(t));
            a00 += p * p;
            a01 += p;
            a11 += 1.0;
            b0 += p * t;
            b1 += t;
        }
    }
    let det = a00 * a11 - a01 * a01;
    if det == 0.0 {
        return WindowFit { scale: 1.0, shift: 0.0 };
    }
    WindowFit {
        scale: ((a11 * b0 - a01 * b1) / det) as f32,
        shift: ((-a01 * b0 + a00 * b1) / det) as f32,
    }
}

/// The official `get_interpolate_frames`: frame i is `pre · (1 − wᵢ) + post · wᵢ`, the
/// weights rising linearly from 0 to 1 (f32 arithmetic with f32-rounded weights, as numpy).
fn interpolate_frames(pre: &[Vec<f32>], post: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let n = pre.len().min(post.len());
    let step = 1.0 / (n.max(2) - 1) as f64;
    (0..n)
        .map(|i| {
            let w = if i + 1 == n { 1.0 } else { i as f64 * step };
            let (a, b) = ((1.0 - w) as f32, w as f32);
            pre[i].iter().zip(&post[i]).map(|(&p, &q)| p * a + q * b).collect()
        })
        .collect()
}

/// One frame's motion-module cache ([`CACHE_TENSORS`] tensors).
type FrameCache = Arc<Vec<Tensor>>;

/// The streaming inference of one video (see the module docs).
pub struct Streaming<'a> {
    vd: &'a VideoDepth,
    geometry: Option<Geometry>,
    /// The official `frame_cache_list`: the first frame's cache [`INFER_LEN`] times, then one
    /// per frame, the second entry dropped once there are `GAP + 1`.
    caches: Vec<FrameCache>,
    id: usize,
}

impl Streaming<'_> {
    /// The depth of the next frame.
    ///
    /// # Errors
    /// A frame of another size than the first, or a failed forward.
    pub fn push(&mut self, frame: &RgbImage) -> Result<DepthMap> {
        let g = Geometry::check(&mut self.geometry, self.vd, frame)?;
        let x = self.vd.frame_tensor(frame, &g)?.unsqueeze(0)?.unsqueeze(0)?;
        let depth = if self.caches.is_empty() {
            let (depth, cache) = self.vd.model.forward_streaming(&x, None)?;
            // The official list holds the first frame's cache INFER_LEN times (shared here).
            let first = Arc::new(cache);
            self.caches = (0..INFER_LEN).map(|_| first.clone()).collect();
            depth
        } else {
            let n = self.caches.len();
            let kept: Vec<&FrameCache> =
                self.caches[..2].iter().chain(&self.caches[n - (INFER_LEN - 3)..]).collect();
            let cached = (0..CACHE_TENSORS)
                .map(|i| Tensor::cat(&kept.iter().map(|c| &c[i]).collect::<Vec<_>>(), 1))
                .collect::<candle::Result<Vec<_>>>()?;
            let (depth, cache) = self.vd.model.forward_streaming(&x, Some(&cached))?;
            self.caches.push(Arc::new(cache));
            depth
        };
        if self.id + INFER_LEN > GAP + 1 {
            self.caches.remove(1);
        }
        self.id += 1;
        Ok(self.vd.to_frames(&depth, &g)?.remove(0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_official_settings_hold() {
        assert_eq!(GAP, 41); // asserted by the official streaming class
        assert_eq!(ALIGN_LEN, 2);
        assert_eq!(&KEYFRAMES[..ALIGN_LEN], &[0, 12]);
    }

    #[test]
    fn sizes_follow_the_official_rule() {
        // Lower bound at 518, multiples of 14.
        assert_eq!(network_size(480, 640, 518).unwrap(), (518, 686));
        assert_eq!(network_size(72, 100, 70).unwrap(), (70, 98));
        // Wider than 1.78: int(70 · 1.777 / 2.78) = 44 → round(44 / 14) · 14 = 42.
        assert_eq!(network_size(72, 200, 70).unwrap(), (42, 112));
        // 16:9 is below the threshold.
        assert_eq!(network_size(1080, 1920, 518).unwrap(), (518, 924));
        assert!(network_size(0, 10, 518).is_err());
        assert!(network_size(1, 10_000, 518).is_err());
    }

    #[test]
    fn the_fit_is_least_squares_and_the_blend_is_linear() {
        let p = vec![vec![1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0]];
        let t: Vec<Vec<f32>> =
            p.iter().map(|f| f.iter().map(|v| 2.0 * v - 1.0).collect()).collect();
        let fit = scale_and_shift(&p, &t);
        assert!((fit.scale - 2.0).abs() < 1e-6 && (fit.shift + 1.0).abs() < 1e-6, "{fit:?}");
        let flat = vec![vec![3.0; 4]];
        assert_eq!(scale_and_shift(&flat, &flat), WindowFit { scale: 1.0, shift: 0.0 });
        let pre: Vec<Vec<f32>> = (0..8).map(|_| vec![0.0]).collect();
        let post: Vec<Vec<f32>> = (0..8).map(|_| vec![7.0]).collect();
        let b: Vec<f32> = interpolate_frames(&pre, &post).into_iter().map(|f| f[0]).collect();
        for (i, v) in b.iter().enumerate() {
            assert!((v - i as f32).abs() < 1e-5, "{b:?}");
        }
        assert_eq!((b[0], b[7]), (0.0, 7.0));
    }
}

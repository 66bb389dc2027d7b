//! Depth for videos, frame by frame, made stable in time (`depthkit predict --video`).
//!
//! A model run on each frame alone flickers: a relative model's scale and shift change from
//! frame to frame, and colouring each frame by its own min-max changes the colours too. Here:
//! - [`Stabilizer`]: each frame's prediction is mapped, in disparity, by one scale and shift
//!   fitted robustly (least squares, the worst residuals trimmed, refitted) against a running
//!   reference: the exponential moving average of the frames already stabilised. The first
//!   frame is kept as it is, so a metric model keeps its metres at the first frame's scale (a
//!   metric model's frames are fitted by a scale alone, which keeps every depth positive).
//! - [`RangeTracker`]: the colour range of the whole sequence, from robust per-frame
//!   percentiles (two passes over a folder of frames), or their exponential moving average
//!   when frames stream.
//! - [`list_frames`]: the frames of a folder in natural order (`frame2` before `frame10`).
//! - [`VideoReader`] and [`VideoWriter`]: video files, H.264 in MP4, decoded and encoded one
//!   frame at a time by OpenH264 (built from its source with the crate, so nothing needs to be
//!   installed); other codecs and containers decoded by the `ffmpeg` program when it is
//!   installed ([`FFMPEG_ENV`] chooses it or turns it off).
//!
//! - [`vda`]: Video Depth Anything's own temporal inference (its 32-frame windows with
//!   keyframes and a scale and shift between windows, or its streaming mode).
//!
//! The recipe and its measurements: `docs/video.md`.

mod decode;
mod encode;
mod ffmpeg;
mod frames;
mod info;
mod range;
mod stabilize;
pub mod vda;

pub use decode::{is_video_file, VideoReader, VIDEO_EXTENSIONS};
pub use encode::VideoWriter;
pub use ffmpeg::FFMPEG_ENV;
pub use frames::{list_frames, natural_cmp};
pub use info::VideoInfo;
pub use range::{percentiles, RangeTracker};
pub use stabilize::{FrameFit, Stabilizer, StabilizerConfig};
pub use vda::VideoDepth;

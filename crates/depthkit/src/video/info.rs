//! What a video file holds, as the readers report it.

/// What a video file holds, known before its first frame is decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// `MP4`, or what ffprobe calls the container, with ` (ffmpeg)`.
    pub container: String,
    /// `H.264`, or ffprobe's name of the codec.
    pub codec: String,
    /// The coded size of the video track, in pixels.
    pub width: u32,
    pub height: u32,
    /// The track's time units per second.
    pub timescale: u32,
    /// Every frame's duration in `timescale` units, in presentation order (the gaps between
    /// presentation times; the last frame keeps its own).
    pub durations: Vec<u32>,
}

impl VideoInfo {
    /// The number of frames (samples of the video track).
    pub fn frames(&self) -> usize {
        self.durations.len()
    }

    /// Frames per second: frames over the track's duration.
    pub fn frame_rate(&self) -> f64 {
        let total: u64 = self.durations.iter().map(|&d| u64::from(d)).sum();
        if total == 0 {
            return 0.0;
        }
        self.frames() as f64 * f64::from(self.timescale) / total as f64
    }
}

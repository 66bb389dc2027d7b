//! Writing video files: RGB frames encoded as H.264 by OpenH264 into an MP4 written by the
//! `mp4` crate, one frame at a time, into a temporary file renamed onto the destination only
//! when [`VideoWriter::finish`] succeeds (a failure or a crash leaves no half-written video).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::RgbImage;
use openh264::encoder::{
    BitRate, Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, RateControlMode,
};
use openh264::formats::{RgbSliceU8, YUVBuffer};

use crate::output::MP4_MARK;
use crate::{fsutil, Error, Result};

/// The MP4 track's id (the only track).
const TRACK: u32 = 1;

/// The bit rate the encoder's parameter check is given (with rate control off it only has to
/// be valid): about 0.2 bits per pixel per frame.
const BITS_PER_PIXEL: f64 = 0.2;

/// An H.264 MP4 being written.
pub struct VideoWriter {
    path: PathBuf,
    tmp: PathBuf,
    timescale: u32,
    encoder: Encoder,
    /// Created at the first frame, whose stream carries the parameter sets the track needs.
    mp4: Option<mp4::Mp4Writer<BufWriter<File>>>,
    file: Option<BufWriter<File>>,
    /// The encoded size: the frames' size rounded up to even numbers (4:2:0 chroma).
    size: (u32, u32),
    /// Time of the next frame, in `timescale` units.
    time: u64,
    frames: u64,
    /// Scratch: a frame padded to the encoded size, and one sample.
    padded: Vec<u8>,
    sample: Vec<u8>,
}

impl VideoWriter {
    /// Starts a video of `width × height` frames (odd sizes are padded by repeating the last
    /// row or column) with times in `timescale` units per second, at about `frame_rate` frames
    /// per second (the encoder's rate control).
    ///
    /// # Errors
    /// [`Error::Io`] when the temporary file cannot be created, [`Error::Video`] when the
    /// encoder cannot start (a size of 0, a timescale of 0).
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
        timescale: u32,
        frame_rate: f64,
    ) -> Result<Self> {
        if width == 0 || height == 0 || timescale == 0 {
            return Err(Error::video(
                path,
                format!("cannot encode {width}x{height} frames at timescale {timescale}"),
            ));
        }
        let size = (width.div_ceil(2) * 2, height.div_ceil(2) * 2);
        let fps = if frame_rate.is_finite() && frame_rate > 0.0 { frame_rate } else { 30.0 };
        let bps = (f64::from(size.0) * f64::from(size.1) * fps * BITS_PER_PIXEL).clamp(200e3, 50e6)
            as u32;
        let config = EncoderConfig::new()
            .bitrate(BitRate::from_bps(bps))
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            // A constant quantiser (OpenH264's default, 26: colour-mapped depth is smooth, so
            // this is near-transparent at small sizes); every frame is kept, one for one with
            // the input's (rate control without frame skipping also warns on stderr).
            .rate_control_mode(RateControlMode::Off)
            .skip_frames(false)
            // A key frame every two seconds or so, for seeking.
            .intra_frame_period(IntraFramePeriod::from_num_frames((fps * 2.0).round() as u32));
        let encoder = Encoder::with_api_config(openh264::OpenH264API::from_source(), config)
            .map_err(|e| Error::video(path, format!("cannot start the H.264 encoder: {e}")))?;
        let tmp = fsutil::temporary_path(path);
        let file = File::create(&tmp).map_err(|e| Error::io(path, e))?;
        Ok(VideoWriter {
            path: path.to_path_buf(),
            tmp,
            timescale,
            encoder,
            mp4: None,
            file: Some(BufWriter::new(file)),
            size,
            time: 0,
            frames: 0,
            padded: Vec::new(),
            sample: Vec::new(),
        })
    }

    /// The number of frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Appends a frame lasting `duration` timescale units.
    ///
    /// # Errors
    /// [`Error::Video`] when the frame is larger than the video or cannot be encoded,
    /// [`Error::Io`] when writing fails.
    pub fn push(&mut self, frame: &RgbImage, duration: u32) -> Result<()> {
        let (w, h) = frame.dimensions();
        if w > self.size.0 || h > self.size.1 || w + 1 < self.size.0 || h + 1 < self.size.1 {
            return Err(Error::video(
                &self.path,
                format!("a {w}x{h} frame in a {}x{} video", self.size.0, self.size.1),
            ));
        }
        pad_into(frame, self.size, &mut self.padded);
        let yuv = YUVBuffer::from_rgb8_source(RgbSliceU8::new(
            &self.padded,
            (self.size.0 as usize, self.size.1 as usize),
        ));
        let path = &self.path;
        let bits = self
            .encoder
            .encode(&yuv)
            .map_err(|e| Error::video(path, format!("H.264 encoding failed: {e}")))?;
        let key = matches!(bits.frame_type(), FrameType::IDR | FrameType::I);
        let (mut sps, mut pps) = (None, None);
        self.sample.clear();
        for l in 0..bits.num_layers() {
            let Some(layer) = bits.layer(l) else { continue };
            for n in 0..layer.nal_count() {
                let Some(nal) = layer.nal_unit(n) else { continue };
                let body = strip_start_code(nal);
                match body.first().map(|b| b & 0x1f) {
                    None => {}
                    // The parameter sets go into the track's `avcC`, not into samples.
                    Some(7) => sps = Some(body.to_vec()),
                    Some(8) => pps = Some(body.to_vec()),
                    Some(_) => {
                        self.sample.extend_from_slice(&(body.len() as u32).to_be_bytes());
                        self.sample.extend_from_slice(body);
                    }
                }
            }
        }
        if self.sample.is_empty() {
            return Err(Error::video(path, "the H.264 encoder returned no picture for a frame"));
        }
        if self.mp4.is_none() {
            let (Some(sps), Some(pps), Some(file)) = (sps, pps, self.file.take()) else {
                return Err(Error::video(path, "the H.264 encoder's first frame has no SPS/PPS"));
            };
            self.mp4 = Some(self.start(file, sps, pps)?);
        }
        let sample = mp4::Mp4Sample {
            start_time: self.time,
            duration: duration.max(1),
            rendering_offset: 0,
            is_sync: key,
            bytes: bytes::Bytes::copy_from_slice(&self.sample),
        };
        if let Some(mp4) = self.mp4.as_mut() {
            mp4.write_sample(TRACK, &sample).map_err(|e| mp4_error(path, e))?;
        }
        self.time += u64::from(duration.max(1));
        self.frames += 1;
        Ok(())
    }

    fn start(
        &self,
        file: BufWriter<File>,
        sps: Vec<u8>,
        pps: Vec<u8>,
    ) -> Result<mp4::Mp4Writer<BufWriter<File>>> {
        let brand = |s: &str| s.parse::<mp4::FourCC>().map_err(|e| mp4_error(&self.path, e));
        let config = mp4::Mp4Config {
            major_brand: brand("isom")?,
            minor_version: 512,
            compatible_brands: vec![brand("isom")?, brand("iso2")?, brand("avc1")?, brand("mp41")?],
            timescale: 1000,
        };
        let mut w =
            mp4::Mp4Writer::write_start(file, &config).map_err(|e| mp4_error(&self.path, e))?;
        let too_big = || Error::video(&self.path, "frames wider or taller than 65535 pixels");
        let track = mp4::TrackConfig {
            track_type: mp4::TrackType::Video,
            timescale: self.timescale,
            language: "und".into(),
            media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
                width: u16::try_from(self.size.0).map_err(|_| too_big())?,
                height: u16::try_from(self.size.1).map_err(|_| too_big())?,
                seq_param_set: sps,
                pic_param_set: pps,
            }),
        };
        w.add_track(&track).map_err(|e| mp4_error(&self.path, e))?;
        Ok(w)
    }

    /// Finishes the file (its index, depthkit's mark) and renames it onto the destination.
    ///
    /// # Errors
    /// [`Error::Video`] for a video without frames, [`Error::Io`] when writing fails; the
    /// destination is untouched then.
    pub fn finish(mut self) -> Result<()> {
        let path = self.path.clone();
        let Some(mut mp4) = self.mp4.take() else {
            return Err(Error::video(&path, "a video without frames is not written"));
        };
        mp4.write_end().map_err(|e| mp4_error(&path, e))?;
        let mut file = mp4.into_writer();
        let mark_len = 8 + MP4_MARK.len() as u32;
        file.write_all(&mark_len.to_be_bytes())
            .and_then(|()| file.write_all(b"free"))
            .and_then(|()| file.write_all(MP4_MARK))
            .map_err(|e| Error::io(&path, e))?;
        let file = file.into_inner().map_err(|e| Error::io(&path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&path, e))?;
        std::fs::rename(&self.tmp, &path).map_err(|e| Error::io(&path, e))?;
        Ok(())
    }
}

impl Drop for VideoWriter {
    /// An unfinished video leaves nothing behind (after `finish` the temporary is gone).
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.tmp);
    }
}

fn mp4_error(path: &Path, e: mp4::Error) -> Error {
    Error::video(path, format!("writing the MP4 failed: {e}"))
}

/// A NAL unit without its Annex B start code.
fn strip_start_code(nal: &[u8]) -> &[u8] {
    if nal.starts_with(&[0, 0, 0, 1]) {
        &nal[4..]
    } else if nal.starts_with(&[0, 0, 1]) {
        &nal[3..]
    } else {
        nal
    }
}

/// `frame` copied into a `size` buffer (RGB), its last column and row repeated into the
/// padding.
fn pad_into(frame: &RgbImage, size: (u32, u32), out: &mut Vec<u8>) {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let (pw, ph) = (size.0 as usize, size.1 as usize);
    let src = frame.as_raw();
    if (w, h) == (pw, ph) {
        out.clear();
        out.extend_from_slice(src);
        return;
    }
    out.resize(pw * ph * 3, 0);
    for y in 0..ph {
        let row = &src[y.min(h - 1) * w * 3..][..w * 3];
        let dst = &mut out[y * pw * 3..][..pw * 3];
        dst[..w * 3].copy_from_slice(row);
        for x in w..pw {
            dst.copy_within((w - 1) * 3..w * 3, x * 3);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::video::VideoReader;

    #[test]
    fn frames_round_trip_through_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4");
        // An odd size: the encoder pads to 24 × 18, the reader gives the padded frames.
        let (w, h) = (23u32, 17u32);
        let frame = |i: u32| {
            RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([(x * 10) as u8, (y * 14) as u8, (i * 40) as u8])
            })
        };
        let mut v = VideoWriter::create(&path, w, h, 600, 25.0).unwrap();
        for i in 0..5 {
            v.push(&frame(i), 24).unwrap();
        }
        assert!(!path.exists(), "nothing at the destination before finish");
        v.finish().unwrap();
        assert!(crate::output::is_own_output(&path));
        let mut r = VideoReader::open(&path).unwrap();
        assert_eq!(r.info().frames(), 5);
        assert!((r.info().frame_rate() - 25.0).abs() < 1e-9);
        assert_eq!((r.info().width, r.info().height), (24, 18));
        let mut n = 0;
        while let Some(f) = r.next_frame().unwrap() {
            assert_eq!(f.dimensions(), (24, 18));
            let want = frame(n);
            let err: f64 = (0..h)
                .flat_map(|y| (0..w).map(move |x| (x, y)))
                .map(|(x, y)| {
                    let (a, b) = (f.get_pixel(x, y).0, want.get_pixel(x, y).0);
                    (0..3).map(|c| (f64::from(a[c]) - f64::from(b[c])).abs()).sum::<f64>()
                })
                .sum::<f64>()
                / f64::from(w * h * 3);
            assert!(err < 12.0, "frame {n}: mean error {err}");
            n += 1;
        }
        assert_eq!(n, 5);
        // An unfinished writer leaves nothing.
        let other = dir.path().join("w.mp4");
        let mut v = VideoWriter::create(&other, w, h, 600, 25.0).unwrap();
        v.push(&frame(0), 24).unwrap();
        drop(v);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}

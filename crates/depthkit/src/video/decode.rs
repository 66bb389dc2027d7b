//! Reading video files: H.264 in MP4 (or QuickTime `.mov`), demultiplexed by the `mp4` crate
//! and decoded frame by frame with OpenH264, so that a video holds one decoded frame in memory
//! (and the decoder's reference frames), never the whole clip; other formats through ffmpeg
//! when it is installed (`video::ffmpeg`).
//!
//! Before any frame is decoded, [`VideoReader::open`] walks the file's boxes itself: a box that
//! runs past the end of the file (a truncated download) or a missing `moov` (a recording that
//! was never finished) is refused with one message that says what is wrong; a fragmented file,
//! another container or a video track in another codec goes to ffmpeg, or is refused when
//! there is none.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::info::VideoInfo;
use crate::{Error, Result};

/// File extensions taken as video files (whatever their content: a `.mp4` that is not one is
/// an error, not an image).
pub const VIDEO_EXTENSIONS: &[&str] = &[
    "mp4", "m4v", "mov", "3gp", "mkv", "webm", "avi", "ts", "mts", "m2ts", "flv", "wmv", "mpg",
    "mpeg", "ogv", "h264", "264",
];

/// The largest `moov` box read (the sample tables: tens of bytes per frame).
const MAX_MOOV_BYTES: u64 = 512 << 20;

/// True when `path` is a video file: a video file extension, or a container's signature in its
/// first bytes.
pub fn is_video_file(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    if ext.is_some_and(|e| VIDEO_EXTENSIONS.contains(&e.as_str())) {
        return true;
    }
    if !std::fs::metadata(path).is_ok_and(|m| m.is_file()) {
        return false;
    }
    let mut head = [0u8; 16];
    let n = File::open(path).and_then(|mut f| f.read(&mut head)).unwrap_or(0);
    container(&head[..n]).is_some()
}

/// The container a file's first bytes announce, by name.
fn container(head: &[u8]) -> Option<&'static str> {
    let at = |i: usize, sig: &[u8]| head.get(i..i + sig.len()) == Some(sig);
    if at(4, b"ftyp") || at(4, b"moov") || at(4, b"mdat") || at(4, b"wide") {
        Some("MP4")
    } else if at(0, &[0x1a, 0x45, 0xdf, 0xa3]) {
        Some("Matroska/WebM")
    } else if at(0, b"RIFF") && at(8, b"AVI ") {
        Some("AVI")
    } else if at(0, b"FLV") {
        Some("FLV")
    } else if at(0, &[0, 0, 1, 0xba]) {
        Some("MPEG program stream")
    } else if at(0, b"OggS") {
        Some("Ogg")
    } else if at(0, &[0x30, 0x26, 0xb2, 0x75]) {
        Some("ASF/WMV")
    } else if head.first() == Some(&0x47) && head.len() >= 16 {
        Some("MPEG transport stream")
    } else {
        None
    }
}

/// A video file's frames, decoded one at a time in presentation order: H.264 in MP4 by the
/// built-in reader, anything else by ffmpeg when it is installed (`video::ffmpeg`).
pub struct VideoReader {
    info: VideoInfo,
    backend: Backend,
}

enum Backend {
    Native(Box<Mp4Reader>),
    Ffmpeg(super::ffmpeg::FfmpegReader),
}

/// What the built-in reader makes of a file: its own, or another format (and why not).
enum Support {
    Native,
    Other(String),
}

impl VideoReader {
    /// Opens a video file and checks everything that can be checked without decoding.
    ///
    /// # Errors
    /// [`Error::Video`]: not a video file, a truncated or damaged MP4, no video track; a
    /// container other than MP4 or a codec other than H.264 when ffmpeg is not installed (or
    /// cannot read it either); [`Error::Io`] when the file cannot be read.
    pub fn open(path: &Path) -> Result<Self> {
        match support(path)? {
            Support::Native => {
                let r = Mp4Reader::open(path)?;
                Ok(VideoReader { info: r.info.clone(), backend: Backend::Native(Box::new(r)) })
            }
            Support::Other(why) => {
                let (ffmpeg, ffprobe) = ffmpeg_or_refuse(path, &why)?;
                let info = super::ffmpeg::probe(&ffprobe, path)?;
                let r = super::ffmpeg::FfmpegReader::start(&ffmpeg, path, info.width, info.height)?;
                Ok(VideoReader { info, backend: Backend::Ffmpeg(r) })
            }
        }
    }

    /// What [`VideoReader::open`] would find, without starting to decode (for a file that
    /// needs ffmpeg, only ffprobe runs).
    ///
    /// # Errors
    /// Those of [`VideoReader::open`].
    pub fn probe(path: &Path) -> Result<VideoInfo> {
        match support(path)? {
            Support::Native => Ok(Mp4Reader::open(path)?.info),
            Support::Other(why) => super::ffmpeg::probe(&ffmpeg_or_refuse(path, &why)?.1, path),
        }
    }

    /// What the file holds.
    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    /// The next frame in presentation order, or `None` after the last.
    ///
    /// # Errors
    /// [`Error::Video`]: a frame that cannot be read (the file changed or is damaged) or
    /// decoded.
    pub fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        match &mut self.backend {
            Backend::Native(r) => r.next_frame(),
            Backend::Ffmpeg(r) => r.next_frame(),
        }
    }
}

/// The ffmpeg and ffprobe programs for a file the built-in reader does not take (`why`), or
/// the refusal that names the format and the conversion.
fn ffmpeg_or_refuse(path: &Path, why: &str) -> Result<(PathBuf, PathBuf)> {
    super::ffmpeg::programs().ok_or_else(|| {
        Error::video(
            path,
            format!(
                "{why}; convert it, e.g. ffmpeg -i IN -c:v libx264 OUT.mp4 (with ffmpeg installed \
                 depthkit reads such files itself)"
            ),
        )
    })
}

/// Whether the built-in reader takes `path`: an MP4 (or MOV), not fragmented, with an H.264
/// (`avc1`) track. A truncated MP4 or one without `moov` is an error, not another format.
fn support(path: &Path) -> Result<Support> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::video(path, "not a regular file"));
    }
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = [0u8; 16];
    let n = read_up_to(&mut file, &mut head).map_err(|e| Error::io(path, e))?;
    match container(&head[..n]) {
        Some("MP4") => {}
        Some(other) => {
            return Ok(Support::Other(format!(
                "{other} files are not supported by the built-in reader (H.264 video in MP4 or MOV)"
            )))
        }
        None => {
            return Err(Error::video(
                path,
                "not a video file (no MP4, Matroska, AVI or other container signature)",
            ))
        }
    }
    let boxes = top_level_boxes(&mut file, meta.len()).map_err(|m| Error::video(path, m))?;
    if boxes.iter().any(|b| &b.kind == b"moof") {
        return Ok(Support::Other("fragmented MP4 is not supported by the built-in reader".into()));
    }
    let Some(moov) = boxes.iter().find(|b| &b.kind == b"moov") else {
        return Err(Error::video(
            path,
            "no `moov` box: the file is truncated or its recording was not finished",
        ));
    };
    let codec = video_codec(&mut file, moov).map_err(|m| Error::video(path, m))?;
    if codec != *b"avc1" {
        return Ok(Support::Other(unsupported_codec(codec)));
    }
    Ok(Support::Native)
}

/// The built-in reader: H.264 in MP4, demultiplexed by the `mp4` crate, decoded by OpenH264.
struct Mp4Reader {
    path: PathBuf,
    info: VideoInfo,
    mp4: mp4::Mp4Reader<BufReader<File>>,
    track: u32,
    /// The AVC length-prefix size (1, 2 or 4 bytes).
    length_size: usize,
    /// The sequence and picture parameter sets in Annex B form, fed before the first sample.
    parameter_sets: Vec<u8>,
    decoder: openh264::decoder::Decoder,
    /// The next sample to read (1-based, as the `mp4` crate counts).
    next_sample: u32,
    /// Frames decoded but not yet returned (a decoder may give several at the end).
    pending: VecDeque<RgbImage>,
    /// The decoder's delayed frames were taken.
    flushed: bool,
    /// Scratch for one sample in Annex B form.
    annex_b: Vec<u8>,
}

impl Mp4Reader {
    /// Opens a file [`support`] found to be the built-in reader's.
    fn open(path: &Path) -> Result<Self> {
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        file.seek(SeekFrom::Start(0)).map_err(|e| Error::io(path, e))?;
        // The demuxer is third-party code reading untrusted bytes: a panic in it is an error.
        let parsed = std::panic::catch_unwind(move || {
            mp4::Mp4Reader::read_header(BufReader::new(file), len)
        });
        let mp4 = match parsed {
            Ok(Ok(r)) => r,
            Ok(Err(e)) => return Err(Error::video(path, format!("damaged MP4: {e}"))),
            Err(_) => return Err(Error::video(path, "damaged MP4 (its boxes cannot be parsed)")),
        };
        let t = mp4
            .tracks()
            .values()
            .filter(|t| t.trak.mdia.minf.stbl.stsd.avc1.is_some())
            .min_by_key(|t| t.track_id())
            .ok_or_else(|| Error::video(path, "no H.264 video track"))?;
        let track = t.track_id();
        let Some(avc1) = t.trak.mdia.minf.stbl.stsd.avc1.as_ref() else {
            return Err(Error::video(path, "no H.264 video track"));
        };
        let avcc = &avc1.avcc;
        let mut parameter_sets = Vec::new();
        for nal in avcc.sequence_parameter_sets.iter().chain(&avcc.picture_parameter_sets) {
            parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
            parameter_sets.extend_from_slice(&nal.bytes);
        }
        let length_size = usize::from(avcc.length_size_minus_one & 3) + 1;
        if length_size == 3 {
            return Err(Error::video(path, "damaged MP4: a 3-byte NAL length size"));
        }
        let durations = presentation_durations(t).map_err(|m| Error::video(path, m))?;
        if durations.is_empty() {
            return Err(Error::video(path, "the video track has no frames"));
        }
        let info = VideoInfo {
            container: "MP4".into(),
            codec: "H.264".into(),
            width: u32::from(avc1.width),
            height: u32::from(avc1.height),
            timescale: t.timescale(),
            durations,
        };
        if info.timescale == 0 {
            return Err(Error::video(path, "damaged MP4: the video track's timescale is 0"));
        }
        // No flush after each sample: B-frames wait in the decoder's reordering buffer and
        // come out in presentation order (flushing would hand them out in decoding order).
        let config = openh264::decoder::DecoderConfig::new()
            .flush_after_decode(openh264::decoder::Flush::NoFlush);
        let api = openh264::OpenH264API::from_source();
        let decoder = openh264::decoder::Decoder::with_api_config(api, config)
            .map_err(|e| Error::video(path, format!("cannot start the H.264 decoder: {e}")))?;
        Ok(Mp4Reader {
            path: path.to_path_buf(),
            info,
            mp4,
            track,
            length_size,
            parameter_sets,
            decoder,
            next_sample: 1,
            pending: VecDeque::new(),
            flushed: false,
            annex_b: Vec::new(),
        })
    }

    /// The next frame in presentation order, or `None` after the last.
    fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        loop {
            if let Some(frame) = self.pending.pop_front() {
                return Ok(Some(frame));
            }
            if self.next_sample as usize > self.info.frames() {
                if self.flushed {
                    return Ok(None);
                }
                self.flushed = true;
                let frames = self.decoder.flush_remaining().map_err(|e| {
                    Error::video(&self.path, format!("H.264 decoding failed at the end: {e}"))
                })?;
                for yuv in frames {
                    self.pending.push_back(to_rgb(&yuv));
                }
                continue;
            }
            let id = self.next_sample;
            self.next_sample += 1;
            self.annex_b.clear();
            if id == 1 {
                self.annex_b.extend_from_slice(&self.parameter_sets);
            }
            let (mp4, track) = (&mut self.mp4, self.track);
            let sample = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                mp4.read_sample(track, id)
            }));
            let bytes = match sample {
                Ok(Ok(Some(s))) => s.bytes,
                Ok(Ok(None)) => {
                    return Err(Error::video(&self.path, format!("frame {id} is missing")))
                }
                Ok(Err(e)) => {
                    return Err(Error::video(
                        &self.path,
                        format!("cannot read frame {id} (truncated or damaged file): {e}"),
                    ))
                }
                Err(_) => {
                    return Err(Error::video(&self.path, format!("damaged MP4 at frame {id}")))
                }
            };
            avcc_to_annex_b(&bytes, self.length_size, &mut self.annex_b).map_err(|m| {
                Error::video(&self.path, format!("frame {id}: damaged H.264 sample ({m})"))
            })?;
            let decoded = self.decoder.decode(&self.annex_b).map_err(|e| {
                Error::video(&self.path, format!("frame {id}: H.264 decoding failed: {e}"))
            })?;
            if let Some(yuv) = decoded {
                self.pending.push_back(to_rgb(&yuv));
            }
        }
    }
}

/// A decoded picture as RGB (OpenH264's conversion).
fn to_rgb(yuv: &openh264::decoder::DecodedYUV<'_>) -> RgbImage {
    use openh264::formats::YUVSource;
    let (w, h) = yuv.dimensions();
    let mut rgb = vec![0u8; w * h * 3];
    yuv.write_rgb8(&mut rgb);
    // The buffer has exactly w · h · 3 bytes, so `from_raw` cannot fail.
    RgbImage::from_raw(w as u32, h as u32, rgb).unwrap_or_default()
}

/// Rewrites one MP4 sample (NAL units each prefixed by its length) as an Annex B byte stream
/// (each prefixed by a start code), which the decoder takes.
fn avcc_to_annex_b(sample: &[u8], length_size: usize, out: &mut Vec<u8>) -> Result<(), String> {
    let mut rest = sample;
    while !rest.is_empty() {
        if rest.len() < length_size {
            return Err("a cut NAL length".into());
        }
        let n = rest[..length_size].iter().fold(0usize, |a, &b| (a << 8) | usize::from(b));
        rest = &rest[length_size..];
        if n > rest.len() {
            return Err(format!("a NAL unit of {n} bytes in {} left", rest.len()));
        }
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(&rest[..n]);
        rest = &rest[n..];
    }
    Ok(())
}

/// Each frame's duration in presentation order: decode times from `stts`, presentation times
/// with `ctts`'s offsets (B-frames), sorted; each duration is the gap to the next.
fn presentation_durations(track: &mp4::Mp4Track) -> Result<Vec<u32>, String> {
    let stbl = &track.trak.mdia.minf.stbl;
    let count = stbl.stsz.sample_count as usize;
    let mut deltas = Vec::with_capacity(count.min(1 << 24));
    for e in &stbl.stts.entries {
        for _ in 0..e.sample_count {
            if deltas.len() == count {
                break;
            }
            deltas.push(e.sample_delta);
        }
    }
    if deltas.len() != count {
        return Err(format!(
            "damaged MP4: {} sample times for {count} frames (`stts`)",
            deltas.len()
        ));
    }
    let mut offsets = Vec::with_capacity(count.min(1 << 24));
    if let Some(ctts) = &stbl.ctts {
        for e in &ctts.entries {
            for _ in 0..e.sample_count {
                if offsets.len() == count {
                    break;
                }
                offsets.push(i64::from(e.sample_offset));
            }
        }
    }
    offsets.resize(count, 0);
    let mut dts = 0i64;
    let mut pts: Vec<(i64, u32)> = Vec::with_capacity(count);
    for (d, o) in deltas.iter().zip(&offsets) {
        pts.push((dts + o, *d));
        dts += i64::from(*d);
    }
    pts.sort_by_key(|p| p.0);
    let mut out: Vec<u32> =
        pts.windows(2).map(|w| u32::try_from(w[1].0 - w[0].0).unwrap_or(u32::MAX).max(1)).collect();
    if let Some(last) = pts.last() {
        out.push(last.1.max(1));
    }
    Ok(out)
}

/// A top-level box: its type, where its payload starts and how long it is.
struct BoxAt {
    kind: [u8; 4],
    payload: u64,
    len: u64,
}

/// The top-level boxes of an MP4 file; an error when one runs past the end (a truncated file)
/// or is malformed.
fn top_level_boxes(f: &mut File, file_len: u64) -> Result<Vec<BoxAt>, String> {
    let mut out = Vec::new();
    let mut pos = 0u64;
    while pos < file_len {
        let b = box_header(f, pos, file_len)
            .map_err(|e| format!("damaged MP4 at byte {pos}: {e}"))?
            .ok_or_else(|| format!("truncated MP4: a box header is cut at byte {pos}"))?;
        let end = b.payload + b.len;
        if end > file_len {
            return Err(format!(
                "truncated MP4: its `{}` box needs {end} bytes, the file has {file_len}",
                String::from_utf8_lossy(&b.kind)
            ));
        }
        pos = end;
        out.push(b);
    }
    Ok(out)
}

/// The box header at `pos` within `[pos, end)`; `None` when it is cut off.
fn box_header(f: &mut File, pos: u64, end: u64) -> Result<Option<BoxAt>, String> {
    let io = |e: std::io::Error| e.to_string();
    if end - pos < 8 {
        return Ok(None);
    }
    f.seek(SeekFrom::Start(pos)).map_err(io)?;
    let mut head = [0u8; 8];
    f.read_exact(&mut head).map_err(io)?;
    let kind = [head[4], head[5], head[6], head[7]];
    let (size, header) = match u32::from_be_bytes([head[0], head[1], head[2], head[3]]) {
        1 => {
            if end - pos < 16 {
                return Ok(None);
            }
            let mut big = [0u8; 8];
            f.read_exact(&mut big).map_err(io)?;
            (u64::from_be_bytes(big), 16)
        }
        0 => (end - pos, 8),
        n => (u64::from(n), 8),
    };
    if size < header {
        return Err(format!("a box of {size} bytes"));
    }
    Ok(Some(BoxAt { kind, payload: pos + header, len: size - header }))
}

/// The children of the box payload `bytes`, as (type, payload) pairs.
fn children(mut bytes: &[u8]) -> Vec<([u8; 4], &[u8])> {
    let mut out = Vec::new();
    while bytes.len() >= 8 {
        let size = u32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize;
        let kind = [bytes[4], bytes[5], bytes[6], bytes[7]];
        let (size, header) = match size {
            0 => (bytes.len(), 8),
            1 if bytes.len() >= 16 => {
                let mut big = [0u8; 8];
                big.copy_from_slice(&bytes[8..16]);
                (usize::try_from(u64::from_be_bytes(big)).unwrap_or(usize::MAX), 16)
            }
            n => (n, 8),
        };
        if size < header || size > bytes.len() {
            break;
        }
        out.push((kind, &bytes[header..size]));
        bytes = &bytes[size..];
    }
    out
}

/// The sample-entry type (`avc1`, `hvc1`, `vp09`, ...) of the first video track: read from the
/// boxes directly, so that a codec the demuxer does not know is still named.
fn video_codec(f: &mut File, moov: &BoxAt) -> Result<[u8; 4], String> {
    if moov.len > MAX_MOOV_BYTES {
        return Err(format!("its `moov` box is {} bytes, more than depthkit reads", moov.len));
    }
    f.seek(SeekFrom::Start(moov.payload)).map_err(|e| e.to_string())?;
    let mut bytes = vec![0u8; moov.len as usize];
    f.read_exact(&mut bytes).map_err(|e| e.to_string())?;
    let find = |parent: &[u8], kind: &[u8; 4]| -> Option<Vec<u8>> {
        children(parent).into_iter().find(|(k, _)| k == kind).map(|(_, p)| p.to_vec())
    };
    let mut tracks = 0;
    for (kind, trak) in children(&bytes) {
        if &kind != b"trak" {
            continue;
        }
        tracks += 1;
        let Some(mdia) = find(trak, b"mdia") else { continue };
        // `hdlr`: version and flags, pre_defined, then the handler type.
        let handler = find(&mdia, b"hdlr").and_then(|h| h.get(8..12).map(<[u8]>::to_vec));
        if handler.as_deref() != Some(b"vide") {
            continue;
        }
        let stsd = find(&mdia, b"minf")
            .and_then(|m| find(&m, b"stbl"))
            .and_then(|s| find(&s, b"stsd"))
            .ok_or("damaged MP4: its video track has no sample description (`stsd`)")?;
        // `stsd`: version and flags, the entry count, then the first entry (size, type).
        return stsd
            .get(12..16)
            .map(|t| [t[0], t[1], t[2], t[3]])
            .ok_or_else(|| "damaged MP4: an empty sample description (`stsd`)".into());
    }
    Err(if tracks == 0 {
        "the file holds no tracks".into()
    } else {
        "no video track (audio or other tracks only)".into()
    })
}

/// The message for a video track in a codec other than H.264.
fn unsupported_codec(fourcc: [u8; 4]) -> String {
    let name = match &fourcc {
        b"hvc1" | b"hev1" => "H.265/HEVC",
        b"vp08" => "VP8",
        b"vp09" => "VP9",
        b"av01" => "AV1",
        b"mp4v" => "MPEG-4 Part 2",
        b"avc3" => "H.264 with in-band parameter sets (avc3)",
        b"jpeg" | b"mjpa" | b"mjpb" => "Motion JPEG",
        b"apcn" | b"apch" | b"apcs" | b"apco" | b"ap4h" => "Apple ProRes",
        _ => "an unknown codec",
    };
    let tag: String =
        fourcc.iter().map(|&c| if c.is_ascii_graphic() { c as char } else { '?' }).collect();
    format!(
        "its video track is {name} (`{tag}`), which depthkit does not decode: the built-in \
         reader takes H.264 (`avc1`) in MP4 or MOV"
    )
}

/// Reads as many bytes as there are, up to `buf.len()`.
fn read_up_to(f: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn containers_are_told_by_their_first_bytes() {
        assert_eq!(container(b"\0\0\0\x20ftypisom\0\0\0\0"), Some("MP4"));
        assert_eq!(container(&[0x1a, 0x45, 0xdf, 0xa3, 0, 0]), Some("Matroska/WebM"));
        assert_eq!(container(b"RIFF\0\0\0\0AVI LIST"), Some("AVI"));
        assert_eq!(container(b"\x89PNG\r\n\x1a\n"), None);
    }

    #[test]
    fn samples_become_annex_b() {
        let mut out = Vec::new();
        avcc_to_annex_b(&[0, 0, 0, 2, 0x65, 1, 0, 0, 0, 1, 0x41], 4, &mut out).unwrap();
        assert_eq!(out, [0, 0, 0, 1, 0x65, 1, 0, 0, 0, 1, 0x41]);
        assert!(avcc_to_annex_b(&[0, 0, 0, 9, 0x65], 4, &mut out).is_err());
    }
}

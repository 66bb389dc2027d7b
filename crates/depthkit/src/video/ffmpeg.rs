//! Video files the built-in reader does not take (other codecs such as H.265, VP9 or AV1, other
//! containers such as Matroska, AVI or MPEG-TS, fragmented MP4), decoded by the `ffmpeg`
//! program when it is installed.
//!
//! `ffprobe` gives the first video stream's size, rotation and every packet's presentation
//! time (no decoding), from which the frame durations come as for MP4. `ffmpeg` then decodes
//! the stream to raw RGB on a pipe, one frame read at a time, so memory stays one frame
//! whatever the length. ffmpeg applies the file's rotation, so a phone's portrait clip comes
//! out upright (its width and height swapped).
//!
//! Which program: `DEPTHKIT_FFMPEG` (the `ffmpeg` binary, `ffprobe` beside it; `none` turns the
//! fallback off), otherwise `ffmpeg` and `ffprobe` on `PATH`.

use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};

use image::RgbImage;

use super::info::VideoInfo;
use crate::{Error, Result};

/// The environment variable that names the ffmpeg program (or `none`).
pub const FFMPEG_ENV: &str = "DEPTHKIT_FFMPEG";

/// The last bytes of ffmpeg's stderr kept for an error message.
const STDERR_TAIL: usize = 4096;

/// The ffmpeg and ffprobe programs to use, or `None` when there are none (or the fallback is
/// turned off).
pub(crate) fn programs() -> Option<(PathBuf, PathBuf)> {
    match std::env::var_os(FFMPEG_ENV) {
        Some(v) if v.is_empty() || v == "none" || v == "0" || v == "off" => None,
        Some(v) => {
            let ffmpeg = PathBuf::from(v);
            let beside =
                ffmpeg.with_file_name(if cfg!(windows) { "ffprobe.exe" } else { "ffprobe" });
            let ffprobe = if beside.is_file() { Some(beside) } else { on_path("ffprobe") };
            Some((ffmpeg, ffprobe?))
        }
        None => Some((on_path("ffmpeg")?, on_path("ffprobe")?)),
    }
}

/// `name` in a folder of `PATH`, if there is one.
fn on_path(name: &str) -> Option<PathBuf> {
    let exe = if cfg!(windows) { format!("{name}.exe") } else { name.to_string() };
    std::env::split_paths(&std::env::var_os("PATH")?).map(|d| d.join(&exe)).find(|p| p.is_file())
}

/// What ffprobe says of the file's first video stream.
pub(crate) fn probe(ffprobe: &Path, path: &Path) -> Result<VideoInfo> {
    let out = Command::new(ffprobe)
        .args(["-v", "error", "-select_streams", "v:0", "-of", "json", "-show_entries"])
        .arg(
            "stream=codec_name,codec_long_name,width,height,time_base,avg_frame_rate\
             :stream_side_data=rotation:format=format_name:packet=pts,dts,duration",
        )
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| Error::video(path, format!("cannot run {}: {e}", ffprobe.display())))?;
    if !out.status.success() {
        let why = last_line(&String::from_utf8_lossy(&out.stderr));
        return Err(Error::video(path, format!("ffprobe cannot read it: {why}")));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .map_err(|e| Error::video(path, format!("ffprobe's answer is not JSON: {e}")))?;
    let Some(stream) = v["streams"].get(0) else {
        return Err(Error::video(path, "no video stream (ffprobe)"));
    };
    let dim = |k: &str| stream[k].as_u64().and_then(|x| u32::try_from(x).ok()).filter(|&x| x > 0);
    let (Some(mut width), Some(mut height)) = (dim("width"), dim("height")) else {
        return Err(Error::video(path, "the video stream has no size (ffprobe)"));
    };
    let rotation = stream["side_data_list"]
        .as_array()
        .into_iter()
        .flatten()
        .find_map(|s| s["rotation"].as_i64())
        .unwrap_or(0);
    if rotation.rem_euclid(180) == 90 {
        std::mem::swap(&mut width, &mut height);
    }
    let (num, den) = ratio(stream["time_base"].as_str())
        .ok_or_else(|| Error::video(path, "the video stream has no time base (ffprobe)"))?;
    let durations = packet_durations(&v["packets"], num)
        .or_else(|| uniform_durations(&v["packets"], stream["avg_frame_rate"].as_str(), den))
        .ok_or_else(|| Error::video(path, "the video stream has no frames (ffprobe)"))?;
    let codec = stream["codec_long_name"].as_str().or(stream["codec_name"].as_str());
    let container = v["format"]["format_name"].as_str().unwrap_or("unknown");
    Ok(VideoInfo {
        container: format!("{container} (ffmpeg)"),
        codec: codec.unwrap_or("unknown").to_string(),
        width,
        height,
        timescale: den,
        durations,
    })
}

/// `"a/b"` as `(a, b)`, both positive and fitting a `u32`.
fn ratio(text: Option<&str>) -> Option<(u32, u32)> {
    let (a, b) = text?.split_once('/')?;
    let (a, b) = (a.trim().parse::<u32>().ok()?, b.trim().parse::<u32>().ok()?);
    (a > 0 && b > 0).then_some((a, b))
}

/// Each frame's duration in units of `1/den` seconds (the time base `num/den`): the gaps
/// between the packets' presentation times in order, the last packet's own duration last
/// (`None` when a packet has no time).
fn packet_durations(packets: &serde_json::Value, num: u32) -> Option<Vec<u32>> {
    let packets = packets.as_array().filter(|p| !p.is_empty())?;
    let mut times = Vec::with_capacity(packets.len());
    for p in packets {
        let t = p["pts"].as_i64().or(p["dts"].as_i64())?;
        times.push((t, p["duration"].as_i64().unwrap_or(0)));
    }
    times.sort_by_key(|t| t.0);
    let scale = |d: i64| u32::try_from(d.max(1).saturating_mul(i64::from(num))).unwrap_or(u32::MAX);
    let mut out: Vec<u32> = times.windows(2).map(|w| scale(w[1].0 - w[0].0)).collect();
    // The last frame keeps its own duration, else the one before it.
    let own = times.last().map(|t| t.1).filter(|&d| d > 0).map(scale);
    out.push(own.or(out.last().copied()).unwrap_or(num));
    Some(out)
}

/// Every packet at the stream's average frame rate, when the packets carry no times.
fn uniform_durations(
    packets: &serde_json::Value,
    rate: Option<&str>,
    den: u32,
) -> Option<Vec<u32>> {
    let n = packets.as_array()?.len();
    let (fps_num, fps_den) = ratio(rate)?;
    let d = (f64::from(den) * f64::from(fps_den) / f64::from(fps_num)).round().max(1.0);
    (n > 0).then(|| vec![d.min(f64::from(u32::MAX)) as u32; n])
}

/// The last non-empty line of a program's stderr.
fn last_line(text: &str) -> String {
    text.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message").trim().to_string()
}

/// A video decoded by ffmpeg to raw RGB on a pipe, one frame at a time.
pub(crate) struct FfmpegReader {
    path: PathBuf,
    child: Child,
    stdout: BufReader<ChildStdout>,
    frame_bytes: usize,
    width: u32,
    height: u32,
    /// The tail of ffmpeg's stderr, collected by a thread so that the pipe never fills.
    stderr: Arc<Mutex<String>>,
    stderr_thread: Option<std::thread::JoinHandle<()>>,
    done: bool,
}

impl FfmpegReader {
    /// Starts ffmpeg on `path`, whose frames are `width × height` (after rotation).
    pub(crate) fn start(ffmpeg: &Path, path: &Path, width: u32, height: u32) -> Result<Self> {
        let mut child = Command::new(ffmpeg)
            .args(["-nostdin", "-v", "error", "-i"])
            .arg(path)
            .args(["-map", "0:v:0", "-fps_mode", "passthrough", "-f", "rawvideo"])
            .args(["-pix_fmt", "rgb24", "-"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| Error::video(path, format!("cannot run {}: {e}", ffmpeg.display())))?;
        let (Some(stdout), Some(mut err)) = (child.stdout.take(), child.stderr.take()) else {
            let _ = child.kill();
            return Err(Error::video(path, "cannot read ffmpeg's output"));
        };
        let stderr = Arc::new(Mutex::new(String::new()));
        let sink = Arc::clone(&stderr);
        let stderr_thread = std::thread::spawn(move || {
            let mut buf = [0u8; 1024];
            while let Ok(n) = err.read(&mut buf) {
                if n == 0 {
                    break;
                }
                if let Ok(mut s) = sink.lock() {
                    s.push_str(&String::from_utf8_lossy(&buf[..n]));
                    if s.len() > 2 * STDERR_TAIL {
                        let cut = s.len() - STDERR_TAIL;
                        let cut = (cut..s.len()).find(|&i| s.is_char_boundary(i)).unwrap_or(0);
                        s.drain(..cut);
                    }
                }
            }
        });
        Ok(FfmpegReader {
            path: path.to_path_buf(),
            child,
            stdout: BufReader::with_capacity(1 << 20, stdout),
            frame_bytes: width as usize * height as usize * 3,
            width,
            height,
            stderr,
            stderr_thread: Some(stderr_thread),
            done: false,
        })
    }

    /// The next frame, or `None` after the last (once ffmpeg has exited cleanly).
    pub(crate) fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        if self.done {
            return Ok(None);
        }
        let mut buf = vec![0u8; self.frame_bytes];
        let mut got = 0;
        while got < buf.len() {
            match self.stdout.read(&mut buf[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(Error::video(&self.path, format!("reading ffmpeg: {e}"))),
            }
        }
        if got == buf.len() {
            return Ok(RgbImage::from_raw(self.width, self.height, buf));
        }
        self.done = true;
        let status = self.child.wait().map_err(|e| Error::video(&self.path, e.to_string()))?;
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
        let why = self.stderr.lock().map(|s| last_line(&s)).unwrap_or_default();
        if !status.success() {
            return Err(Error::video(&self.path, format!("ffmpeg failed to decode it: {why}")));
        }
        if got > 0 {
            return Err(Error::video(
                &self.path,
                format!("ffmpeg's last frame is cut ({got} of {} bytes)", self.frame_bytes),
            ));
        }
        Ok(None)
    }
}

impl Drop for FfmpegReader {
    fn drop(&mut self) {
        if !self.done {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_follow_presentation_times() {
        // B-frames: packets in decoding order, presentation times out of order.
        let p = serde_json::json!([
            {"pts": 0, "dts": -1024, "duration": 512},
            {"pts": 1536, "dts": -512, "duration": 512},
            {"pts": 1024, "dts": 0, "duration": 512},
            {"pts": 512, "dts": 512, "duration": 512}
        ]);
        assert_eq!(packet_durations(&p, 1), Some(vec![512, 512, 512, 512]));
        // A time base of 2/50: units of 1/50 s.
        let p = serde_json::json!([{"pts": 0}, {"pts": 1}, {"pts": 3}]);
        assert_eq!(packet_durations(&p, 2), Some(vec![2, 4, 4]));
        assert_eq!(packet_durations(&serde_json::json!([{"duration": 1}]), 1), None);
        let p = serde_json::json!([{}, {}, {}]);
        assert_eq!(uniform_durations(&p, Some("25/1"), 12800), Some(vec![512, 512, 512]));
        assert_eq!(ratio(Some("1/0")), None);
        assert_eq!(last_line("a\nb: bad data\n\n"), "b: bad data");
    }
}

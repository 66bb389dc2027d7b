//! A `depthkit serve` process for the server tests: started on 127.0.0.1 with a free port
//! (`--port 0`; the port is read from its "listening on" line), and always killed when the
//! guard is dropped, a failing test included.

use std::ffi::OsStr;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::http;

pub struct Server {
    child: Child,
    /// `127.0.0.1:PORT`.
    pub addr: String,
    log: Arc<Mutex<String>>,
}

impl Server {
    /// Starts `depthkit serve --host 127.0.0.1 --port 0 ARGS` and waits until it is ready.
    pub fn start(args: &[&OsStr]) -> Server {
        let server = Self::spawn(args);
        server.wait_ready();
        server
    }

    /// Starts it and waits only for the listening line.
    pub fn spawn(args: &[&OsStr]) -> Server {
        Self::spawn_on("127.0.0.1", args)
    }

    /// Starts `depthkit serve --host HOST --port 0 ARGS` and waits for the listening line.
    /// `addr` is then what the line says (e.g. `0.0.0.0:PORT`): tests connect to 127.0.0.1 only.
    pub fn spawn_on(host: &str, args: &[&OsStr]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_depthkit"))
            .args(["serve", "--host", host, "--port", "0"])
            .args(args)
            .env("HF_HUB_OFFLINE", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start depthkit serve");
        let stderr = child.stderr.take().expect("stderr");
        let log = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = mpsc::channel();
        let sink = log.clone();
        // Drains stderr for the whole run, so that the server never blocks on a full pipe.
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                // The line goes into the log before the address is sent, so that a test
                // that reads the log once `spawn` returns always sees it.
                {
                    let mut l = sink.lock().unwrap();
                    l.push_str(&line);
                    l.push('\n');
                }
                if let Some(at) = line.split("listening on http://").nth(1) {
                    let addr = at.split_whitespace().next().unwrap_or("").to_string();
                    let _ = tx.send(addr);
                }
            }
        });
        let mut server = Server { child, addr: String::new(), log };
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(addr) => server.addr = addr,
            Err(_) => panic!("depthkit serve did not start listening:\n{}", server.log()),
        }
        server
    }

    /// Polls `/readyz` until the model is loaded.
    pub fn wait_ready(&self) {
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            if let Ok(r) = http::request(&self.addr, "GET", "/readyz", &[], &[]) {
                if r.status == 200 {
                    return;
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("depthkit serve never became ready:\n{}", self.log());
    }

    /// Everything it printed on stderr so far.
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Sends a signal (`TERM`, `INT`) with kill(1).
    pub fn signal(&self, name: &str) {
        let ok = Command::new("kill")
            .arg(format!("-{name}"))
            .arg(self.child.id().to_string())
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill -{name} {}", self.child.id());
    }

    /// Waits for the process to exit, at most `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// Its peak resident memory in KiB (`VmHWM`), where /proc tells it.
    pub fn peak_rss_kib(&self) -> Option<u64> {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).ok()?;
        let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
        line.split_whitespace().nth(1)?.parse().ok()
    }

    /// Whether the process is still running.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The micro fixture model (random weights) with a 70-pixel size rule instead of 518, so
/// that a forward pass takes milliseconds: a copy in `dir`.
pub fn fast_model(dir: &Path) -> PathBuf {
    fast_copy("micro-relative", "micro-fast", dir)
}

/// The tiny metric fixture model (random weights, max_depth 20 m) with the 70-pixel size rule.
pub fn fast_metric_model(dir: &Path) -> PathBuf {
    fast_copy("tiny-metric", "metric-fast", dir)
}

fn fast_copy(fixture: &str, name: &str, dir: &Path) -> PathBuf {
    let src = super::tiny_model().with_file_name(fixture);
    let dst = dir.join(name);
    std::fs::create_dir_all(&dst).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    let text = std::fs::read_to_string(src.join("preprocessor_config.json")).unwrap();
    let mut cfg: serde_json::Value = serde_json::from_str(&text).unwrap();
    cfg["size"] = serde_json::json!({ "height": 70, "width": 70 });
    std::fs::write(dst.join("preprocessor_config.json"), cfg.to_string()).unwrap();
    dst
}

/// A fixture image's bytes.
pub fn fixture_image(name: &str) -> Vec<u8> {
    let path = super::tiny_model().join("../../images").join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `img` encoded as PNG.
pub fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A PNG whose header claims `w × h` pixels but holds almost no data: a decompression bomb.
pub fn bomb_png(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let crc = crc32(&out[start..]);
        out.extend_from_slice(&crc.to_be_bytes());
    }
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut out, b"IHDR", &ihdr);
    // A stored (uncompressed) zlib stream of a few zero bytes.
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x01, 0x01, 0x04, 0x00, 0xfb, 0xff, 0, 0, 0, 0, 0, 0x04, 0, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

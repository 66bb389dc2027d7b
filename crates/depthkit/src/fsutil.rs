//! File-system helpers: atomic writes and collision-free output names.
//!
//! **Invariant:** every output file depthkit writes goes through [`write_atomic`]: the bytes go
//! to a temporary file in the destination folder, which is renamed into place only once it is
//! complete. A crash or an error never leaves a half-written output behind.

use std::io::Write;
use std::path::{Path, PathBuf};

// In `error` (below this module), since every error message shows its path with it.
pub use crate::error::{escape, shown};
use crate::{Error, Result};

/// Writes a file atomically: `fill` writes into a temporary file next to `path`, which is then
/// flushed and renamed onto `path`. On any error the temporary file is removed and `path` is
/// untouched.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
{
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let tmp = temporary_path(path);
    // Errors name the output, not the temporary file the user never asked for.
    let result = (|| {
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(path, e))?;
        let mut w = std::io::BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| Error::io(path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(path, e))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A fresh temporary name next to `path`, of the form [`remove_stale_temporaries`] cleans up:
/// for outputs written in pieces (a video), which are renamed onto `path` once complete.
pub fn temporary_path(path: &Path) -> PathBuf {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.join(format!(".{name}{TMP_MARK}{}-{}", std::process::id(), unique()))
}

/// The largest JSON file depthkit reads (configurations, run records, manifests).
pub const MAX_JSON_BYTES: u64 = 16 << 20;

/// Reads a file of at most `max` bytes, refusing folders, FIFOs and devices first (reading one
/// could block forever or never end) and larger files without reading them.
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>> {
    use std::io::{ErrorKind, Read};
    let bad = |kind: ErrorKind, msg: String| Error::io(path, std::io::Error::new(kind, msg));
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        let what = if meta.is_dir() { "a folder" } else { "not a regular file" };
        return Err(bad(ErrorKind::InvalidInput, format!("{what}, expected a file")));
    }
    let too_big = |n: u64| format!("file is {n} bytes, more than the {max} expected here");
    if meta.len() > max {
        return Err(bad(ErrorKind::InvalidData, too_big(meta.len())));
    }
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(max + 1).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > max {
        return Err(bad(ErrorKind::InvalidData, too_big(bytes.len() as u64)));
    }
    Ok(bytes)
}

/// [`read_bounded`] for a UTF-8 JSON or text file of at most [`MAX_JSON_BYTES`].
pub fn read_json_text(path: &Path) -> Result<String> {
    let bytes = read_bounded(path, MAX_JSON_BYTES)?;
    String::from_utf8(bytes).map_err(|_| {
        Error::io(path, std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
    })
}

/// A `config.json`'s text parsed into `T` and checked by `validate`; the error is a message
/// without a path (the caller names the file).
pub fn parse_config<T: serde::de::DeserializeOwned>(
    text: &str,
    validate: impl FnOnce(&T) -> std::result::Result<(), String>,
) -> std::result::Result<T, String> {
    let cfg: T = serde_json::from_str(text).map_err(|e| format!("invalid JSON: {e}"))?;
    validate(&cfg)?;
    Ok(cfg)
}

/// What [`write_atomic`]'s temporary names carry between the file name and `<pid>-<n>`.
const TMP_MARK: &str = ".tmp-";

/// Removes the temporary files that [`write_atomic`] left in `dir` when its process was
/// killed (those whose process no longer runs); returns how many it removed.
///
/// Only names of the form `.<name>.tmp-<pid>-<n>` are touched. Where processes cannot be
/// looked up (no `/proc`), nothing is removed.
pub fn remove_stale_temporaries(dir: &Path) -> Result<usize> {
    if !Path::new("/proc/self").exists() {
        return Ok(0);
    }
    let mut removed = 0;
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let Ok(entry) = entry else { continue };
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = temporary_pid(&name) else { continue };
        let alive = Path::new("/proc").join(pid.to_string()).exists();
        let is_file = entry.file_type().is_ok_and(|t| t.is_file());
        if !alive && is_file && std::fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    Ok(removed)
}

/// The process id in a [`write_atomic`] temporary name, or `None` for any other name.
fn temporary_pid(name: &str) -> Option<u32> {
    let rest = name.strip_prefix('.')?;
    let (_, tail) = rest.rsplit_once(TMP_MARK)?;
    let (pid, n) = tail.split_once('-')?;
    n.parse::<u64>().ok()?;
    pid.parse().ok()
}

/// Checks that files can be created in `dir`, by creating and removing a temporary one, so
/// that a read-only output folder is refused before any work.
pub fn check_writable(dir: &Path) -> Result<()> {
    let probe = dir.join(format!(".depthkit-probe{TMP_MARK}{}-{}", std::process::id(), unique()));
    std::fs::File::create(&probe).map_err(|e| Error::io(dir, e))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    COUNTER.fetch_add(1, Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        let err = write_atomic(&path, |w| {
            w.write_all(b"partial").unwrap();
            Err(Error::bad_input("boom"))
        });
        assert!(err.is_err());
        assert!(!path.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn stale_temporaries_are_removed_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        // A pid that cannot exist (above the kernel's maximum) and our own.
        let dead = dir.path().join(".x.npy.tmp-4194305-0");
        let live = dir.path().join(format!(".x.png.tmp-{}-7", std::process::id()));
        let other = dir.path().join(".notes.tmp-1-x");
        for p in [&dead, &live, &other] {
            std::fs::write(p, b"partial").unwrap();
        }
        assert_eq!(temporary_pid(".x.npy.tmp-4194305-0"), Some(4194305));
        if Path::new("/proc/self").exists() {
            assert_eq!(remove_stale_temporaries(dir.path()).unwrap(), 1);
            assert!(!dead.exists());
        }
        assert!(live.exists() && other.exists());
    }

    #[test]
    fn bounded_reads_refuse_devices_folders_and_large_files() {
        let dir = tempfile::tempdir().unwrap();
        let small = dir.path().join("a.json");
        std::fs::write(&small, b"{}").unwrap();
        assert_eq!(read_json_text(&small).unwrap(), "{}");
        assert!(read_bounded(&small, 1).unwrap_err().to_string().contains("more than the 1"));
        assert!(read_json_text(dir.path()).unwrap_err().to_string().contains("a folder"));
        if Path::new("/dev/zero").exists() {
            let e = read_json_text(Path::new("/dev/zero")).unwrap_err().to_string();
            assert!(e.contains("not a regular file"), "{e}");
        }
    }

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(shown(Path::new("a/b c.png")), "a/b c.png");
        assert_eq!(shown(Path::new("x\nerror: forged.png")), "x\\nerror: forged.png");
        assert_eq!(escape("\u{1b}[2Jé"), "\\u{1b}[2Jé");
    }

    #[test]
    fn successful_write_replaces() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/out.bin");
        write_bytes_atomic(&path, b"one").unwrap();
        write_bytes_atomic(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
    }
}

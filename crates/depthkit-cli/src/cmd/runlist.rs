//! What lets N copies of one `predict` command share a folder (`--shard`), read long input
//! lists (`--from-list`) and leave a record per input (`--log`): the pieces for job arrays.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use depthkit::fsutil::shown;
use sha2::{Digest, Sha256};

/// `--shard I/N`: this process takes the inputs whose key hashes to `I` modulo `N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let hint = "expected I/N with 0 ≤ I < N, e.g. 0/4 (I as SLURM_ARRAY_TASK_ID or \
                    JOB_COMPLETION_INDEX count, from 0)";
        let (i, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: {hint}"))?;
        let parse = |v: &str| v.trim().parse::<u64>().map_err(|_| format!("{s:?}: {hint}"));
        let (index, count) = (parse(i)?, parse(n)?);
        if count == 0 || index >= count {
            return Err(format!("{s:?}: {hint}"));
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// Whether the input with this key is this shard's. The key is the input's path as its
    /// outputs are named (relative to the folder argument it was found in, `/`-separated), so
    /// it does not depend on the other inputs, the order of the arguments or where the folder
    /// is mounted: the first 8 bytes of its SHA-256, big-endian, modulo N.
    pub fn owns(&self, key: &str) -> bool {
        let digest = Sha256::digest(key.as_bytes());
        let mut head = [0u8; 8];
        head.copy_from_slice(&digest[..8]);
        u64::from_be_bytes(head) % self.count == self.index
    }
}

/// The key [`Shard::owns`] hashes for an input: its folder under `--out` and its file name.
pub fn shard_key(rel_dir: &Path, file_name: &str) -> String {
    let mut parts: Vec<String> =
        rel_dir.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    parts.push(file_name.to_string());
    parts.join("/")
}

/// The paths of a `--from-list` file (`-` for stdin): one per line, as they would be given on
/// the command line; blank lines are skipped, and nothing else is interpreted (no comments,
/// no quoting), so that any file name can be listed.
pub fn read_list(list: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let read = |r: &mut dyn BufRead| -> std::io::Result<Vec<PathBuf>> {
        let mut out = Vec::new();
        for line in r.lines() {
            let line = line?;
            let line = line.strip_suffix('\r').unwrap_or(&line);
            if !line.trim().is_empty() {
                out.push(PathBuf::from(line));
            }
        }
        Ok(out)
    };
    let paths = if list == Path::new("-") {
        read(&mut std::io::stdin().lock()).context("--from-list -: cannot read stdin")?
    } else {
        let meta = std::fs::metadata(list)
            .with_context(|| format!("--from-list {}: cannot read", shown(list)))?;
        if meta.is_dir() {
            anyhow::bail!(
                "--from-list {}: is a folder; give it as an input instead, or a file listing \
                 one path per line",
                shown(list)
            );
        }
        let file = File::open(list)
            .with_context(|| format!("--from-list {}: cannot read", shown(list)))?;
        read(&mut std::io::BufReader::new(file)).with_context(|| {
            format!("--from-list {}: cannot read (not UTF-8 text?)", shown(list))
        })?
    };
    Ok(paths)
}

/// `--log FILE`: one JSON line per input, appended, so that the runs that resume a job and
/// the shards of one job can share a log. Each line is written whole in one `write` on a
/// file opened for appending, and flushed, so a killed run leaves only whole lines.
pub struct RunLog {
    file: Option<File>,
    path: PathBuf,
}

/// What happened to one input.
pub enum Status<'a> {
    Ok { outputs: &'a [PathBuf] },
    Skipped,
    Error { message: &'a str },
}

impl RunLog {
    pub fn open(path: Option<&Path>) -> anyhow::Result<Self> {
        let Some(path) = path else { return Ok(RunLog { file: None, path: PathBuf::new() }) };
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("--log {}: cannot open for appending", shown(path)))?;
        Ok(RunLog { file: Some(file), path: path.to_path_buf() })
    }

    /// Appends the line of one input (`None` for a problem found while scanning the inputs).
    pub fn record(
        &mut self,
        input: Option<&Path>,
        status: Status<'_>,
        seconds: f64,
    ) -> anyhow::Result<()> {
        let Some(file) = self.file.as_mut() else { return Ok(()) };
        let text = |p: &Path| p.to_string_lossy().into_owned();
        let mut line = serde_json::json!({
            "input": input.map(text),
            "status": match status { Status::Ok { .. } => "ok", Status::Skipped => "skipped",
                                      Status::Error { .. } => "error" },
            "seconds": (seconds * 1e4).round() / 1e4,
            "pid": std::process::id(),
        });
        match status {
            Status::Ok { outputs } => {
                line["outputs"] = outputs.iter().map(|p| text(p)).collect::<Vec<_>>().into();
            }
            Status::Error { message } => line["message"] = message.into(),
            Status::Skipped => {}
        }
        let mut bytes = serde_json::to_vec(&line)?;
        bytes.push(b'\n');
        file.write_all(&bytes)
            .and_then(|()| file.flush())
            .with_context(|| format!("--log {}: cannot write", shown(&self.path)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_refuse_what_is_not_i_of_n() {
        assert_eq!("2/5".parse::<Shard>(), Ok(Shard { index: 2, count: 5 }));
        for bad in ["5/5", "1/0", "a/2", "3", "-1/2", "1/2/3"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn every_key_belongs_to_exactly_one_shard_and_the_split_is_even() {
        let n = 4;
        let mut sizes = [0usize; 4];
        for k in 0..2000 {
            let key = shard_key(Path::new("a/b"), &format!("img{k}.png"));
            let owners: Vec<u64> =
                (0..n).filter(|&i| Shard { index: i, count: n }.owns(&key)).collect();
            assert_eq!(owners.len(), 1, "{key}");
            sizes[owners[0] as usize] += 1;
        }
        assert!(sizes.iter().all(|&s| (400..600).contains(&s)), "{sizes:?}");
    }

    #[test]
    fn the_key_is_the_path_under_out_with_forward_slashes() {
        assert_eq!(shard_key(Path::new(""), "x.png"), "x.png");
        assert_eq!(shard_key(Path::new("a/b"), "x.png"), "a/b/x.png");
        // A published value, so that other tools can reproduce the split.
        let digest = Sha256::digest(b"x.png");
        let v = u64::from_be_bytes(digest[..8].try_into().unwrap());
        assert!(Shard { index: v % 7, count: 7 }.owns("x.png"));
    }
}

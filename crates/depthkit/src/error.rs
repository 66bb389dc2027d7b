//! The library's error type.
//!
//! Every variant that concerns a file carries its path, so that a message shown to a user always
//! names the file and the problem (ripgrep's `ignore::Error::WithPath` is the model). The CLI adds
//! context with `anyhow`; the library never prints and never exits.

use std::path::{Path, PathBuf};

/// Result alias used throughout the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in depthkit.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An operating-system error while reading or writing `path`. (The I/O error is part of the
    /// message, not a separate `source`, so that an error chain prints it once.)
    #[error("{}: {cause}", shown(path))]
    Io { path: PathBuf, cause: std::io::Error },

    /// An image file that cannot be decoded, is truncated, or is too large.
    #[error("{}: {message}", shown(path))]
    Image { path: PathBuf, message: String },

    /// A `.npy` file that cannot be read or has the wrong dtype or shape.
    #[error("{}: {message}", shown(path))]
    Npy { path: PathBuf, message: String },

    /// A model configuration (`config.json`, `preprocessor_config.json`) that is missing,
    /// malformed or inconsistent.
    #[error("{}: {message}", shown(path))]
    Config { path: PathBuf, message: String },

    /// A video file that cannot be read or written: not a video, truncated or damaged, or a
    /// container or codec that depthkit does not decode (`message` says which).
    #[error("{}: {message}", shown(path))]
    Video { path: PathBuf, message: String },

    /// A checkpoint that does not match the model: missing, unused or mis-shaped tensors.
    #[error("{}: {message}", shown(path))]
    Checkpoint { path: PathBuf, message: String },

    /// A dataset problem: empty dataset, corrupt sample, inconsistent files.
    #[error("{}: {message}", shown(path))]
    Dataset { path: PathBuf, message: String },

    /// A camera that cannot be had: an intrinsics file (JSON, COLMAP `cameras.txt`) that is
    /// malformed or holds an unsupported model, or an image whose EXIF gives no focal length.
    #[error("{}: {message}", shown(path))]
    Camera { path: PathBuf, message: String },

    /// A metric depth map to align to that cannot be used (wrong size, negative values), or a
    /// scale-and-shift fit that cannot be made from it (`known` pixels with a value).
    #[error("{}: {message}", shown(path))]
    Alignment { path: PathBuf, known: usize, message: String },

    /// No sample of the training (or validation) part of a dataset can be used: each would be
    /// skipped (unreadable, or a mask without a valid pixel). `path` is the dataset.
    #[error("{}: {message}", shown(path))]
    NoUsableSamples {
        path: PathBuf,
        /// `training` or `validation`.
        part: String,
        /// Usable samples found (fewer than needed).
        usable: usize,
        /// Samples of that part.
        total: usize,
        message: String,
    },

    /// A resumed run's dataset (`path`) no longer gives the train/validation split recorded in
    /// the run's `run.json`: samples were added, removed or renamed.
    #[error("{}: {message}", shown(path))]
    SplitMismatch {
        path: PathBuf,
        /// The run folder.
        run_dir: PathBuf,
        /// Train and validation samples now.
        now: (usize, usize),
        /// Train and validation samples when the run started.
        recorded: (usize, usize),
        message: String,
    },

    /// Training stopped on a non-finite loss: at `epoch` (1-based) and `step` (the batch
    /// within the epoch; `None` for the validation loss after the epoch).
    #[error("{message}")]
    Diverged {
        /// The epoch, from 1.
        epoch: u64,
        /// The batch within the epoch, from 0; `None` when the validation loss diverged.
        step: Option<usize>,
        /// The loss (NaN or infinite).
        loss: f64,
        /// The whole message: what was kept and what to try.
        message: String,
    },

    /// An array or tensor whose shape does not fit the operation `op`.
    #[error("{op}: expected {expected}, got {got}")]
    Shape {
        /// The operation, e.g. `colorize` or `loss`.
        op: String,
        /// What it needs.
        expected: String,
        /// What it was given.
        got: String,
    },

    /// Something depthkit does not implement, e.g. a resampling filter of a preprocessor config.
    #[error("unsupported {what}")]
    Unsupported {
        /// What is not supported, with the alternatives when there are some.
        what: String,
    },

    /// A problem with the model hub (download failure, offline mode without a cached copy).
    #[error("{0}")]
    Hub(String),

    /// An argument or input that the library cannot work with, e.g. a tensor of the wrong shape.
    #[error("{0}")]
    BadInput(String),

    /// A kernel refused its operands: shapes that do not fit, or kernels this CPU cannot run.
    #[error(transparent)]
    Kernel(#[from] depthkit_kernels::KernelError),

    /// An error from the tensor library.
    #[error(transparent)]
    Candle(#[from] candle::Error),
}

/// Library errors inside a tensor op travel as candle errors (what candle's op traits
/// return), wrapped whole so that their message is unchanged.
impl From<Error> for candle::Error {
    fn from(e: Error) -> Self {
        candle::Error::wrap(e)
    }
}

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), cause: source }
    }

    /// An [`Error::Image`] for `path`.
    pub fn image(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Image { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Npy`] for `path`.
    pub fn npy(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Npy { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Config`] for `path`.
    pub fn config(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Config { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Video`] for `path`.
    pub fn video(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Video { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Checkpoint`] for `path`.
    pub fn checkpoint(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Checkpoint { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Dataset`] for `path`.
    pub fn dataset(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Dataset { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Shape`] for `op`.
    pub fn shape(
        op: impl Into<String>,
        expected: impl Into<String>,
        got: impl Into<String>,
    ) -> Self {
        Error::Shape { op: op.into(), expected: expected.into(), got: got.into() }
    }

    /// An [`Error::Camera`].
    pub fn camera(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Camera { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// An [`Error::Alignment`].
    pub fn alignment(path: impl AsRef<Path>, known: usize, message: impl Into<String>) -> Self {
        Error::Alignment { path: path.as_ref().to_path_buf(), known, message: message.into() }
    }

    /// An [`Error::Unsupported`].
    pub fn unsupported(what: impl Into<String>) -> Self {
        Error::Unsupported { what: what.into() }
    }

    /// An [`Error::BadInput`].
    pub fn bad_input(message: impl Into<String>) -> Self {
        Error::BadInput(message.into())
    }
}

/// A path as shown in messages: lossy UTF-8 with control characters escaped (`\n`, `\u{1b}`),
/// so that a file name cannot forge a line of the log or move the terminal's cursor.
pub fn shown(path: &Path) -> String {
    escape(&path.to_string_lossy())
}

/// `s` with its control characters escaped as Rust escapes them; everything else as it is.
pub fn escape(s: &str) -> String {
    if !s.chars().any(char::is_control) {
        return s.to_string();
    }
    s.chars()
        .map(|c| if c.is_control() { c.escape_default().to_string() } else { c.to_string() })
        .collect()
}

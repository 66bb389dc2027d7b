//! Finding a model's files: a local directory, a single checkpoint file, or a Hugging Face hub id.
//!
//! Hub downloads go through the `hf-hub` client into the standard cache, so files are shared
//! with Python's `huggingface_hub`. The environment is honoured as Python honours it:
//! `HF_HOME` (cache at `$HF_HOME/hub`), `HF_ENDPOINT` (another server, e.g. a mirror) and
//! `HF_HUB_OFFLINE` (use only the cache; a clear error when a file is not there).

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Where a model's files are.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFiles {
    /// How the user named the model (hub id or path), for reports.
    pub source: String,
    /// `config.json`; `None` for a bare original checkpoint whose variant is known from its name.
    pub config: Option<PathBuf>,
    /// The weights (`model.safetensors`, or an original `.pth`/`.safetensors`).
    pub weights: PathBuf,
    /// `preprocessor_config.json`, when present.
    pub preprocessor: Option<PathBuf>,
}

/// Weight file names tried in a local directory, in order.
const WEIGHT_NAMES: &[&str] = &["model.safetensors", "pytorch_model.bin"];

/// Resolves `spec`: an existing directory or file, else a hub id `org/name[@revision]`.
pub fn resolve(spec: &str) -> Result<ModelFiles> {
    let path = Path::new(spec);
    if path.is_dir() {
        return resolve_dir(spec, path);
    }
    if path.is_file() {
        return Ok(ModelFiles {
            source: spec.to_string(),
            config: None,
            weights: path.to_path_buf(),
            preprocessor: None,
        });
    }
    if looks_like_path(spec) {
        return Err(Error::config(path, "no such model directory or checkpoint file"));
    }
    resolve_hub(spec)
}

fn looks_like_path(spec: &str) -> bool {
    spec.starts_with('.')
        || spec.starts_with('/')
        || spec.starts_with('~')
        || spec.contains('\\')
        || spec.matches('/').count() != 1
        || spec.ends_with(".safetensors")
        || spec.ends_with(".pth")
}

/// A local model directory: `config.json` + weights (+ optional `preprocessor_config.json`).
pub fn resolve_dir(source: &str, dir: &Path) -> Result<ModelFiles> {
    let config = dir.join("config.json");
    if !config.is_file() {
        return Err(Error::config(dir, "model directory has no config.json"));
    }
    let weights = WEIGHT_NAMES.iter().map(|n| dir.join(n)).find(|p| p.is_file());
    let weights = match weights {
        Some(w) => w,
        None => {
            // A single other checkpoint file (e.g. an original-layout .pth or .safetensors).
            let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| Error::io(dir, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    matches!(
                        p.extension().and_then(|e| e.to_str()),
                        Some("safetensors") | Some("pth") | Some("pt")
                    )
                })
                .collect();
            found.sort();
            match found.len() {
                1 => found.remove(0),
                0 => {
                    return Err(Error::config(
                        dir,
                        "model directory has no weights (model.safetensors or a .pth file)",
                    ))
                }
                _ => {
                    return Err(Error::config(
                        dir,
                        format!(
                        "model directory has several checkpoint files and no model.safetensors: {}",
                        found
                            .iter()
                            .map(|p| p.display().to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                    ))
                }
            }
        }
    };
    let pre = dir.join("preprocessor_config.json");
    Ok(ModelFiles {
        source: source.to_string(),
        config: Some(config),
        weights,
        preprocessor: pre.is_file().then_some(pre),
    })
}

/// True when `HF_HUB_OFFLINE` is set to a true value (as huggingface_hub reads it).
pub fn offline() -> bool {
    std::env::var("HF_HUB_OFFLINE")
        .map(|v| matches!(v.trim().to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on"))
        .unwrap_or(false)
}

/// Splits `org/name@revision`.
fn split_revision(spec: &str) -> (&str, Option<&str>) {
    match spec.split_once('@') {
        Some((id, rev)) if !rev.is_empty() => (id, Some(rev)),
        _ => (spec, None),
    }
}

/// One repository on the hub, reached through the standard cache: with `HF_HUB_OFFLINE` only
/// the cache is read, otherwise missing files are downloaded into it. Both the Depth Anything
/// models and the training's pretrained encoders are fetched through this.
#[cfg(feature = "hub")]
pub(crate) struct HubRepo {
    id: String,
    cache: hf_hub::Cache,
    cached: hf_hub::CacheRepo,
    api: Option<hf_hub::api::sync::ApiRepo>,
}

#[cfg(feature = "hub")]
impl HubRepo {
    /// Opens `spec` (`org/name[@revision]`); no file is fetched yet.
    pub(crate) fn open(spec: &str) -> Result<Self> {
        use hf_hub::{Repo, RepoType};
        let (id, revision) = split_revision(spec);
        let repo = match revision {
            Some(r) => Repo::with_revision(id.to_string(), RepoType::Model, r.to_string()),
            None => Repo::model(id.to_string()),
        };
        let cache = hf_hub::Cache::from_env();
        let cached = cache.repo(repo.clone());
        let api = if offline() {
            None
        } else {
            let api = hf_hub::api::sync::ApiBuilder::from_env()
                .with_progress(std::io::IsTerminal::is_terminal(&std::io::stderr()))
                .build()
                .map_err(|e| Error::Hub(format!("cannot set up the hub client: {e}")))?;
            Some(api.repo(repo))
        };
        Ok(HubRepo { id: id.to_string(), cache, cached, api })
    }

    /// The repository id, without the revision.
    pub(crate) fn id(&self) -> &str {
        &self.id
    }

    /// True when only the cache is read (`HF_HUB_OFFLINE`).
    pub(crate) fn is_offline(&self) -> bool {
        self.api.is_none()
    }

    /// The local cache folder, for messages.
    pub(crate) fn cache_path(&self) -> &Path {
        self.cache.path()
    }

    /// The hub's address, for messages.
    pub(crate) fn endpoint() -> String {
        std::env::var("HF_ENDPOINT").unwrap_or_else(|_| "https://huggingface.co".into())
    }

    /// The file `name` of the repository: `Ok(None)` when it is not in the cache (offline) or
    /// the repository has no such file (a 404); any other failure is the download's message.
    pub(crate) fn get(&self, name: &str) -> std::result::Result<Option<PathBuf>, String> {
        match &self.api {
            None => Ok(self.cached.get(name)),
            Some(api) => match api.get(name) {
                Ok(p) => Ok(Some(p)),
                Err(e) if e.to_string().contains("404") => Ok(None),
                Err(e) => Err(e.to_string()),
            },
        }
    }
}

#[cfg(feature = "hub")]
fn resolve_hub(spec: &str) -> Result<ModelFiles> {
    let repo = HubRepo::open(spec)?;
    let id = repo.id();
    let fetch = |name: &str| -> Result<PathBuf> {
        match repo.get(name) {
            Ok(Some(p)) => Ok(p),
            Ok(None) if repo.is_offline() => Err(Error::Hub(format!(
                "model {id:?}: {name} is not in the local cache {} and HF_HUB_OFFLINE is set; \
                 download it once online, or pass a local directory to --model",
                repo.cache_path().display()
            ))),
            Ok(None) => {
                Err(Error::Hub(format!("model {id:?} on {} has no {name}", HubRepo::endpoint())))
            }
            Err(e) => Err(Error::Hub(format!(
                "cannot download {name} of model {id:?} from {}: {e} (no network? set \
                 HF_HUB_OFFLINE=1 to use the cache only, or pass a local directory)",
                HubRepo::endpoint()
            ))),
        }
    };
    let config = fetch("config.json")?;
    let weights = fetch("model.safetensors")?;
    let preprocessor = repo.get("preprocessor_config.json").map_err(|e| {
        Error::Hub(format!(
            "cannot download preprocessor_config.json of model {id:?} from {}: {e}",
            HubRepo::endpoint()
        ))
    })?;
    Ok(ModelFiles { source: spec.to_string(), config: Some(config), weights, preprocessor })
}

#[cfg(not(feature = "hub"))]
fn resolve_hub(spec: &str) -> Result<ModelFiles> {
    let _ = split_revision(spec);
    Err(Error::Hub(format!(
        "{spec:?} is not a local directory, and depthkit was built without the `hub` feature"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_and_ids_are_told_apart() {
        assert!(!looks_like_path("depth-anything/Depth-Anything-V2-Small-hf"));
        assert!(looks_like_path("./models/x"));
        assert!(looks_like_path("a/b/c"));
        assert!(looks_like_path("weights.pth"));
        assert_eq!(split_revision("a/b@v1"), ("a/b", Some("v1")));
        assert_eq!(split_revision("a/b"), ("a/b", None));
    }

    #[test]
    fn missing_directory_is_a_clear_error() {
        let err = resolve("./definitely/not/here").unwrap_err().to_string();
        assert!(err.contains("definitely/not/here") && err.contains("no such model"), "{err}");
        let dir = tempfile::tempdir().unwrap();
        let err = resolve(dir.path().to_str().unwrap()).unwrap_err().to_string();
        assert!(err.contains("no config.json"), "{err}");
    }
}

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

/// The `model_type` of a Video Depth Anything `config.json`.
const VIDEO_MODEL_TYPE: &str = "video_depth_anything";

/// Where a Video Depth Anything model's files are, or `None` when `spec` names another kind
/// of model. Recognised without downloading anything but what the model needs:
/// - a folder whose `config.json` has `"model_type": "video_depth_anything"` (with one
///   checkpoint file), or a folder without `config.json` holding one official checkpoint
///   (`[metric_]video_depth_anything_vit{s,b,l}.pth`);
/// - such a checkpoint file itself;
/// - a hub id of an official repository (`depth-anything/Video-Depth-Anything-{Small,Base,Large}`
///   and `depth-anything/Metric-Video-Depth-Anything-*`): its checkpoint is downloaded, and its
///   `config.json` when it has one (the official repositories have none: the checkpoint's name
///   then gives the geometry).
pub fn resolve_video(spec: &str) -> Result<Option<ModelFiles>> {
    let path = Path::new(spec);
    let official = |p: &Path| {
        p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
            n.to_ascii_lowercase().contains(VIDEO_MODEL_TYPE)
                && matches!(p.extension().and_then(|e| e.to_str()), Some("pth" | "safetensors"))
        })
    };
    if path.is_dir() {
        let config = path.join("config.json");
        if config.is_file() {
            let text = crate::fsutil::read_json_text(&config)?;
            let video = serde_json::from_str::<serde_json::Value>(&text)
                .ok()
                .and_then(|v| v.get("model_type")?.as_str().map(|t| t == VIDEO_MODEL_TYPE))
                .unwrap_or(false);
            return if video { resolve_dir(spec, path).map(Some) } else { Ok(None) };
        }
        let mut found: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| Error::io(path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && official(p))
            .collect();
        return Ok(match found.len() {
            1 => Some(ModelFiles {
                source: spec.to_string(),
                config: None,
                weights: found.remove(0),
                preprocessor: None,
            }),
            _ => None,
        });
    }
    if path.is_file() {
        return Ok(official(path).then(|| ModelFiles {
            source: spec.to_string(),
            config: None,
            weights: path.to_path_buf(),
            preprocessor: None,
        }));
    }
    if looks_like_path(spec) {
        return Ok(None);
    }
    match video_checkpoint_name(split_revision(spec).0) {
        Some(name) => resolve_video_hub(spec, &name).map(Some),
        None => Ok(None),
    }
}

/// The checkpoint file of an official Video Depth Anything repository id:
/// `depth-anything/Video-Depth-Anything-Small` → `video_depth_anything_vits.pth`,
/// `depth-anything/Metric-Video-Depth-Anything-Large` → `metric_video_depth_anything_vitl.pth`.
pub fn video_checkpoint_name(id: &str) -> Option<String> {
    let name = id.rsplit('/').next()?.to_ascii_lowercase();
    let (metric, rest) = match name.strip_prefix("metric-") {
        Some(r) => (true, r),
        None => (false, name.as_str()),
    };
    let size = rest.strip_prefix("video-depth-anything-")?;
    let vit = match size {
        "small" => "vits",
        "base" => "vitb",
        "large" => "vitl",
        _ => return None,
    };
    Some(format!("{}video_depth_anything_{vit}.pth", if metric { "metric_" } else { "" }))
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

#[cfg(feature = "hub")]
fn resolve_video_hub(spec: &str, checkpoint: &str) -> Result<ModelFiles> {
    let repo = HubRepo::open(spec)?;
    let id = repo.id();
    let weights = match repo.get(checkpoint) {
        Ok(Some(p)) => p,
        Ok(None) if repo.is_offline() => {
            return Err(Error::Hub(format!(
                "model {id:?}: {checkpoint} is not in the local cache {} and HF_HUB_OFFLINE is \
                 set; download it once online, or pass a local checkpoint to --model",
                repo.cache_path().display()
            )))
        }
        Ok(None) => {
            return Err(Error::Hub(format!(
                "model {id:?} on {} has no {checkpoint}",
                HubRepo::endpoint()
            )))
        }
        Err(e) => {
            return Err(Error::Hub(format!(
                "cannot download {checkpoint} of model {id:?} from {}: {e} (no network? set \
                 HF_HUB_OFFLINE=1 to use the cache only, or pass a local checkpoint)",
                HubRepo::endpoint()
            )))
        }
    };
    // Optional: a repository may describe another geometry than its file name says.
    let config = repo.get("config.json").map_err(|e| {
        Error::Hub(format!(
            "cannot download config.json of model {id:?} from {}: {e}",
            HubRepo::endpoint()
        ))
    })?;
    Ok(ModelFiles { source: spec.to_string(), config, weights, preprocessor: None })
}

#[cfg(not(feature = "hub"))]
fn resolve_video_hub(spec: &str, _checkpoint: &str) -> Result<ModelFiles> {
    resolve_hub(spec)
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
    fn video_repositories_name_their_checkpoints() {
        let name = |id: &str| video_checkpoint_name(id);
        assert_eq!(
            name("depth-anything/Video-Depth-Anything-Small").as_deref(),
            Some("video_depth_anything_vits.pth")
        );
        assert_eq!(
            name("depth-anything/Metric-Video-Depth-Anything-Large").as_deref(),
            Some("metric_video_depth_anything_vitl.pth")
        );
        assert_eq!(name("depth-anything/Depth-Anything-V2-Small-hf"), None);
        assert_eq!(name("depth-anything/Video-Depth-Anything-Huge"), None);
        assert!(resolve_video("depth-anything/Depth-Anything-V2-Small-hf").unwrap().is_none());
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

//! A model directory: `config.json` (a [`ModelCard`]: every setting, the command and seed
//! that trained it), `model.bpk` (burnpack weights) and `training.csv` (per-epoch loss and
//! accuracy). Loading checks everything and returns an error, never a panic, for a missing,
//! corrupt or mismatched file.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use super::{Brain, BrainConfig, CentralCnn, CentralCnnConfig, HostBrain, TrainingConfig};
use crate::world::ViewSpec;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.bpk";

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
}

fn invalid(path: &Path, reason: impl ToString) -> ModelError {
    ModelError::Invalid {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// A robot team (star library or Complete-⟨N⟩ fusion).
    Team,
    /// The centralized full-image CNN.
    Central,
}

/// The mission settings a model was trained with; the defaults of its missions.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct TeamSettings {
    pub robots: usize,
    pub delta: usize,
    pub horizon: usize,
    pub view: ViewSpec,
    /// Communication range r, pixels.
    pub range: f32,
    /// Largest move per step, pixels.
    pub speed: f32,
    /// (width, height) of the maps.
    pub map_size: [usize; 2],
}

/// How the weights were made.
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
pub struct TrainingRecord {
    /// The exact `mapswarm train …` command line.
    pub command: String,
    pub seed: u64,
    pub epochs: usize,
    pub phase1_epochs: usize,
    pub epochs_done: usize,
    pub batch: usize,
    pub lr: f64,
    pub train_maps: usize,
    pub validation_maps: usize,
    pub wall_seconds: f64,
    /// Accuracy (%) on the held-out validation maps of the training split after the kept epoch.
    pub validation_accuracy: Option<f64>,
    /// The epoch whose weights `model.bpk` holds (see [`super::KeptEpoch`]); absent in models
    /// trained before it was recorded, which hold their last.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kept_epoch: Option<usize>,
    /// How often each star degree 0..=δ occurred in phase-2 training steps.
    pub degree_histogram: Vec<u64>,
    /// Parts each batch's gradient was computed in (`train --shards`); absent = 1, as every
    /// model trained before the option was.
    #[serde(default = "one_shard")]
    pub shards: usize,
    /// The burn backend it trained on (`train --device`); absent = flex, the CPU.
    #[serde(default)]
    pub device: super::TrainingDevice,
    /// The machines it trained on ([`crate::machine::describe`]), each once, in the order
    /// they first ran it: a resumed run adds its own. Absent in models trained before it was
    /// recorded; a run resumed from such a card names those legs
    /// [`crate::machine::UNRECORDED_LEGS`].
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub machines: Vec<String>,
    /// Every setting of the run (absent in models trained before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<TrainingConfig>,
    /// Team sizes scored on the validation maps after each epoch (`validation_accuracy` is
    /// their mean); empty: the card's `robots`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub validation_team_sizes: Vec<usize>,
    /// The kept epoch's validation accuracy (%) per team size, `(robots, accuracy)`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub validation_by_robots: Vec<(usize, f64)>,
}

fn one_shard() -> usize {
    1
}

#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct ModelCard {
    pub kind: ModelKind,
    /// Dataset it was trained on (`mnist`, `campus`, …).
    pub dataset: String,
    pub classes: Vec<String>,
    pub brain: Option<BrainConfig>,
    pub central: Option<CentralCnnConfig>,
    pub team: TeamSettings,
    pub training: TrainingRecord,
}

/// The networks of a model.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one per loaded model, never in bulk
pub enum Net {
    Team(Brain),
    Central(CentralCnn),
}

/// A model ready to run, with its card.
#[derive(Debug, Clone)]
pub struct LoadedModel {
    /// The directory's name, e.g. `mnist-star4`.
    pub name: String,
    pub dir: PathBuf,
    pub card: ModelCard,
    pub net: Net,
    /// A team's networks on the host, for missions and evaluations (`None` for a central CNN).
    pub host: Option<std::sync::Arc<HostBrain>>,
}

impl LoadedModel {
    pub fn brain(&self) -> Option<&Brain> {
        match &self.net {
            Net::Team(b) => Some(b),
            Net::Central(_) => None,
        }
    }

    /// The team's networks for inference ([`super::Exec::Infer`]).
    pub fn host(&self) -> Option<&HostBrain> {
        self.host.as_deref()
    }
}

/// Reads and checks `dir/config.json`.
pub fn read_card(dir: &Path) -> Result<ModelCard, ModelError> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| invalid(&path, e))?;
    let mut value: serde_json::Value = serde_json::from_str(&text).map_err(|e| invalid(&path, format!("not JSON: {e}")))?;
    fill_defaults(&mut value);
    let card: ModelCard = serde_json::from_value(value).map_err(|e| invalid(&path, format!("not a model config: {e}")))?;
    match card.kind {
        ModelKind::Team if card.brain.is_none() => return Err(invalid(&path, "a team model needs a \"brain\" section")),
        ModelKind::Central if card.central.is_none() => return Err(invalid(&path, "a central model needs a \"central\" section")),
        _ => {}
    }
    Ok(card)
}

/// A card saved before a setting existed was made with the value that is its default now:
/// a central model's hidden width and dropout (128, none), a training's kept epoch (the
/// last). Its card says so on reading. (A burn `Config` read as a nested serde field takes
/// no defaults of its own.)
fn fill_defaults(card: &mut serde_json::Value) {
    if let Some(central) = card.get_mut("central").and_then(|c| c.as_object_mut()) {
        central.entry("hidden").or_insert(serde_json::json!(128));
        central.entry("dropout").or_insert(serde_json::json!(0.0));
    }
    if let Some(settings) = card.pointer_mut("/training/settings").and_then(|t| t.as_object_mut()) {
        settings.entry("keep").or_insert(serde_json::json!("Last"));
    }
}

/// Loads a model directory onto `device`.
pub fn load_model(dir: &Path, device: &Device) -> Result<LoadedModel, ModelError> {
    let card = read_card(dir)?;
    let weights = dir.join(WEIGHTS_FILE);
    if !weights.is_file() {
        return Err(invalid(&weights, "weights file not found"));
    }
    let net = match card.kind {
        ModelKind::Team => {
            let brain = card.brain.as_ref().expect("checked by read_card").init(device);
            Net::Team(
                brain
                    .try_load_file(&weights)
                    .map_err(|e| invalid(&weights, format!("cannot load weights: {e}")))?,
            )
        }
        ModelKind::Central => {
            let cnn = card.central.as_ref().expect("checked by read_card").init(device);
            Net::Central(
                cnn.try_load_file(&weights)
                    .map_err(|e| invalid(&weights, format!("cannot load weights: {e}")))?,
            )
        }
    };
    let name = dir
        .canonicalize()
        .unwrap_or_else(|_| dir.to_path_buf())
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "model".into());
    Ok(LoadedModel {
        name,
        dir: dir.to_path_buf(),
        card,
        host: match &net {
            Net::Team(brain) => Some(std::sync::Arc::new(HostBrain::new(brain))),
            Net::Central(_) => None,
        },
        net,
    })
}

/// Writes `config.json` and `model.bpk` into `dir` (created if needed).
pub fn save_model(dir: &Path, card: &ModelCard, net: &Net) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(|e| invalid(dir, e))?;
    let weights = dir.join(WEIGHTS_FILE);
    let tmp = dir.join("model.bpk.tmp");
    let result = match net {
        Net::Team(b) => b.valid().save_file(&tmp),
        Net::Central(c) => c.valid().save_file(&tmp),
    };
    result.map_err(|e| invalid(&weights, format!("cannot save weights: {e}")))?;
    std::fs::rename(&tmp, &weights).map_err(|e| invalid(&weights, e))?;
    save_card(dir, card)
}

/// Writes `dir/config.json` alone.
pub fn save_card(dir: &Path, card: &ModelCard) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(card).expect("a card always serializes");
    std::fs::write(dir.join(CONFIG_FILE), text + "\n").map_err(|e| invalid(&dir.join(CONFIG_FILE), e))
}

//! Checkpoints: the weights (and Adam's moments) as safetensors, and a JSON metadata file with
//! the architecture (ordered layers whose tensor names match the weights), the normalisation,
//! the training settings, the dataset's sha256, the step, the data position and the losses.
//!
//! Keys, as the contract says: `checkpoints/step-{step:08}.safetensors` and
//! `checkpoints/step-{step:08}.json`. The JSON holds the weights file's sha256, so the JSON
//! alone identifies (and verifies) a checkpoint; it is written after the weights, so a
//! checkpoint whose JSON exists is complete.
//!
//! Weight tensors are F32, named as in the architecture (`conv1.weight`, ..., `fc2.bias`).
//! Adam's state is stored beside them as `adam.exp_avg.<name>` and `adam.exp_avg_sq.<name>`;
//! readers that only want the model (Python, evaluation) ignore those.

use crate::adam::{Adam, AdamConfig};
use crate::arch::Architecture;
use crate::data::DataConfig;
use crate::model::{ModelError, Normalisation, PushNet};
use pushgen_artifacts::keys::{checkpoint_stem, parse_checkpoint_meta_file};
use pushgen_artifacts::sha256_hex;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// Value of the metadata's `format` field.
pub const CHECKPOINT_FORMAT: &str = "pushgen-checkpoint";
/// Version of the checkpoint format; other versions are refused.
pub const CHECKPOINT_VERSION: u32 = 1;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The metadata is not valid JSON of this format.
    #[error("checkpoint metadata {path}: {reason}")]
    Metadata {
        /// Where it came from.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The weights do not match the metadata's sha256, or are not safetensors.
    #[error("checkpoint weights {path}: {reason}")]
    Weights {
        /// Where they came from.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The model could not be built from the weights.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

/// The training settings recorded in a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainSettings {
    /// Adam's hyper-parameters.
    pub adam: AdamConfig,
    /// Batching, split and shuffle.
    pub data: DataConfig,
    /// Steps the run is configured for.
    pub total_steps: u64,
    /// How the learning rate changes over the steps (left out of the JSON when constant, so
    /// that checkpoints of constant-rate runs keep their bytes).
    #[serde(default, skip_serializing_if = "LrSchedule::is_constant")]
    pub lr_schedule: LrSchedule,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Steps between validations.
    pub validate_every: u64,
    /// Seed of the initial weights.
    pub init_seed: u64,
    /// The step the run started from: its parent checkpoint's in a DAgger round, 0 for a run
    /// from fresh weights (left out of the JSON then, so that such checkpoints keep their
    /// bytes). The learning rate's schedule runs over `first_step..total_steps`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub first_step: u64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// What the checkpoint was trained on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetInfo {
    /// The dataset's identity ([`crate::data::ShardSource::dataset_sha256`]: the sha256 of
    /// its shard listing).
    pub manifest_sha256: String,
    /// Shards.
    pub shards: u64,
    /// Training records.
    pub train_records: u64,
    /// Validation records.
    pub validation_records: u64,
    /// Training sequences.
    pub train_sequences: u64,
    /// Validation sequences.
    pub validation_sequences: u64,
}

use pushgen_proto::LrSchedule;

/// One point of the loss curve (defined with the report that plots it).
pub use pushgen_artifacts::LossPoint;

/// The JSON metadata of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Always [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// Always [`CHECKPOINT_VERSION`].
    pub version: u32,
    /// Ordered layers; their tensor names are the weights' names.
    pub architecture: Architecture,
    /// Input/output normalisation (fitted on the training split).
    pub normalisation: Normalisation,
    /// How it was trained.
    pub training: TrainSettings,
    /// What it was trained on.
    pub dataset: DatasetInfo,
    /// Optimiser steps taken.
    pub step: u64,
    /// Epoch of the next batch.
    pub epoch: u64,
    /// Index within that epoch of the next batch.
    pub batch_in_epoch: u64,
    /// The loss curve so far.
    pub losses: Vec<LossPoint>,
    /// The latest training loss (mean since the previous point).
    pub train_loss: Option<f64>,
    /// The latest validation loss.
    pub validation_loss: Option<f64>,
    /// Sum of the training losses since the last loss point (so a resumed run's next point
    /// averages the same steps as an uninterrupted run's).
    pub pending_loss_sum: f64,
    /// Steps since the last loss point.
    pub pending_loss_steps: u64,
    /// File name of the weights (beside the JSON).
    pub weights_file: String,
    /// sha256 of the weights file.
    pub weights_sha256: String,
    /// sha256 of the weights the run started from (a DAgger round's parent checkpoint); left
    /// out for a run from fresh weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent_weights_sha256: Option<String>,
}

impl CheckpointMeta {
    /// The metadata of a run that has not taken a step yet. [`Checkpoint::capture`] fills in
    /// the format, the architecture, the normalisation and the weights' name and sha256.
    pub fn new(training: TrainSettings, dataset: DatasetInfo) -> Self {
        Self {
            format: CHECKPOINT_FORMAT.into(),
            version: CHECKPOINT_VERSION,
            architecture: Architecture { layers: Vec::new() },
            normalisation: Normalisation::IDENTITY,
            training,
            dataset,
            step: 0,
            epoch: 0,
            batch_in_epoch: 0,
            losses: Vec::new(),
            train_loss: None,
            validation_loss: None,
            pending_loss_sum: 0.0,
            pending_loss_steps: 0,
            weights_file: String::new(),
            weights_sha256: String::new(),
            parent_weights_sha256: None,
        }
    }
}

/// A checkpoint in memory: metadata and the safetensors bytes it describes.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// The metadata.
    pub meta: CheckpointMeta,
    /// The safetensors bytes (weights, then Adam's moments).
    pub weights: Vec<u8>,
}

fn tensor_bytes(t: &Tensor) -> Result<(Vec<usize>, Vec<u8>), ModelError> {
    let t = t
        .detach()
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous();
    let n = t.numel();
    let mut v = vec![0f32; n];
    t.f_copy_data(&mut v, n)?;
    let shape = t.size().iter().map(|&d| d as usize).collect();
    Ok((shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
}

impl Checkpoint {
    /// Snapshots `net` and `adam` (the metadata's other fields are taken from `meta`;
    /// `format`, `version`, `architecture`, `normalisation`, `weights_file` and
    /// `weights_sha256` are set here).
    pub fn capture(
        net: &PushNet,
        adam: Option<&Adam>,
        mut meta: CheckpointMeta,
    ) -> Result<Self, CheckpointError> {
        let mut named: Vec<(String, Tensor)> = net
            .parameters()
            .iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect();
        if let Some(adam) = adam {
            named.extend(adam.state_tensors(net.parameters()));
        }
        let data = named
            .iter()
            .map(|(n, t)| tensor_bytes(t).map(|(s, b)| (n.clone(), s, b)))
            .collect::<Result<Vec<_>, _>>()?;
        let views = data
            .iter()
            .map(|(n, s, b)| {
                TensorView::new(Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| CheckpointError::Weights {
                        path: "(memory)".into(),
                        reason: e.to_string(),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let weights =
            safetensors::serialize(views, None).map_err(|e| CheckpointError::Weights {
                path: "(memory)".into(),
                reason: e.to_string(),
            })?;
        meta.format = CHECKPOINT_FORMAT.into();
        meta.version = CHECKPOINT_VERSION;
        meta.architecture = net.architecture().clone();
        meta.normalisation = *net.normalisation();
        meta.weights_file = format!("{}.safetensors", checkpoint_stem(meta.step));
        meta.weights_sha256 = sha256_hex(&weights);
        Ok(Self { meta, weights })
    }

    /// The metadata as pretty JSON.
    pub fn meta_json(&self) -> Vec<u8> {
        serde_json::to_vec_pretty(&self.meta).unwrap_or_default()
    }

    /// Parses metadata and weights, checking the format, the version, the architecture and
    /// the weights' sha256. `origin` names the checkpoint in errors.
    pub fn from_parts(
        meta_json: &[u8],
        weights: Vec<u8>,
        origin: &str,
    ) -> Result<Self, CheckpointError> {
        let meta: CheckpointMeta =
            serde_json::from_slice(meta_json).map_err(|e| CheckpointError::Metadata {
                path: origin.into(),
                reason: e.to_string(),
            })?;
        if meta.format != CHECKPOINT_FORMAT || meta.version != CHECKPOINT_VERSION {
            return Err(CheckpointError::Metadata {
                path: origin.into(),
                reason: format!(
                    "format {} version {}; this trainer reads {CHECKPOINT_FORMAT} version {CHECKPOINT_VERSION}",
                    meta.format, meta.version
                ),
            });
        }
        meta.architecture
            .shapes()
            .map_err(|e| CheckpointError::Metadata {
                path: origin.into(),
                reason: e.to_string(),
            })?;
        let sha = sha256_hex(&weights);
        if sha != meta.weights_sha256 {
            return Err(CheckpointError::Weights {
                path: format!("{origin} ({})", meta.weights_file),
                reason: format!(
                    "sha256 is {sha}, the metadata says {}: the file is corrupt or from another checkpoint",
                    meta.weights_sha256
                ),
            });
        }
        Ok(Self { meta, weights })
    }

    /// Every tensor of the weights file, on the CPU.
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>, CheckpointError> {
        let err = |reason: String| CheckpointError::Weights {
            path: self.meta.weights_file.clone(),
            reason,
        };
        let st = SafeTensors::deserialize(&self.weights).map_err(|e| err(e.to_string()))?;
        let mut out = HashMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != Dtype::F32 {
                return Err(err(format!("tensor {name} is {:?}, not F32", view.dtype())));
            }
            // safetensors checked that the shape's product matches the bytes present; a
            // dimension can still exceed i64 (libtorch's size type) when another one is 0.
            let shape = view
                .shape()
                .iter()
                .map(|&d| i64::try_from(d))
                .collect::<Result<Vec<i64>, _>>()
                .map_err(|_| {
                    err(format!(
                        "tensor {name} has shape {:?}: a dimension exceeds {}",
                        view.shape(),
                        i64::MAX
                    ))
                })?;
            let v: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            let tensor = Tensor::f_from_slice(&v)
                .and_then(|t| t.f_reshape(&shape))
                .map_err(|e| err(format!("tensor {name} of shape {shape:?}: {e}")))?;
            out.insert(name, tensor);
        }
        Ok(out)
    }

    /// The model, on `device`.
    pub fn model(&self, device: Device) -> Result<PushNet, CheckpointError> {
        let mut tensors = self.tensors()?;
        let names: Vec<String> = self
            .meta
            .architecture
            .tensors()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        let model_tensors = names
            .iter()
            .filter_map(|n| tensors.remove_entry(n))
            .collect();
        Ok(PushNet::from_tensors(
            &self.meta.architecture,
            self.meta.normalisation,
            device,
            model_tensors,
        )?)
    }

    /// The model and Adam's state restored from the checkpoint, for resuming.
    pub fn model_and_optimiser(
        &self,
        device: Device,
        adam: AdamConfig,
    ) -> Result<(PushNet, Adam), CheckpointError> {
        let net = self.model(device)?;
        let mut tensors = self.tensors()?;
        let opt = Adam::restore(adam, net.parameters(), self.meta.step, &mut tensors).map_err(
            |reason| CheckpointError::Weights {
                path: self.meta.weights_file.clone(),
                reason,
            },
        )?;
        Ok((net, opt))
    }

    /// Writes `<dir>/step-XXXXXXXX.safetensors` then `<dir>/step-XXXXXXXX.json` (each via a
    /// temporary file and a rename); returns the JSON's path.
    pub fn write_to_dir(&self, dir: &Path) -> Result<PathBuf, CheckpointError> {
        std::fs::create_dir_all(dir).map_err(|source| CheckpointError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        let stem = checkpoint_stem(self.meta.step);
        write_atomic(&dir.join(format!("{stem}.safetensors")), &self.weights)?;
        let json = dir.join(format!("{stem}.json"));
        write_atomic(&json, &self.meta_json())?;
        Ok(json)
    }

    /// Reads the checkpoint whose metadata is `json`. The weights are beside it: the file of
    /// the same stem (a campaign's `step-XXXXXXXX-{sha16}.safetensors` next to its JSON), else
    /// the metadata's `weights_file` (a local `step-XXXXXXXX.safetensors`).
    pub fn read(json: &Path) -> Result<Self, CheckpointError> {
        let io = |path: &Path| {
            let p = path.display().to_string();
            move |source| CheckpointError::Io { path: p, source }
        };
        let meta_bytes = std::fs::read(json).map_err(io(json))?;
        let meta: CheckpointMeta =
            serde_json::from_slice(&meta_bytes).map_err(|e| CheckpointError::Metadata {
                path: json.display().to_string(),
                reason: e.to_string(),
            })?;
        let same_stem = json.with_extension("safetensors");
        let weights_path = if same_stem.is_file() {
            same_stem
        } else {
            json.parent()
                .unwrap_or(Path::new("."))
                .join(&meta.weights_file)
        };
        let weights = std::fs::read(&weights_path).map_err(io(&weights_path))?;
        Self::from_parts(&meta_bytes, weights, &json.display().to_string())
    }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("tmp");
    let err = |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// Where training keeps its checkpoints: a local directory, the artifact store (with the
/// coordinator's registration), memory in tests.
pub trait CheckpointStore {
    /// The checkpoint with the highest step, if any.
    fn latest(&self) -> Result<Option<Checkpoint>, CheckpointError>;
    /// Stores a checkpoint (rewriting one of the same step with the same bytes is fine).
    fn save(&mut self, checkpoint: &Checkpoint) -> Result<(), CheckpointError>;
}

/// Checkpoints as files in one directory (`step-XXXXXXXX.{safetensors,json}`).
#[derive(Debug, Clone)]
pub struct DirCheckpointStore {
    dir: PathBuf,
}

impl DirCheckpointStore {
    /// A store in `dir` (created on the first save).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Steps of the checkpoints present (those whose JSON exists), ascending.
    pub fn steps(&self) -> Vec<u64> {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return Vec::new();
        };
        let mut steps: Vec<u64> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| parse_checkpoint_meta_file(&e.file_name().into_string().ok()?))
            .collect();
        steps.sort_unstable();
        steps
    }
}

impl CheckpointStore for DirCheckpointStore {
    fn latest(&self) -> Result<Option<Checkpoint>, CheckpointError> {
        match self.steps().last() {
            None => Ok(None),
            Some(&step) => {
                Checkpoint::read(&self.dir.join(format!("{}.json", checkpoint_stem(step))))
                    .map(Some)
            }
        }
    }
    fn save(&mut self, checkpoint: &Checkpoint) -> Result<(), CheckpointError> {
        checkpoint.write_to_dir(&self.dir).map(|_| ())
    }
}

/// Checkpoints kept in memory (tests, and callers that upload them elsewhere).
#[derive(Debug, Default, Clone)]
pub struct MemoryCheckpointStore {
    /// Every saved checkpoint, in save order.
    pub saved: Vec<Checkpoint>,
}

impl CheckpointStore for MemoryCheckpointStore {
    fn latest(&self) -> Result<Option<Checkpoint>, CheckpointError> {
        Ok(self.saved.iter().max_by_key(|c| c.meta.step).cloned())
    }
    fn save(&mut self, checkpoint: &Checkpoint) -> Result<(), CheckpointError> {
        self.saved.push(checkpoint.clone());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> CheckpointMeta {
        let training = TrainSettings {
            adam: AdamConfig::default(),
            data: DataConfig::default(),
            total_steps: 1,
            lr_schedule: pushgen_proto::LrSchedule::Constant,
            checkpoint_every: 1,
            validate_every: 1,
            init_seed: 1,
            first_step: 0,
        };
        let dataset = DatasetInfo {
            manifest_sha256: String::new(),
            shards: 0,
            train_records: 0,
            validation_records: 0,
            train_sequences: 0,
            validation_sequences: 0,
        };
        CheckpointMeta::new(training, dataset)
    }

    /// safetensors bytes of one F32 tensor `w` of `shape` with no data (a shape with a 0).
    fn empty_tensor(shape: &str) -> Vec<u8> {
        let header = format!(r#"{{"w":{{"dtype":"F32","shape":{shape},"data_offsets":[0,0]}}}}"#);
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out
    }

    /// Regression found by fuzzing (`fuzz_checkpoint`): a dimension past i64::MAX next to a 0
    /// passes safetensors' size check and made `reshape` panic.
    #[test]
    fn a_dimension_beyond_i64_is_an_error_not_a_panic() {
        let ck = |shape: &str| Checkpoint {
            meta: meta(),
            weights: empty_tensor(shape),
        };
        let e = ck("[0,9223372036854775808]")
            .tensors()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tensor w has shape [0, 9223372036854775808]"),
            "{e}"
        );
        let fine = ck("[0,9223372036854775807]").tensors().unwrap();
        assert_eq!(fine["w"].size(), vec![0, i64::MAX]);
    }
}

//! Training as a library: [`train`] streams batches from a [`ShardSource`], minimises the
//! head's loss ([`head_loss`]: the mean squared error of the normalised push for the paper's
//! regression head) with Adam, validates periodically, takes
//! checkpoints into a [`CheckpointStore`] and resumes from the store's latest one.
//!
//! Resuming restores the weights, Adam's moments and step count, and the data position
//! (epoch, batch within the epoch), and the batch order is a pure function of the seed; so a
//! run stopped after a checkpoint and restarted computes the same updates as one that was
//! never stopped (on the same device and thread count; `tests/train.rs` checks the weights
//! are bit-identical on the CPU).

use crate::adam::{Adam, AdamConfig};
use crate::arch::{ACTION_LOGITS, Architecture, Head, IMAGE_CHANNELS, IMAGE_SIDE, OUTPUT_DIM};
use crate::checkpoint::{
    Checkpoint, CheckpointError, CheckpointMeta, CheckpointStore, DatasetInfo, LossPoint,
    TrainSettings,
};
use crate::data::{BatchStream, DataConfig, DataError, DatasetScan, ShardSource, densify, scan};
use crate::model::{ModelError, PushNet};
use pushgen_proto::LrSchedule;
use pushgen_sim::PushAction;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;
use tch::{Device, Kind, Reduction, Tensor};

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Reading the data failed (a corrupt shard is named here).
    #[error(transparent)]
    Data(#[from] DataError),
    /// A checkpoint could not be stored or restored.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The model could not be built.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// The latest checkpoint belongs to another run.
    #[error("cannot resume from the checkpoint at step {step}: {reason}")]
    Incompatible {
        /// Its step.
        step: u64,
        /// What differs.
        reason: String,
    },
    /// The configuration is unusable.
    #[error("training configuration: {0}")]
    Config(String),
    /// The loss became NaN or infinite.
    #[error("the training loss is {loss} at step {step}: lower the learning rate")]
    Diverged {
        /// The step.
        step: u64,
        /// The loss.
        loss: f64,
    },
}

/// Everything a training run is configured with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The network.
    pub architecture: Architecture,
    /// Adam's hyper-parameters.
    pub adam: AdamConfig,
    /// Batching, split and shuffle.
    pub data: DataConfig,
    /// Optimiser steps in total (a resumed run stops at the same step).
    pub total_steps: u64,
    /// How the learning rate changes over the steps (Adam's `lr` is the rate at step 1).
    pub lr_schedule: LrSchedule,
    /// Steps between checkpoints (a final one is always taken).
    pub checkpoint_every: u64,
    /// Steps between validations (and loss-curve points).
    pub validate_every: u64,
    /// Seed of the initial weights.
    pub init_seed: u64,
    /// The step a run from a parent checkpoint starts at (the parent's step; see
    /// [`train_from`]); 0 for a run from fresh weights. The schedule runs over
    /// `first_step..total_steps`.
    #[serde(default)]
    pub first_step: u64,
}

impl TrainConfig {
    /// Checks the numbers.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.architecture
            .shapes()
            .map_err(|e| TrainError::Config(e.to_string()))?;
        let bad = |m: &str| Err(TrainError::Config(m.into()));
        if self.data.batch_size == 0 {
            return bad("batch size must be positive");
        }
        if self.checkpoint_every == 0 || self.validate_every == 0 {
            return bad("checkpoint and validation intervals must be positive");
        }
        if !(0.0..1.0).contains(&self.data.validation_fraction) {
            return bad("the validation fraction must be in [0, 1)");
        }
        if !(self.adam.lr > 0.0 && self.adam.lr.is_finite()) {
            return bad("the learning rate must be positive");
        }
        if self.first_step >= self.total_steps && self.first_step > 0 {
            return bad("a run from a parent checkpoint must end after the parent's step");
        }
        Ok(())
    }

    /// The settings recorded in checkpoints.
    pub fn settings(&self) -> TrainSettings {
        TrainSettings {
            adam: self.adam,
            data: self.data,
            total_steps: self.total_steps,
            lr_schedule: self.lr_schedule,
            checkpoint_every: self.checkpoint_every,
            validate_every: self.validate_every,
            init_seed: self.init_seed,
            first_step: self.first_step,
        }
    }
}

/// What the progress callback is told after each step.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// Steps done.
    pub step: u64,
    /// Total steps of the run.
    pub total_steps: u64,
    /// Epoch of the batch just trained on.
    pub epoch: u64,
    /// This step's training loss.
    pub loss: f64,
    /// The loss-curve point taken after this step (mean training loss since the previous
    /// point, validation loss), when this step validated.
    pub loss_point: Option<LossPoint>,
    /// The step of the checkpoint taken after this step, if one was.
    pub checkpoint: Option<u64>,
    /// Training images per second since the run (or resume) started.
    pub images_per_s: f64,
}

/// What the callback wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Keep training.
    Continue,
    /// Stop now without another checkpoint (a lost lease, a shutdown, a test's "kill").
    Stop,
}

/// How a run ended.
#[derive(Debug)]
pub struct TrainOutcome {
    /// The last checkpoint taken (the final one unless the run was stopped).
    pub checkpoint: Option<Checkpoint>,
    /// Step the run resumed from, if it did.
    pub resumed_from: Option<u64>,
    /// Steps done when it returned.
    pub step: u64,
    /// Whether the callback stopped it before `total_steps`.
    pub stopped: bool,
    /// Training images per second over this invocation (0 when no step ran).
    pub images_per_s: f64,
    /// The dataset pass's findings.
    pub dataset: DatasetInfo,
}

/// Mean loss of `net` over `records`, in batches of `batch` (NaN for no records): the
/// normalised MSE per component for the regression head, [`head_loss`] for the
/// classification head.
pub fn validation_loss(net: &PushNet, records: &[crate::data::Record], batch: usize) -> f64 {
    if records.is_empty() {
        return f64::NAN;
    }
    let _guard = tch::no_grad_guard();
    let mut sum = 0.0;
    for chunk in records.chunks(batch.max(1)) {
        let b = densify(chunk, 0, 0);
        let (x, y) = batch_tensors(&b.images, &b.actions, net.device());
        sum += match net.head() {
            Head::Regression => net
                .forward(&x)
                .mse_loss(&net.normalise_output(&y), Reduction::Sum)
                .double_value(&[]),
            Head::Classification => {
                let labels = label_tensor(&b.labels, net.device());
                head_loss(net, &x, &y, &labels).double_value(&[]) * chunk.len() as f64
            }
        };
    }
    match net.head() {
        Head::Regression => sum / (records.len() as f64 * OUTPUT_DIM as f64),
        Head::Classification => sum / records.len() as f64,
    }
}

/// Dense host buffers -> ([B, 2, 100, 100], [B, 2]) tensors on `device`.
pub fn batch_tensors(images: &[f32], actions: &[f32], device: Device) -> (Tensor, Tensor) {
    let b = (actions.len() / 2) as i64;
    let x = Tensor::from_slice(images)
        .reshape([b, IMAGE_CHANNELS, IMAGE_SIDE, IMAGE_SIDE])
        .to_device(device);
    let y = Tensor::from_slice(actions)
        .reshape([b, OUTPUT_DIM])
        .to_device(device);
    (x, y)
}

/// The expert's action indices as a [B] int64 tensor on `device`.
pub fn label_tensor(labels: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(labels).to_device(device)
}

/// The mean training loss of a batch (`x` raw images, `y` the expert's pushes in m, `labels`
/// its action indices): for the regression head the MSE of the normalised push; for the
/// classification head the cross-entropy of the logits on the expert's action plus the MSE
/// of the normalised direction over the batch's perpendicular pushes (zero when it has none).
pub fn head_loss(net: &PushNet, x: &Tensor, y: &Tensor, labels: &Tensor) -> Tensor {
    let out = net.forward(x);
    let target = net.normalise_output(y);
    match net.head() {
        Head::Regression => out.mse_loss(&target, Reduction::Mean),
        Head::Classification => {
            let logits = out.narrow(1, 0, ACTION_LOGITS);
            let direction = out.narrow(1, ACTION_LOGITS, OUTPUT_DIM);
            let ce = logits.cross_entropy_loss::<Tensor>(labels, None, Reduction::Mean, -100, 0.0);
            let perpendicular = labels
                .eq(PushAction::Perpendicular3.index() as i64)
                .to_kind(Kind::Float);
            let squared = (direction - target)
                .square()
                .sum_dim_intlist(1, false, Kind::Float);
            let count = perpendicular.sum(Kind::Float).clamp_min(1.0);
            ce + (squared * &perpendicular).sum(Kind::Float) / (count * OUTPUT_DIM as f64)
        }
    }
}

/// One optimiser step on a batch: forward, [`head_loss`], backward, Adam. Returns the loss.
pub fn train_step(net: &PushNet, adam: &mut Adam, x: &Tensor, y: &Tensor, labels: &Tensor) -> f64 {
    let params = net.parameters();
    Adam::zero_grad(params);
    let loss = head_loss(net, x, y, labels);
    loss.backward();
    adam.step(params);
    loss.double_value(&[])
}

/// Trains per `config` on `source`, resuming from `store`'s latest checkpoint if there is one.
/// `progress` is called after every step and may stop the run.
pub fn train(
    config: &TrainConfig,
    source: Arc<dyn ShardSource>,
    store: &mut dyn CheckpointStore,
    device: Device,
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<TrainOutcome, TrainError> {
    train_from(config, source, store, device, None, progress)
}

/// [`train`], starting (when `store` has no checkpoint yet) from `parent`'s weights, Adam
/// moments, normalisation and loss curve instead of fresh weights: a DAgger round's training
/// continues its parent's on more data. The parent's step must be `config.first_step`; the
/// run's steps continue its count up to `config.total_steps`, and its data pass starts at
/// epoch 0 of the new dataset. Without a parent this is [`train`].
pub fn train_from(
    config: &TrainConfig,
    source: Arc<dyn ShardSource>,
    store: &mut dyn CheckpointStore,
    device: Device,
    parent: Option<&Checkpoint>,
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<TrainOutcome, TrainError> {
    config.validate()?;
    if let Some(p) = parent {
        let step = p.meta.step;
        if p.meta.architecture != config.architecture {
            return Err(TrainError::Incompatible {
                step,
                reason: "its architecture differs from this run's".into(),
            });
        }
        if step != config.first_step {
            return Err(TrainError::Config(format!(
                "the run starts at step {}, its parent checkpoint is at step {step}",
                config.first_step
            )));
        }
    }
    let scanned: DatasetScan = scan(&*source, &config.data)?;
    let dataset = DatasetInfo {
        manifest_sha256: scanned.dataset_sha256.clone(),
        shards: scanned.shards as u64,
        train_records: scanned.train_records,
        validation_records: scanned.validation_records,
        train_sequences: scanned.train_sequences,
        validation_sequences: scanned.validation_sequences,
    };
    tracing::info!(
        shards = dataset.shards,
        train_records = dataset.train_records,
        validation_records = dataset.validation_records,
        dataset = %dataset.manifest_sha256,
        "dataset scanned"
    );
    let latest = store.latest()?;
    let (net, mut adam, mut meta, resumed_from) = match latest {
        Some(ck) => {
            let step = ck.meta.step;
            let check = |ok: bool, what: &str| {
                if ok {
                    Ok(())
                } else {
                    Err(TrainError::Incompatible {
                        step,
                        reason: format!("its {what} differs from this run's"),
                    })
                }
            };
            check(ck.meta.architecture == config.architecture, "architecture")?;
            check(
                ck.meta.dataset.manifest_sha256 == dataset.manifest_sha256,
                "dataset (manifest sha256)",
            )?;
            check(ck.meta.training == config.settings(), "training settings")?;
            let (net, adam) = ck.model_and_optimiser(device, config.adam)?;
            tracing::info!(step, epoch = ck.meta.epoch, "resuming from checkpoint");
            (net, adam, ck.meta, Some(step))
        }
        None => match parent {
            Some(p) => {
                // The parent's normalisation stays: its weights were fitted to it.
                let (net, adam) = p.model_and_optimiser(device, config.adam)?;
                let mut meta = CheckpointMeta::new(config.settings(), dataset.clone());
                meta.step = p.meta.step;
                meta.losses = p.meta.losses.clone();
                meta.parent_weights_sha256 = Some(p.meta.weights_sha256.clone());
                tracing::info!(step = meta.step, "starting from the parent checkpoint");
                (net, adam, meta, None)
            }
            None => {
                let net = PushNet::new(
                    &config.architecture,
                    scanned.normalisation,
                    device,
                    config.init_seed,
                )?;
                let adam = Adam::new(config.adam, net.parameters());
                let meta = CheckpointMeta::new(config.settings(), dataset.clone());
                (net, adam, meta, None)
            }
        },
    };
    let mut outcome = TrainOutcome {
        checkpoint: None,
        resumed_from,
        step: meta.step,
        stopped: false,
        images_per_s: 0.0,
        dataset,
    };
    if meta.step >= config.total_steps {
        outcome.checkpoint = store.latest()?;
        return Ok(outcome);
    }
    let mut stream = BatchStream::start(source, config.data, meta.epoch, meta.batch_in_epoch)?;
    let started = Instant::now();
    let mut images = 0u64;
    let (mut window_sum, mut window_n) = (meta.pending_loss_sum, meta.pending_loss_steps);
    while meta.step < config.total_steps {
        let batch = stream.next_batch()?;
        let (x, y) = batch_tensors(&batch.images, &batch.actions, device);
        let labels = label_tensor(&batch.labels, device);
        // A pure function of the step, so a resumed run uses the same rates.
        adam.set_lr(
            config.adam.lr
                * config.lr_schedule.factor(
                    meta.step + 1 - config.first_step,
                    config.total_steps - config.first_step,
                ),
        );
        let loss = train_step(&net, &mut adam, &x, &y, &labels);
        meta.step += 1;
        meta.epoch = batch.epoch;
        meta.batch_in_epoch = batch.index + 1;
        images += batch.len() as u64;
        if !loss.is_finite() {
            return Err(TrainError::Diverged {
                step: meta.step,
                loss,
            });
        }
        window_sum += loss;
        window_n += 1;
        let last = meta.step == config.total_steps;
        let mut report = Progress {
            step: meta.step,
            total_steps: config.total_steps,
            epoch: batch.epoch,
            loss,
            loss_point: None,
            checkpoint: None,
            images_per_s: images as f64 / started.elapsed().as_secs_f64().max(1e-9),
        };
        // Periods count from the run's first step, so that a DAgger round whose parent
        // stopped between two periods still validates and checkpoints every period of its own.
        let into_run = meta.step - config.first_step;
        if into_run.is_multiple_of(config.validate_every) || last {
            let v = (!scanned.validation.is_empty())
                .then(|| validation_loss(&net, &scanned.validation, config.data.batch_size));
            let train = window_sum / window_n as f64;
            let point = LossPoint {
                step: meta.step,
                train,
                validation: v,
            };
            meta.losses.push(point);
            meta.train_loss = Some(train);
            meta.validation_loss = v;
            report.loss_point = Some(point);
            (window_sum, window_n) = (0.0, 0);
            tracing::info!(step = meta.step, train, validation = ?v, "validation");
        }
        if into_run.is_multiple_of(config.checkpoint_every) || last {
            (meta.pending_loss_sum, meta.pending_loss_steps) = (window_sum, window_n);
            let ck = Checkpoint::capture(&net, Some(&adam), meta.clone())?;
            store.save(&ck)?;
            report.checkpoint = Some(meta.step);
            outcome.checkpoint = Some(ck);
        }
        outcome.step = meta.step;
        outcome.images_per_s = report.images_per_s;
        if progress(&report) == Control::Stop && !last {
            outcome.stopped = true;
            break;
        }
    }
    Ok(outcome)
}

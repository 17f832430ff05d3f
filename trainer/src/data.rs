//! Training data: where shards come from ([`ShardSource`]; [`DirShardSource`] reads one
//! campaign from a local artifact directory through its `pushgen_artifacts::Manifest`),
//! verification against the listing (the artifacts crate's size and sha256 check, then its
//! shard reader), the train/validation split by sequence, the normalisation statistics, and
//! the batch stream (a background prefetch thread with a seeded shuffle buffer) with bounded
//! memory.
//!
//! Memory: an observation is 80 kB dense but holds only the few hundred pixels that see the
//! cuboid, so records are kept sparse, as the shards store them ([`SparseImage`], ~10 bytes a
//! set pixel), everywhere except in the batch being assembled. What is resident is one shard being decoded, the
//! shuffle buffer ([`DataConfig::shuffle_buffer`] records), the prefetched batches
//! ([`DataConfig::prefetch_batches`]) and the validation records (at most
//! [`DataConfig::max_validation_records`]), whatever the size of the dataset.
//!
//! Order: epoch `e` visits the shards in a permutation drawn from ChaCha8 stream `e` of the
//! seed and shuffles records through the buffer with the same stream; the last partial batch
//! of an epoch is dropped. So the batch sequence is a pure function of (shards, seed), and a
//! resumed run can skip to (epoch, batch) and see exactly the batches it would have seen.

use crate::model::{IMAGE_LEN, Normalisation};
use pushgen_artifacts::keys::{CAMPAIGNS_DIR, MANIFEST_FILE, manifest_key, parse_shard_key};
use pushgen_artifacts::shard::NUM_ACTIONS;
use pushgen_artifacts::{
    ArtifactKind, ArtifactRef, Manifest, ManifestEntry, ShardReader, SparseImage,
};
use pushgen_sim::PushAction;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

/// Why training data could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The source could not deliver a shard's bytes.
    #[error("shard {key}: {reason}")]
    Read {
        /// The shard's key.
        key: String,
        /// What went wrong.
        reason: String,
    },
    /// A shard failed the artifacts crate's checks: its size or sha256 differs from its
    /// listing, or it is not a valid shard (the error names the shard's key).
    #[error(transparent)]
    Shard(#[from] pushgen_artifacts::Error),
    /// A path given as a dataset holds no usable manifest.
    #[error("{}: {reason}", path.display())]
    NotADataset {
        /// The path given (or the manifest found under it).
        path: PathBuf,
        /// What was found and what was expected.
        reason: String,
    },
    /// The listing of the dataset is unusable.
    #[error("dataset: {0}")]
    Dataset(String),
}

/// One shard as listed by its source (from the manifest or the job's input artifacts).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// Artifact key, e.g. `campaigns/c1/shards/6x14/000000-000050.safetensors`.
    pub key: String,
    /// Size of the file, bytes.
    pub size_bytes: u64,
    /// sha256 of the file, lowercase hex.
    pub sha256: String,
    /// Number of records.
    pub records: u64,
}

impl ShardInfo {
    /// The artifact reference the shard's bytes are verified against.
    pub fn artifact_ref(&self) -> ArtifactRef {
        ArtifactRef {
            key: self.key.clone(),
            kind: ArtifactKind::Shard,
            size_bytes: self.size_bytes,
            records: self.records,
            sha256: self.sha256.clone(),
        }
    }
}

impl From<&ManifestEntry> for ShardInfo {
    fn from(e: &ManifestEntry) -> Self {
        Self {
            key: e.key.clone(),
            size_bytes: e.size_bytes,
            sha256: e.sha256.clone(),
            records: e.records,
        }
    }
}

/// Where shards come from: a local directory, the artifact store, memory in tests.
///
/// The loader verifies every shard's size and sha256 against [`ShardSource::shards`] after
/// each [`ShardSource::read`], so an implementation need not.
pub trait ShardSource: Send + Sync {
    /// The shards of the dataset.
    fn shards(&self) -> Vec<ShardInfo>;
    /// The bytes of one shard.
    fn read(&self, shard: &ShardInfo) -> Result<Vec<u8>, DataError>;
    /// sha256 (hex) identifying the dataset, stored in checkpoints. Defaults to
    /// [`dataset_sha256`] of the listing.
    fn dataset_sha256(&self) -> String {
        dataset_sha256(&self.shards())
    }
}

/// The dataset's identity: [`pushgen_artifacts::dataset_sha256`] of the shards' references.
pub fn dataset_sha256(shards: &[ShardInfo]) -> String {
    let refs: Vec<ArtifactRef> = shards.iter().map(ShardInfo::artifact_ref).collect();
    pushgen_artifacts::dataset_sha256(&refs)
}

/// What `pushgen-trainer train --data PATH` accepts, for error messages.
const DATASET_FORMS: &str = "expected a campaign's manifest.json, a campaign directory \
     (ROOT/campaigns/ID holding manifest.json) or an artifact root holding one campaign \
     (ROOT/campaigns/ID/manifest.json: `pushgen up` writes ROOT at DATA/artifacts, \
     `pushgen-trainer gen-data` at its --out)";

/// The shards of one campaign in a local directory laid out like the artifact store: the
/// campaign's manifest at `ROOT/campaigns/{id}/manifest.json` (the artifacts crate's
/// [`Manifest`], as the service's report job and `gen-data` write it) and every artifact at
/// `ROOT/{key}`. The manifest's `shard` artifacts are the dataset; its other artifacts
/// (experts, evaluations, checkpoints, the report) are ignored.
#[derive(Debug, Clone)]
pub struct DirShardSource {
    root: PathBuf,
    manifest_path: PathBuf,
    campaign_id: String,
    shards: Vec<ShardInfo>,
}

impl DirShardSource {
    /// Opens the dataset at `path`, which is one of: a campaign's `manifest.json`; a campaign
    /// directory `ROOT/campaigns/{id}` holding it; an artifact root `ROOT` whose `campaigns/`
    /// holds exactly one campaign with a manifest. Nothing is read but the manifest; every
    /// shard is verified against it when it is read.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let found = find_manifest(path)?;
        let manifest_path = std::fs::canonicalize(&found).map_err(|e| DataError::NotADataset {
            path: found.clone(),
            reason: format!("cannot resolve it: {e}"),
        })?;
        let not_a_dataset = |reason: String| DataError::NotADataset {
            path: manifest_path.clone(),
            reason,
        };
        let bytes = std::fs::read(&manifest_path)
            .map_err(|e| not_a_dataset(format!("cannot read it: {e}")))?;
        let manifest = Manifest::from_json(MANIFEST_FILE, &bytes)
            .map_err(|e| not_a_dataset(format!("{e}; {DATASET_FORMS}")))?;
        let id = &manifest.campaign_id;
        // Keys are relative to the artifact root, where the manifest lies at its own key.
        let own_key = manifest_key(id);
        let root = manifest_path
            .ancestors()
            .nth(Path::new(&own_key).components().count())
            .filter(|root| root.join(&own_key) == manifest_path)
            .ok_or_else(|| {
                not_a_dataset(format!(
                    "this is campaign {id}'s manifest, whose keys are relative to the artifact \
                     root: it must lie at ROOT/{own_key}"
                ))
            })?
            .to_path_buf();
        let mut shards = Vec::new();
        for e in manifest.of_kind(ArtifactKind::Shard) {
            if parse_shard_key(&e.key).is_none_or(|p| &p.campaign_id != id) {
                return Err(not_a_dataset(format!(
                    "lists {:?} as a shard, which is not a shard key of campaign {id}",
                    e.key
                )));
            }
            shards.push(ShardInfo::from(e));
        }
        if shards.is_empty() {
            return Err(not_a_dataset(format!(
                "campaign {id}'s manifest lists no shards (its {} artifacts hold no rollouts)",
                manifest.artifacts.len()
            )));
        }
        Ok(Self {
            root,
            manifest_path,
            campaign_id: id.clone(),
            shards,
        })
    }

    /// The manifest the dataset was read from.
    pub fn manifest_path(&self) -> &Path {
        &self.manifest_path
    }

    /// The campaign the shards belong to.
    pub fn campaign_id(&self) -> &str {
        &self.campaign_id
    }
}

/// The manifest a dataset path means (see [`DirShardSource::open`]).
fn find_manifest(path: &Path) -> Result<PathBuf, DataError> {
    let fail = |reason: String| DataError::NotADataset {
        path: path.to_path_buf(),
        reason,
    };
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if !path.is_dir() {
        return Err(fail(format!("does not exist; {DATASET_FORMS}")));
    }
    if path.join(MANIFEST_FILE).is_file() {
        return Ok(path.join(MANIFEST_FILE));
    }
    let campaigns = path.join(CAMPAIGNS_DIR);
    if !campaigns.is_dir() {
        return Err(fail(format!(
            "holds neither {MANIFEST_FILE} nor {CAMPAIGNS_DIR}/; {DATASET_FORMS}"
        )));
    }
    let entries = std::fs::read_dir(&campaigns)
        .map_err(|e| fail(format!("cannot list {CAMPAIGNS_DIR}/: {e}")))?;
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| Some(e.ok()?.path().join(MANIFEST_FILE)))
        .filter(|m| m.is_file())
        .collect();
    found.sort();
    match &found[..] {
        [one] => Ok(one.clone()),
        [] => Err(fail(format!(
            "no campaign under {CAMPAIGNS_DIR}/ has a {MANIFEST_FILE} (a campaign's report \
             job writes it when the campaign completes); {DATASET_FORMS}"
        ))),
        many => Err(fail(format!(
            "holds {} campaigns with a manifest; pass one of {}",
            many.len(),
            many.iter()
                .filter_map(|m| m.parent())
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ))),
    }
}

impl ShardSource for DirShardSource {
    fn shards(&self) -> Vec<ShardInfo> {
        self.shards.clone()
    }
    fn read(&self, shard: &ShardInfo) -> Result<Vec<u8>, DataError> {
        std::fs::read(self.root.join(&shard.key)).map_err(|e| DataError::Read {
            key: shard.key.clone(),
            reason: e.to_string(),
        })
    }
}

/// Reads one shard from `source`, verifies its size and sha256 against its listing and
/// parses it with `pushgen-artifacts`' reader (which checks the format, the shapes and the
/// record order): the checks `ShardReader::load` makes on a store.
pub fn read_verified(
    source: &dyn ShardSource,
    shard: &ShardInfo,
) -> Result<ShardReader, DataError> {
    let bytes = source.read(shard)?;
    shard.artifact_ref().verify(&bytes)?;
    let parsed = ShardReader::parse(&shard.key, &bytes)?;
    if parsed.len() as u64 != shard.records {
        return Err(DataError::Dataset(format!(
            "shard {} holds {} records, its listing says {}",
            shard.key,
            parsed.len(),
            shard.records
        )));
    }
    Ok(parsed)
}

/// One training pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The observation.
    pub image: SparseImage,
    /// The expert's push, m.
    pub action: [f32; 2],
    /// The expert's action, its index in `PushAction::ALL` (see [`expert_label`]).
    pub label: u8,
}

/// The index of the action the expert took in a record: the best of its Q-values (ties to
/// the lowest index, as the solver breaks them) when that action's displacement is the
/// recorded push, else the best-valued action whose displacement it is. The Q-values are
/// stored as f32, so two actions the solver told apart in f64 can tie here; the recorded push
/// settles it.
pub fn expert_label(action: [f32; 2], q_values: &[f32; NUM_ACTIONS]) -> u8 {
    let matches = |a: PushAction| match a.fixed_displacement() {
        Some(d) => [d.x as f32, d.y as f32] == action,
        None => {
            let len = (action[0] as f64).hypot(action[1] as f64);
            (len - a.nominal_length()).abs() < 1e-6
        }
    };
    let mut order: Vec<usize> = (0..NUM_ACTIONS).collect();
    // Stable: equal Q-values keep the lower index first.
    order.sort_by(|&a, &b| q_values[b].total_cmp(&q_values[a]));
    let chosen = order
        .iter()
        .copied()
        .find(|&a| matches(PushAction::ALL[a]))
        .unwrap_or(order[0]);
    chosen as u8
}

/// How data is split, shuffled and batched.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DataConfig {
    /// Records per batch.
    pub batch_size: usize,
    /// Fraction of sequences held out for validation.
    pub validation_fraction: f64,
    /// Validation records kept (the first ones in shard-key order); the rest are ignored.
    pub max_validation_records: usize,
    /// Records in the shuffle buffer.
    pub shuffle_buffer: usize,
    /// Batches assembled ahead of the training loop.
    pub prefetch_batches: usize,
    /// Seed of the split, the shard order and the shuffle.
    pub seed: u64,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            batch_size: 64,
            validation_fraction: 0.1,
            max_validation_records: 4096,
            shuffle_buffer: 8192,
            prefetch_batches: 4,
            seed: 1,
        }
    }
}

/// Whether sequence `sequence` of size `size_cm` is held out for validation: the first
/// 8 bytes of sha256(seed LE || size_cm || sequence LE) as a fraction of 2^64, below
/// `fraction`. Whole sequences go to one side, so no frame of a validation rollout is trained on.
pub fn is_validation(seed: u64, size_cm: &str, sequence: i64, fraction: f64) -> bool {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(size_cm.as_bytes());
    h.update(sequence.to_le_bytes());
    let d = h.finalize();
    let v = u64::from_le_bytes(d[..8].try_into().unwrap());
    (v as f64 / 2f64.powi(64)) < fraction
}

/// What a pass over the dataset found: counts, normalisation and the validation records.
#[derive(Debug, Clone)]
pub struct DatasetScan {
    /// sha256 identifying the dataset ([`ShardSource::dataset_sha256`]).
    pub dataset_sha256: String,
    /// Shards.
    pub shards: usize,
    /// Training records.
    pub train_records: u64,
    /// Validation records (all, including those beyond the kept ones).
    pub validation_records: u64,
    /// Training sequences.
    pub train_sequences: u64,
    /// Validation sequences.
    pub validation_sequences: u64,
    /// Normalisation fitted on the training records.
    pub normalisation: Normalisation,
    /// The kept validation records.
    pub validation: Vec<Record>,
}

/// Reads every shard once (verifying each), fits the normalisation on the training split and
/// keeps the validation records. Fails on the first bad shard, naming it.
pub fn scan(source: &dyn ShardSource, config: &DataConfig) -> Result<DatasetScan, DataError> {
    let mut shards = source.shards();
    if shards.is_empty() {
        return Err(DataError::Dataset("no shards".into()));
    }
    shards.sort_by(|a, b| a.key.cmp(&b.key));
    let plane = (IMAGE_LEN / 2) as f64;
    let (mut px_sum, mut px_sq) = ([0f64; 2], [0f64; 2]);
    let (mut a_sum, mut a_sq) = ([0f64; 2], [0f64; 2]);
    let mut scan = DatasetScan {
        dataset_sha256: source.dataset_sha256(),
        shards: shards.len(),
        train_records: 0,
        validation_records: 0,
        train_sequences: 0,
        validation_sequences: 0,
        normalisation: Normalisation::IDENTITY,
        validation: Vec::new(),
    };
    for info in &shards {
        let shard = read_verified(source, info)?;
        let mut last_seq = None;
        let (seqs, actions) = (shard.sequence_ids(), shard.actions());
        let size = &shard.meta().size_label;
        for i in 0..shard.len() {
            let seq = seqs[i];
            let record = shard.record(i);
            let val = is_validation(config.seed, size, seq, config.validation_fraction);
            let new_seq = last_seq != Some(seq);
            last_seq = Some(seq);
            let action = [actions[2 * i], actions[2 * i + 1]];
            if val {
                scan.validation_records += 1;
                scan.validation_sequences += new_seq as u64;
                if scan.validation.len() < config.max_validation_records {
                    scan.validation.push(Record {
                        image: record.image.to_image(),
                        action,
                        label: expert_label(action, &record.q_values),
                    });
                }
                continue;
            }
            scan.train_records += 1;
            scan.train_sequences += new_seq as u64;
            // Over the set pixels only: the others are zeros, which add nothing to either
            // sum, so this is the dense sum bit for bit (same order within each channel).
            let image = shard.record(i).image;
            for pixel in image.xy.chunks_exact(2) {
                for c in 0..2 {
                    let v = pixel[c] as f64;
                    px_sum[c] += v;
                    px_sq[c] += v * v;
                }
            }
            for c in 0..2 {
                let a = action[c] as f64;
                a_sum[c] += a;
                a_sq[c] += a * a;
            }
        }
    }
    if scan.train_records == 0 {
        return Err(DataError::Dataset(format!(
            "no training records: all {} records are in the validation split",
            scan.validation_records
        )));
    }
    let n = scan.train_records as f64;
    let std = |sum: f64, sq: f64, count: f64| {
        let mean = sum / count;
        let var = (sq / count - mean * mean).max(0.0);
        // A constant channel or component would divide by zero: leave it unscaled.
        (mean, if var > 1e-20 { var.sqrt() } else { 1.0 })
    };
    for c in 0..2 {
        let (m, s) = std(px_sum[c], px_sq[c], n * plane);
        scan.normalisation.input_mean[c] = m;
        scan.normalisation.input_std[c] = s;
        let (m, s) = std(a_sum[c], a_sq[c], n);
        scan.normalisation.output_mean[c] = m;
        scan.normalisation.output_std[c] = s;
    }
    Ok(scan)
}

/// A dense batch ready for the network.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Epoch the batch belongs to.
    pub epoch: u64,
    /// Index of the batch within its epoch.
    pub index: u64,
    /// [B, 2, 100, 100] images, channel-major.
    pub images: Vec<f32>,
    /// [B, 2] pushes, m.
    pub actions: Vec<f32>,
    /// [B] the expert's action indices (the classification head's targets).
    pub labels: Vec<i64>,
}

impl Batch {
    /// Records in the batch.
    pub fn len(&self) -> usize {
        self.actions.len() / 2
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// Densifies records into a batch.
pub fn densify(records: &[Record], epoch: u64, index: u64) -> Batch {
    let mut images = vec![0f32; records.len() * IMAGE_LEN];
    let mut actions = Vec::with_capacity(records.len() * 2);
    for (r, out) in records.iter().zip(images.chunks_exact_mut(IMAGE_LEN)) {
        r.image.scatter_into(out);
        actions.extend_from_slice(&r.action);
    }
    Batch {
        epoch,
        index,
        images,
        actions,
        labels: records.iter().map(|r| r.label as i64).collect(),
    }
}

/// The training batches, produced by a background thread, endless (epoch after epoch).
/// Dropping the stream stops the thread.
pub struct BatchStream {
    rx: Option<Receiver<Result<Batch, DataError>>>,
    handle: Option<JoinHandle<()>>,
}

impl BatchStream {
    /// Starts the prefetch thread at batch `skip` of epoch `epoch` (batches before it are
    /// drawn, so the order is the same, but not densified).
    pub fn start(
        source: Arc<dyn ShardSource>,
        config: DataConfig,
        epoch: u64,
        skip: u64,
    ) -> Result<Self, DataError> {
        if config.batch_size == 0 || config.shuffle_buffer == 0 {
            return Err(DataError::Dataset(
                "batch size and shuffle buffer must be positive".into(),
            ));
        }
        let (tx, rx) = sync_channel(config.prefetch_batches.max(1));
        let handle = std::thread::Builder::new()
            .name("pushgen-prefetch".into())
            .spawn(move || producer(&*source, &config, epoch, skip, &tx))
            .map_err(|e| DataError::Dataset(format!("cannot start the prefetch thread: {e}")))?;
        Ok(Self {
            rx: Some(rx),
            handle: Some(handle),
        })
    }

    /// The next batch (blocks until the prefetch thread has one).
    pub fn next_batch(&mut self) -> Result<Batch, DataError> {
        self.rx
            .as_ref()
            .and_then(|rx| rx.recv().ok())
            .unwrap_or_else(|| Err(DataError::Dataset("the prefetch thread stopped".into())))
    }
}

impl Drop for BatchStream {
    fn drop(&mut self) {
        // Closing the channel makes the producer's next send fail, and it returns.
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The epoch's RNG: ChaCha8 stream `epoch` of the seed.
fn epoch_rng(seed: u64, epoch: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(epoch);
    rng
}

fn producer(
    source: &dyn ShardSource,
    config: &DataConfig,
    mut epoch: u64,
    mut skip: u64,
    tx: &SyncSender<Result<Batch, DataError>>,
) {
    let mut shards = source.shards();
    shards.sort_by(|a, b| a.key.cmp(&b.key));
    loop {
        let mut rng = epoch_rng(config.seed, epoch);
        let mut order = shards.clone();
        order.shuffle(&mut rng);
        let mut buffer: Vec<Record> = Vec::with_capacity(config.shuffle_buffer);
        let mut pending: Vec<Record> = Vec::with_capacity(config.batch_size);
        let mut index = 0u64;
        let mut any = false;
        // Emits `pending` as batch `index` when full; false when the consumer is gone.
        let emit = |pending: &mut Vec<Record>, index: &mut u64| -> bool {
            if pending.len() < config.batch_size {
                return true;
            }
            let ok = if *index >= skip {
                tx.send(Ok(densify(pending, epoch, *index))).is_ok()
            } else {
                true
            };
            pending.clear();
            *index += 1;
            ok
        };
        for info in &order {
            let shard = match read_verified(source, info) {
                Ok(s) => s,
                Err(e) => {
                    let _ = tx.send(Err(e));
                    return;
                }
            };
            let (seqs, actions) = (shard.sequence_ids(), shard.actions());
            let size = &shard.meta().size_label;
            for i in 0..shard.len() {
                if is_validation(config.seed, size, seqs[i], config.validation_fraction) {
                    continue;
                }
                any = true;
                let shard_record = shard.record(i);
                let action = [actions[2 * i], actions[2 * i + 1]];
                let record = Record {
                    image: shard_record.image.to_image(),
                    action,
                    label: expert_label(action, &shard_record.q_values),
                };
                if buffer.len() < config.shuffle_buffer {
                    buffer.push(record);
                    continue;
                }
                let j = rng.random_range(0..buffer.len());
                pending.push(std::mem::replace(&mut buffer[j], record));
                if !emit(&mut pending, &mut index) {
                    return;
                }
            }
        }
        buffer.shuffle(&mut rng);
        for record in buffer {
            pending.push(record);
            if !emit(&mut pending, &mut index) {
                return;
            }
        }
        if !any {
            let _ = tx.send(Err(DataError::Dataset("no training records".into())));
            return;
        }
        if index == 0 {
            let _ = tx.send(Err(DataError::Dataset(format!(
                "fewer training records than one batch of {}",
                config.batch_size
            ))));
            return;
        }
        epoch += 1;
        skip = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_label_is_the_best_valued_action_whose_push_was_recorded() {
        let mut q = [0.0f32; NUM_ACTIONS];
        q[PushAction::Left2.index()] = 5.0;
        assert_eq!(
            expert_label([-0.02, 0.0], &q),
            PushAction::Left2.index() as u8
        );
        // A tie goes to the lower index when its push is the recorded one...
        q[PushAction::Forward3.index()] = 5.0;
        assert_eq!(
            expert_label([0.0, 0.03], &q),
            PushAction::Forward3.index() as u8
        );
        // ...and to the action whose push it is otherwise.
        assert_eq!(
            expert_label([-0.02, 0.0], &q),
            PushAction::Left2.index() as u8
        );
        // A perpendicular push along (0.6, -0.8) is no fixed action's.
        q[PushAction::Perpendicular3.index()] = 4.0;
        assert_eq!(
            expert_label([0.018, -0.024], &q),
            PushAction::Perpendicular3.index() as u8
        );
        // A perpendicular push straight ahead is Forward3's push too: the better value wins.
        q[PushAction::Perpendicular3.index()] = 6.0;
        assert_eq!(
            expert_label([0.0, 0.03], &q),
            PushAction::Perpendicular3.index() as u8
        );
    }

    /// The split's hash, computed independently (Python: `hashlib.sha256(struct.pack('<Q',
    /// seed) + size.encode() + struct.pack('<q', sequence))`, first 8 bytes little-endian over
    /// 2^64): sequence 0 of 6x14 with seed 3 lies at 0.0586, sequence 42 at 0.6274, sequence 0
    /// of 4x10 at 0.0101 and sequence 0 of 6x14 with seed 4 at 0.9546.
    #[test]
    fn the_split_is_the_documented_hash_of_seed_size_and_sequence() {
        let pinned = [
            (3, "6x14", 0, 0.058_613_784_641_181_24),
            (3, "6x14", 42, 0.627_376_342_967_734_3),
            (3, "4x10", 0, 0.010_122_302_897_423_054),
            (4, "6x14", 0, 0.954_614_928_702_848_4),
        ];
        for (seed, size, sequence, at) in pinned {
            assert!(
                is_validation(seed, size, sequence, at + 1e-9),
                "{size} {sequence}"
            );
            assert!(
                !is_validation(seed, size, sequence, at - 1e-9),
                "{size} {sequence}"
            );
        }
    }

    #[test]
    fn split_is_by_sequence_and_near_the_fraction() {
        let held = (0..10_000)
            .filter(|&s| is_validation(3, "6x14", s, 0.1))
            .count();
        assert!((900..1100).contains(&held), "{held}");
        // The size enters the hash: about half the sequences differ at a fraction of 0.5.
        let differ = (0..1000)
            .filter(|&s| is_validation(3, "6x14", s, 0.5) != is_validation(3, "4x10", s, 0.5))
            .count();
        assert!(differ > 300, "{differ}");
    }

    /// The dataset's identity is the sha256 of the compact JSON of its listing sorted by key
    /// (the expected digest computed with Python's `json.dumps(..., separators=(',', ':'))`
    /// and `hashlib`), whatever order the source lists the shards in.
    #[test]
    fn the_dataset_identity_is_the_sha256_of_the_sorted_listing() {
        let size = pushgen_sim::CuboidSize::from_cm(6.0, 14.0).unwrap();
        let shard = |begin: u64, records, byte: &str, size_bytes| ShardInfo {
            key: pushgen_artifacts::keys::shard_key("c", size, begin, begin + 2),
            size_bytes,
            sha256: byte.repeat(32),
            records,
        };
        let listing = [shard(0, 7, "ab", 1234), shard(2, 5, "cd", 999)];
        // Python: sha256(json.dumps([{"key": "shards/6x14/000000-000002.safetensors",
        // "records": 7, "sha256": "ab" * 32, "size_bytes": 1234}, {... 2..4, 5, "cd", 999}],
        // separators=(",", ":"), sort_keys=True)).
        let expected = "f09cd53d5bd575184c323d073e6558f1127a50e98dc79f2d39d43ca479ebdc17";
        assert_eq!(dataset_sha256(&listing), expected);
        let reversed = [listing[1].clone(), listing[0].clone()];
        assert_eq!(dataset_sha256(&reversed), expected);
        // The same data in another campaign is the same dataset.
        let elsewhere: Vec<ShardInfo> = listing
            .iter()
            .map(|s| ShardInfo {
                key: s.key.replacen("campaigns/c/", "campaigns/other/", 1),
                ..s.clone()
            })
            .collect();
        assert_eq!(dataset_sha256(&elsewhere), expected);
    }
}

//! Image/action shards: one safetensors file per rollouts job, exactly the table of
//! `docs/SERVICE-CONTRACT.md` ("Shard format"), that the trainer reads through [`ShardReader`]
//! and Python reads with `safetensors.numpy`.
//!
//! | tensor | dtype | shape |
//! | --- | --- | --- |
//! | `observations` | F32 | [N, 2, 100, 100] |
//! | `actions` | F32 | [N, 2] |
//! | `states` | F32 | [N, 5] |
//! | `state_index` | I64 | [N] |
//! | `q_values` | F32 | [N, 8] |
//! | `sequence_ids` | I64 | [N] |
//! | `step_ids` | I64 | [N] |
//!
//! `__metadata__`: `format` = `pushgen-shard`, `version` = `1`, `size_cm` (e.g. `6x14`),
//! `sequence_begin`, `sequence_end`. Records are in strictly increasing (sequence, step) order.
//!
//! # Deterministic bytes
//!
//! The same records give the same bytes on every machine. The `safetensors` crate keeps the
//! metadata in a `HashMap`, so its header's key order changes from run to run; [`ShardWriter`]
//! therefore writes the header itself, canonically (metadata keys sorted, tensors in the order
//! the crate lays them out: descending dtype alignment, then name, so every tensor is aligned),
//! and the data section exactly as `safetensors::serialize` does. A unit test checks that the
//! crate's own serialisation of the same tensors has the same header content and identical data
//! bytes, and the reader parses with the crate.

use crate::error::{Error, Result};
use crate::keys::{parse_shard_key, shard_key, size_label};
use crate::store::{ArtifactKind, ArtifactRef, ArtifactStore};
use bytes::Bytes;
use pushgen_sim::camera::{OBSERVATION_SIDE, Observation};
use pushgen_sim::geometry::CuboidSize;
use pushgen_sim::rollout::Rollout;
use pushgen_sim::world::SceneState;
use safetensors::{Dtype, SafeTensors};

/// The `format` metadata value of every shard.
pub const SHARD_FORMAT: &str = "pushgen-shard";
/// The shard format version this build writes and reads.
pub const SHARD_VERSION: u32 = 1;
/// Observation channels (x, y).
pub const OBS_CHANNELS: usize = 2;
/// Observation side, pixels.
pub const OBS_SIDE: usize = OBSERVATION_SIDE;
/// Floats in one observation: 2 x 100 x 100.
pub const OBS_LEN: usize = OBS_CHANNELS * OBS_SIDE * OBS_SIDE;
/// Length of a state vector: cuboid x, y, theta, fingertip x, y.
pub const STATE_LEN: usize = 5;
/// Number of push actions (Q-values per record).
pub const NUM_ACTIONS: usize = 8;

/// Tensor names in the order they are laid out in the file (I64 first, then F32, each by name).
const LAYOUT: [(&str, Dtype); 7] = [
    ("sequence_ids", Dtype::I64),
    ("state_index", Dtype::I64),
    ("step_ids", Dtype::I64),
    ("actions", Dtype::F32),
    ("observations", Dtype::F32),
    ("q_values", Dtype::F32),
    ("states", Dtype::F32),
];

/// One image/action pair with the expert's view of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShardRecord<'a> {
    /// The observation, `[channel][row][col]`, 2 x 100 x 100, m.
    pub observation: &'a [f32],
    /// The expert's push: the fingertip's world-frame displacement, m.
    pub action: [f32; 2],
    /// Cuboid x, y, theta (rad), fingertip x, y (m), before the push (see [`state_vector`]).
    pub state: [f32; STATE_LEN],
    /// The expert's discrete state.
    pub state_index: i64,
    /// The expert's Q-values of the 8 actions in that state.
    pub q_values: [f32; NUM_ACTIONS],
    /// Sequence (rollout) index, global within the size.
    pub sequence_id: i64,
    /// Step within the sequence.
    pub step_id: i64,
}

/// The `states` row of a scene: cuboid x, y, theta (rad), fingertip x, y (m).
pub fn state_vector(scene: &SceneState) -> [f32; STATE_LEN] {
    [
        scene.cuboid.x as f32,
        scene.cuboid.y as f32,
        scene.cuboid.theta as f32,
        scene.fingertip.x as f32,
        scene.fingertip.y as f32,
    ]
}

/// What a shard's metadata says.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardMeta {
    /// The cuboid size.
    pub size: CuboidSize,
    /// The size as written (`6x14`).
    pub size_label: String,
    /// First sequence of the rollouts job.
    pub sequence_begin: u64,
    /// One past its last sequence.
    pub sequence_end: u64,
}

/// Accumulates records and serialises them as one shard.
#[derive(Debug, Clone)]
pub struct ShardWriter {
    meta: ShardMeta,
    cols: Columns,
}

/// The seven tensors of a shard, decoded, in record order.
#[derive(Debug, Clone, Default, PartialEq)]
struct Columns {
    observations: Vec<f32>,
    actions: Vec<f32>,
    states: Vec<f32>,
    state_index: Vec<i64>,
    q_values: Vec<f32>,
    sequence_ids: Vec<i64>,
    step_ids: Vec<i64>,
}

impl Columns {
    fn len(&self) -> usize {
        self.sequence_ids.len()
    }

    fn record(&self, i: usize) -> ShardRecord<'_> {
        fn arr(v: &[f32], i: usize, k: usize) -> &[f32] {
            &v[i * k..(i + 1) * k]
        }
        ShardRecord {
            observation: &self.observations[i * OBS_LEN..(i + 1) * OBS_LEN],
            action: arr(&self.actions, i, 2).try_into().unwrap(),
            state: arr(&self.states, i, STATE_LEN).try_into().unwrap(),
            state_index: self.state_index[i],
            q_values: arr(&self.q_values, i, NUM_ACTIONS).try_into().unwrap(),
            sequence_id: self.sequence_ids[i],
            step_id: self.step_ids[i],
        }
    }

    fn push(&mut self, r: &ShardRecord<'_>) {
        self.observations.extend_from_slice(r.observation);
        self.actions.extend_from_slice(&r.action);
        self.states.extend_from_slice(&r.state);
        self.state_index.push(r.state_index);
        self.q_values.extend_from_slice(&r.q_values);
        self.sequence_ids.push(r.sequence_id);
        self.step_ids.push(r.step_id);
    }

    /// Appends the little-endian bytes of tensor `name` to `out`.
    fn append_tensor(&self, name: &str, out: &mut Vec<u8>) {
        fn f(v: &[f32], out: &mut Vec<u8>) {
            out.reserve(v.len() * 4);
            for x in v {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        fn i(v: &[i64], out: &mut Vec<u8>) {
            out.reserve(v.len() * 8);
            for x in v {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        match name {
            "sequence_ids" => i(&self.sequence_ids, out),
            "state_index" => i(&self.state_index, out),
            "step_ids" => i(&self.step_ids, out),
            "actions" => f(&self.actions, out),
            "observations" => f(&self.observations, out),
            "q_values" => f(&self.q_values, out),
            _ => f(&self.states, out),
        }
    }
}

fn all_finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// What makes `r` unfit to follow the record `(sequence, step)` = `previous` in a shard of
/// sequences `begin..end`, if anything: an observation that is not 2 x 100 x 100, a value that
/// is not finite, a sequence outside the range, a negative step or state index, or (sequence,
/// step) not after the previous record's. The writer refuses such a record and the reader such
/// a shard: one rule, so that what reads is exactly what could have been written.
fn record_problem(
    r: &ShardRecord<'_>,
    (b, e): (u64, u64),
    previous: Option<(i64, i64)>,
) -> Option<String> {
    if r.observation.len() != OBS_LEN {
        return Some(format!(
            "observation has {} floats, a shard holds 2 x {OBS_SIDE} x {OBS_SIDE} = {OBS_LEN}",
            r.observation.len()
        ));
    }
    if !all_finite(r.observation) {
        return Some("observation holds a non-finite value".into());
    }
    if !(all_finite(&r.action) && all_finite(&r.state) && all_finite(&r.q_values)) {
        return Some("action, state or q_values hold a non-finite value".into());
    }
    if r.sequence_id < 0 || !(b..e).contains(&(r.sequence_id as u64)) {
        return Some(format!(
            "sequence {} is outside the shard's range {b}..{e}",
            r.sequence_id
        ));
    }
    if r.step_id < 0 || r.state_index < 0 {
        return Some(format!(
            "step {} and state index {} must not be negative",
            r.step_id, r.state_index
        ));
    }
    if let Some((ps, pt)) = previous
        && (r.sequence_id, r.step_id) <= (ps, pt)
    {
        return Some(format!(
            "(sequence {}, step {}) does not follow (sequence {ps}, step {pt}): records go in (sequence, step) order",
            r.sequence_id, r.step_id
        ));
    }
    None
}

impl ShardWriter {
    /// An empty shard for the rollouts job of `size` over sequences `sequence_begin..sequence_end`.
    pub fn new(size: CuboidSize, sequence_begin: u64, sequence_end: u64) -> Self {
        Self {
            meta: ShardMeta {
                size,
                size_label: size_label(size),
                sequence_begin,
                sequence_end,
            },
            cols: Columns::default(),
        }
    }

    /// The shard's metadata.
    pub fn meta(&self) -> &ShardMeta {
        &self.meta
    }

    /// Records so far.
    pub fn len(&self) -> usize {
        self.cols.len()
    }

    /// Whether no record was pushed yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends a record. Refused (and nothing appended) when the observation is not 2 x 100 x
    /// 100, a value is not finite, the sequence is outside the job's range, a state index or
    /// step is negative, or (sequence, step) does not follow the previous record's.
    pub fn push(&mut self, r: &ShardRecord<'_>) -> Result<()> {
        let previous = self
            .cols
            .sequence_ids
            .last()
            .copied()
            .zip(self.cols.step_ids.last().copied());
        let range = (self.meta.sequence_begin, self.meta.sequence_end);
        if let Some(reason) = record_problem(r, range, previous) {
            return Err(Error::InvalidRecord {
                index: self.len(),
                reason,
            });
        }
        self.cols.push(r);
        Ok(())
    }

    /// Appends a record whose observation is a sim [`Observation`] (checked to be 100 x 100);
    /// `record.observation` is ignored.
    pub fn push_observation(&mut self, obs: &Observation, record: &ShardRecord<'_>) -> Result<()> {
        if obs.width != OBS_SIDE || obs.height != OBS_SIDE {
            return Err(Error::InvalidRecord {
                index: self.len(),
                reason: format!(
                    "observation is {}x{} pixels, a shard holds {OBS_SIDE}x{OBS_SIDE}",
                    obs.width, obs.height
                ),
            });
        }
        self.push(&ShardRecord {
            observation: &obs.data,
            ..*record
        })
    }

    /// Appends every step of one expert rollout as the records of sequence `sequence`: the
    /// observation before the push, the push, the scene's state vector, the expert's state and
    /// Q-values, and the step's index within the sequence. The one mapping from a rollout to
    /// records, shared by the workers' `rollouts` jobs and the trainer's `gen-data`.
    pub fn push_rollout(&mut self, sequence: u64, rollout: &Rollout) -> Result<()> {
        for (step, s) in rollout.steps.iter().enumerate() {
            self.push_observation(
                &s.observation,
                &ShardRecord {
                    observation: &[],
                    action: [s.action.x as f32, s.action.y as f32],
                    state: state_vector(&s.scene),
                    state_index: s.state_index as i64,
                    q_values: s.q_values,
                    sequence_id: sequence as i64,
                    step_id: step as i64,
                },
            )?;
        }
        Ok(())
    }

    /// The safetensors bytes of the shard: a pure function of the size, range and records.
    pub fn to_bytes(&self) -> Bytes {
        let n = self.len();
        let mut header = String::from("{\"__metadata__\":{");
        let meta = [
            ("format", SHARD_FORMAT.to_string()),
            ("sequence_begin", self.meta.sequence_begin.to_string()),
            ("sequence_end", self.meta.sequence_end.to_string()),
            ("size_cm", self.meta.size_label.clone()),
            ("version", SHARD_VERSION.to_string()),
        ];
        let quoted = |s: &str| serde_json::Value::from(s).to_string();
        let items: Vec<String> = meta
            .iter()
            .map(|(k, v)| format!("{}:{}", quoted(k), quoted(v)))
            .collect();
        header.push_str(&items.join(","));
        header.push('}');
        let mut offset = 0usize;
        for (name, dtype) in LAYOUT {
            let shape = shape_of(name, n);
            let len = shape.iter().product::<usize>() * dtype.bitsize() / 8;
            let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            header.push_str(&format!(
                ",{}:{{\"dtype\":\"{dtype}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
                quoted(name),
                dims.join(","),
                offset,
                offset + len
            ));
            offset += len;
        }
        header.push('}');
        while header.len() % 8 != 0 {
            header.push(' ');
        }
        let mut out = Vec::with_capacity(8 + header.len() + offset);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        for (name, _) in LAYOUT {
            self.cols.append_tensor(name, &mut out);
        }
        debug_assert_eq!(out.len(), 8 + header.len() + offset);
        Bytes::from(out)
    }

    /// The shard's key in campaign `campaign_id` (`shards/{size}/{begin:06}-{end:06}.safetensors`).
    pub fn key(&self, campaign_id: &str) -> String {
        shard_key(
            campaign_id,
            self.meta.size,
            self.meta.sequence_begin,
            self.meta.sequence_end,
        )
    }

    /// Serialises the shard and writes it to its key in `store`; the reference's `records` is N.
    pub async fn write(&self, store: &ArtifactStore, campaign_id: &str) -> Result<ArtifactRef> {
        store
            .put(
                &self.key(campaign_id),
                self.to_bytes(),
                ArtifactKind::Shard,
                self.len() as u64,
            )
            .await
    }
}

fn shape_of(name: &str, n: usize) -> Vec<usize> {
    match name {
        "observations" => vec![n, OBS_CHANNELS, OBS_SIDE, OBS_SIDE],
        "actions" => vec![n, 2],
        "states" => vec![n, STATE_LEN],
        "q_values" => vec![n, NUM_ACTIONS],
        _ => vec![n],
    }
}

/// A parsed, checked shard: whole tensors as slices, or record by record.
#[derive(Debug, Clone)]
pub struct ShardReader {
    key: String,
    meta: ShardMeta,
    cols: Columns,
}

impl ShardReader {
    /// Reads the shard of `reference` from `store`, verifying its size and sha256 first.
    pub async fn load(store: &ArtifactStore, reference: &ArtifactRef) -> Result<Self> {
        let bytes = store.get_verified(reference).await?;
        let shard = Self::parse(&reference.key, &bytes)?;
        if shard.len() as u64 != reference.records {
            return Err(Error::InvalidShard {
                key: reference.key.clone(),
                reason: format!(
                    "holds {} records, its reference says {}",
                    shard.len(),
                    reference.records
                ),
            });
        }
        Ok(shard)
    }

    /// Parses shard bytes (already verified against their reference) stored at `key`. Checks
    /// the format, version, metadata, every tensor's dtype and shape, every record by the
    /// writer's rule (range, order, finite values, no negative step or state index) and, when
    /// `key` is a shard key, that it names the same size and range as the metadata.
    pub fn parse(key: &str, bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| Error::InvalidShard {
            key: key.to_string(),
            reason,
        };
        let (_, metadata) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let info = metadata
            .metadata()
            .as_ref()
            .ok_or_else(|| bad("no __metadata__; not a pushgen shard".into()))?;
        let field = |name: &str| {
            info.get(name)
                .ok_or_else(|| bad(format!("__metadata__ lacks {name:?}")))
        };
        let format = field("format")?;
        if format != SHARD_FORMAT {
            return Err(bad(format!(
                "format is {format:?}, not {SHARD_FORMAT:?}: not a pushgen shard"
            )));
        }
        let version = field("version")?;
        if version != &SHARD_VERSION.to_string() {
            return Err(bad(format!(
                "shard format version {version}; this build reads version {SHARD_VERSION} (rerun the rollouts with this build)"
            )));
        }
        let label = field("size_cm")?;
        let size = CuboidSize::parse_cm(label).map_err(|e| bad(format!("size_cm: {e}")))?;
        if &size_label(size) != label {
            return Err(bad(format!(
                "size_cm {label:?} is not written as {:?}",
                size_label(size)
            )));
        }
        let num = |name: &str| -> Result<u64> {
            let v = field(name)?;
            v.parse()
                .map_err(|_| bad(format!("{name} {v:?} is not a whole number")))
        };
        let (sequence_begin, sequence_end) = (num("sequence_begin")?, num("sequence_end")?);
        if sequence_begin > sequence_end {
            return Err(bad(format!(
                "sequence_begin {sequence_begin} > sequence_end {sequence_end}"
            )));
        }
        if let Some(parts) = parse_shard_key(key)
            && (parts.size_label != *label
                || parts.sequence_begin != sequence_begin
                || parts.sequence_end != sequence_end)
        {
            return Err(bad(format!(
                "its metadata says size {label} sequences {sequence_begin}..{sequence_end}, its key says size {} sequences {}..{}",
                parts.size_label, parts.sequence_begin, parts.sequence_end
            )));
        }
        let mut names: Vec<&str> = st.names();
        names.sort_unstable();
        let mut expected: Vec<&str> = LAYOUT.iter().map(|(n, _)| *n).collect();
        expected.sort_unstable();
        if names != expected {
            return Err(bad(format!(
                "tensors are {names:?}, a shard has exactly {expected:?}"
            )));
        }
        let n = st
            .tensor("sequence_ids")
            .map_err(|e| bad(e.to_string()))?
            .shape()
            .first()
            .copied()
            .unwrap_or(0);
        let raw = |name: &str, dtype: Dtype| -> Result<&[u8]> {
            let t = st.tensor(name).map_err(|e| bad(e.to_string()))?;
            let want = shape_of(name, n);
            if t.dtype() != dtype || t.shape() != want.as_slice() {
                return Err(bad(format!(
                    "tensor {name} is {:?} {:?}, expected {dtype:?} {want:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data())
        };
        let f32s = |name: &str| -> Result<Vec<f32>> {
            Ok(raw(name, Dtype::F32)?
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let i64s = |name: &str| -> Result<Vec<i64>> {
            Ok(raw(name, Dtype::I64)?
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect())
        };
        let shard = Self {
            key: key.to_string(),
            meta: ShardMeta {
                size,
                size_label: label.clone(),
                sequence_begin,
                sequence_end,
            },
            cols: Columns {
                observations: f32s("observations")?,
                actions: f32s("actions")?,
                states: f32s("states")?,
                state_index: i64s("state_index")?,
                q_values: f32s("q_values")?,
                sequence_ids: i64s("sequence_ids")?,
                step_ids: i64s("step_ids")?,
            },
        };
        shard.check_records().map_err(bad)?;
        Ok(shard)
    }

    /// Applies the writer's rule ([`record_problem`]) to every record.
    fn check_records(&self) -> std::result::Result<(), String> {
        let range = (self.meta.sequence_begin, self.meta.sequence_end);
        let mut previous = None;
        for (i, r) in self.records().enumerate() {
            if let Some(reason) = record_problem(&r, range, previous) {
                return Err(format!("record {i}: {reason}"));
            }
            previous = Some((r.sequence_id, r.step_id));
        }
        Ok(())
    }

    /// The key the shard was read from.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The shard's metadata.
    pub fn meta(&self) -> &ShardMeta {
        &self.meta
    }

    /// Number of records N.
    pub fn len(&self) -> usize {
        self.cols.len()
    }

    /// Whether the shard holds no record.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `observations`, [N, 2, 100, 100] flattened.
    pub fn observations(&self) -> &[f32] {
        &self.cols.observations
    }
    /// `actions`, [N, 2] flattened.
    pub fn actions(&self) -> &[f32] {
        &self.cols.actions
    }
    /// `states`, [N, 5] flattened.
    pub fn states(&self) -> &[f32] {
        &self.cols.states
    }
    /// `state_index`, [N].
    pub fn state_index(&self) -> &[i64] {
        &self.cols.state_index
    }
    /// `q_values`, [N, 8] flattened.
    pub fn q_values(&self) -> &[f32] {
        &self.cols.q_values
    }
    /// `sequence_ids`, [N].
    pub fn sequence_ids(&self) -> &[i64] {
        &self.cols.sequence_ids
    }
    /// `step_ids`, [N].
    pub fn step_ids(&self) -> &[i64] {
        &self.cols.step_ids
    }

    /// Record `i` (panics if `i >= len()`).
    pub fn record(&self, i: usize) -> ShardRecord<'_> {
        self.cols.record(i)
    }

    /// Every record, in (sequence, step) order.
    pub fn records(&self) -> impl ExactSizeIterator<Item = ShardRecord<'_>> + '_ {
        (0..self.len()).map(|i| self.record(i))
    }

    /// Distinct sequences in the shard.
    pub fn sequence_count(&self) -> usize {
        let mut v = self.cols.sequence_ids.clone();
        v.dedup();
        v.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn sample(n: usize) -> ShardWriter {
        let size = CuboidSize::parse_cm("6x14").unwrap();
        let mut w = ShardWriter::new(size, 10, 13);
        let mut obs = vec![0.0f32; OBS_LEN];
        for i in 0..n {
            for (j, o) in obs.iter_mut().enumerate() {
                *o = ((i * 7919 + j) % 1000) as f32 * 1e-4 - 0.05;
            }
            let f = i as f32;
            w.push(&ShardRecord {
                observation: &obs,
                action: [0.03 * f, -0.01],
                state: [0.0, 0.01 * f, 1.5, -0.1, -0.2],
                state_index: 1000 + i as i64,
                q_values: [f, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -20.0],
                sequence_id: 10 + (i / 3) as i64,
                step_id: (i % 3) as i64,
            })
            .unwrap();
        }
        w
    }

    #[test]
    fn matches_the_safetensors_crate_serialisation() {
        let w = sample(5);
        let mine = w.to_bytes();
        let n = w.len();
        let owned: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = LAYOUT
            .iter()
            .map(|(name, dt)| {
                let mut bytes = vec![];
                w.cols.append_tensor(name, &mut bytes);
                (*name, *dt, shape_of(name, n), bytes)
            })
            .collect();
        let tensors: Vec<(&str, safetensors::tensor::TensorView<'_>)> = owned
            .iter()
            .map(|(name, dt, shape, bytes)| {
                (
                    *name,
                    safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes).unwrap(),
                )
            })
            .collect();
        let meta: HashMap<String, String> = [
            ("format", "pushgen-shard"),
            ("version", "1"),
            ("size_cm", "6x14"),
            ("sequence_begin", "10"),
            ("sequence_end", "13"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let theirs = safetensors::serialize(tensors, Some(meta)).unwrap();
        let hlen = |b: &[u8]| u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        let (hm, ht) = (hlen(&mine), hlen(&theirs));
        assert_eq!(hm, ht, "header lengths");
        let json = |b: &[u8], h: usize| -> serde_json::Value {
            serde_json::from_str(std::str::from_utf8(&b[8..8 + h]).unwrap().trim_end()).unwrap()
        };
        assert_eq!(json(&mine, hm), json(&theirs, ht));
        assert_eq!(&mine[8 + hm..], &theirs[8 + ht..], "data sections");
    }

    #[test]
    fn round_trips_and_is_deterministic() {
        let w = sample(7);
        let bytes = w.to_bytes();
        assert_eq!(bytes, sample(7).to_bytes());
        let key = w.key("c1");
        assert_eq!(key, "campaigns/c1/shards/6x14/000010-000013.safetensors");
        let r = ShardReader::parse(&key, &bytes).unwrap();
        assert_eq!(r.len(), 7);
        assert_eq!(r.meta(), w.meta());
        assert_eq!(r.sequence_count(), 3);
        for (i, rec) in r.records().enumerate() {
            assert_eq!(rec.state_index, 1000 + i as i64);
            assert_eq!(rec.action, [0.03 * i as f32, -0.01]);
            assert_eq!(rec.observation.len(), OBS_LEN);
        }
        assert_eq!(r.observations(), w.cols.observations.as_slice());
        assert_eq!(r.q_values()[8 * 6], 6.0);
    }

    #[test]
    fn empty_shards_round_trip() {
        let w = ShardWriter::new(CuboidSize::parse_cm("4x10").unwrap(), 0, 0);
        let r = ShardReader::parse("x.safetensors", &w.to_bytes()).unwrap();
        assert!(r.is_empty());
    }

    #[test]
    fn bad_records_are_refused() {
        let mut w = sample(2);
        let obs = vec![0.0f32; OBS_LEN];
        let ok = ShardRecord {
            observation: &obs,
            action: [0.0; 2],
            state: [0.0; 5],
            state_index: 0,
            q_values: [0.0; 8],
            sequence_id: 11,
            step_id: 0,
        };
        let short = vec![0.0f32; 10];
        for (rec, what) in [
            (
                ShardRecord {
                    observation: &short,
                    ..ok
                },
                "floats",
            ),
            (
                ShardRecord {
                    sequence_id: 13,
                    ..ok
                },
                "outside",
            ),
            (
                ShardRecord {
                    sequence_id: 10,
                    step_id: 1,
                    ..ok
                },
                "does not follow",
            ),
            (
                ShardRecord {
                    action: [f32::NAN, 0.0],
                    ..ok
                },
                "non-finite",
            ),
            (ShardRecord { step_id: -1, ..ok }, "negative"),
        ] {
            let e = w.push(&rec).unwrap_err().to_string();
            assert!(e.contains(what), "{e}");
        }
        assert_eq!(w.len(), 2);
        w.push(&ok).unwrap();
        let small = Observation::empty(50, 50);
        let e = w.push_observation(&small, &ShardRecord { step_id: 1, ..ok });
        assert!(e.unwrap_err().to_string().contains("50x50"));
    }

    #[test]
    fn bad_shards_are_refused_naming_the_key() {
        let w = sample(3);
        let key = w.key("c1");
        let good = w.to_bytes().to_vec();
        let err = |bytes: &[u8], k: &str| ShardReader::parse(k, bytes).unwrap_err().to_string();

        let e = err(&good[..good.len() - 4], &key);
        assert!(e.contains(&key) && e.contains("safetensors"), "{e}");

        let e = err(&good, "campaigns/c1/shards/6x14/000000-000050.safetensors");
        assert!(e.contains("key says"), "{e}");

        let patch = |from: &str, to: &str| {
            let s = good.clone();
            let h = u64::from_le_bytes(s[..8].try_into().unwrap()) as usize;
            let head = std::str::from_utf8(&s[8..8 + h])
                .unwrap()
                .replacen(from, to, 1);
            assert_eq!(head.len(), h, "patches keep the header length");
            let mut out = s[..8].to_vec();
            out.extend_from_slice(head.as_bytes());
            out.extend_from_slice(&s[8 + h..]);
            out
        };
        let e = err(&patch("\"version\":\"1\"", "\"version\":\"2\""), &key);
        assert!(e.contains("version 2") && e.contains(&key), "{e}");
        let e = err(&patch("pushgen-shard", "pushgen-other"), &key);
        assert!(e.contains("not a pushgen shard"), "{e}");
        let e = err(
            &patch(
                "\"actions\":{\"dtype\":\"F32\"",
                "\"actions\":{\"dtype\":\"I32\"",
            ),
            &key,
        );
        assert!(e.contains("tensor actions"), "{e}");
        let e = err(&patch("\"states\"", "\"stateZ\""), &key);
        assert!(e.contains("exactly"), "{e}");
    }

    /// Regression found by fuzzing (`pushgen-fuzz run shard`): the reader took records the
    /// writer refuses (a non-finite value, a negative state index), which the trainer would
    /// have trained on.
    #[test]
    fn records_the_writer_refuses_are_refused_when_read() {
        let w = sample(1);
        let key = w.key("c1");
        let good = w.to_bytes().to_vec();
        ShardReader::parse(&key, &good).unwrap();
        let data = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        // Data layout (LAYOUT): sequence_ids, state_index, step_ids (8 bytes each), actions
        // (2 x 4), then observations.
        let patched = |offset: usize, bytes: &[u8]| {
            let mut b = good.clone();
            b[data + offset..data + offset + bytes.len()].copy_from_slice(bytes);
            ShardReader::parse(&key, &b).unwrap_err().to_string()
        };
        let e = patched(40, &f32::NAN.to_le_bytes());
        assert!(
            e.contains("record 0: observation holds a non-finite value"),
            "{e}"
        );
        let e = patched(24, &f32::INFINITY.to_le_bytes());
        assert!(e.contains("record 0: action, state or q_values"), "{e}");
        let e = patched(8, &(-1i64).to_le_bytes());
        assert!(e.contains("state index -1 must not be negative"), "{e}");
        let e = patched(0, &13i64.to_le_bytes());
        assert!(
            e.contains("sequence 13 is outside the shard's range 10..13"),
            "{e}"
        );
    }
}

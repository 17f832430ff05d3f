//! Image/action shards: one safetensors file per rollouts job, exactly the table of
//! `docs/SERVICE-CONTRACT.md` ("Shard format"), that the trainer reads through [`ShardReader`]
//! and Python reads with `artifacts/python/pushgen_shard.py` (`safetensors.numpy` + numpy).
//!
//! Version 2 (what this build writes) keeps each observation sparse: an image of 2 x 100 x 100
//! floats sees the cuboid in only a few hundred pixels, so a record stores those pixels (index
//! `row * 100 + col` and both channels), about 10 bytes a pixel instead of 80 kB an image.
//!
//! | tensor | dtype | shape |
//! | --- | --- | --- |
//! | `pixel_offsets` | I64 | [N + 1] (record i's pixels are `pixel_offsets[i]..pixel_offsets[i + 1]`) |
//! | `pixel_index` | U16 | [P] (ascending within a record, < 10,000) |
//! | `pixel_values` | F32 | [P, 2] (x, y) |
//! | `actions` | F32 | [N, 2] |
//! | `states` | F32 | [N, 5] |
//! | `state_index` | I64 | [N] |
//! | `q_values` | F32 | [N, 8] |
//! | `sequence_ids` | I64 | [N] |
//! | `step_ids` | I64 | [N] |
//!
//! A pixel is stored exactly when either channel's bits are not zero, so the dense image and
//! its sparse form determine each other bit for bit. Version 1 (dense `observations` F32
//! [N, 2, 100, 100] in place of the three pixel tensors) is still read, into the same sparse
//! form; any other version is refused with an error naming it.
//!
//! `__metadata__`: `format` = `pushgen-shard`, `version` = `2`, `size_cm` (e.g. `6x14`),
//! `sequence_begin`, `sequence_end`. Records are in strictly increasing (sequence, step) order.
//!
//! # Deterministic bytes
//!
//! The same records give the same bytes on every machine. The `safetensors` crate keeps the
//! metadata in a `HashMap`, so its header's key order changes from run to run; [`ShardWriter`]
//! therefore writes the header itself, canonically (metadata keys sorted, tensors in the order
//! the crate lays them out: by dtype, then name, so every tensor is aligned), and the data
//! section exactly as `safetensors::serialize` does. A unit test checks that the crate's own
//! serialisation of the same tensors has the same header content and identical data bytes,
//! and the reader parses with the crate.

use crate::error::{Error, Result};
use crate::keys::{dagger_shard_key, parse_shard_key, size_label};
use crate::store::{ArtifactKind, ArtifactRef, ArtifactStore};
use bytes::Bytes;
use pushgen_sim::camera::{OBSERVATION_SIDE, Observation};
use pushgen_sim::geometry::CuboidSize;
use pushgen_sim::rollout::Rollout;
use pushgen_sim::world::SceneState;
use safetensors::{Dtype, SafeTensors};

/// The `format` metadata value of every shard.
pub const SHARD_FORMAT: &str = "pushgen-shard";
/// The shard format version this build writes: sparse observations.
pub const SHARD_VERSION: u32 = 2;
/// The dense version, still read.
pub const DENSE_SHARD_VERSION: u32 = 1;
/// Observation channels (x, y).
pub const OBS_CHANNELS: usize = 2;
/// Observation side, pixels.
pub const OBS_SIDE: usize = OBSERVATION_SIDE;
/// Pixels in one observation channel: 100 x 100.
pub const OBS_PIXELS: usize = OBS_SIDE * OBS_SIDE;
/// Floats in one dense observation: 2 x 100 x 100.
pub const OBS_LEN: usize = OBS_CHANNELS * OBS_PIXELS;
/// Length of a state vector: cuboid x, y, theta, fingertip x, y.
pub const STATE_LEN: usize = 5;
/// Number of push actions (Q-values per record).
pub const NUM_ACTIONS: usize = 8;

/// Tensor names of a version 2 shard in the order they are laid out in the file (as the
/// safetensors crate orders them: I64, then F32, then U16, each by name).
const LAYOUT: [(&str, Dtype); 9] = [
    ("pixel_offsets", Dtype::I64),
    ("sequence_ids", Dtype::I64),
    ("state_index", Dtype::I64),
    ("step_ids", Dtype::I64),
    ("actions", Dtype::F32),
    ("pixel_values", Dtype::F32),
    ("q_values", Dtype::F32),
    ("states", Dtype::F32),
    ("pixel_index", Dtype::U16),
];

/// Tensor names of a version 1 (dense) shard.
const DENSE_LAYOUT: [(&str, Dtype); 7] = [
    ("sequence_ids", Dtype::I64),
    ("state_index", Dtype::I64),
    ("step_ids", Dtype::I64),
    ("actions", Dtype::F32),
    ("observations", Dtype::F32),
    ("q_values", Dtype::F32),
    ("states", Dtype::F32),
];

/// An observation's set pixels, borrowed: what a shard stores of an image.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pixels<'a> {
    /// Pixel indices `row * 100 + col`, ascending.
    pub index: &'a [u16],
    /// (x, y) of each pixel, interleaved: `xy[2 * k]`, `xy[2 * k + 1]` for `index[k]`.
    pub xy: &'a [f32],
}

impl Pixels<'_> {
    /// Number of set pixels.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether no pixel is set (the cuboid is out of view).
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Writes the pixels into a zeroed dense buffer of [`OBS_LEN`] floats (`[channel][row][col]`).
    pub fn scatter_into(&self, out: &mut [f32]) {
        for (&i, xy) in self.index.iter().zip(self.xy.chunks_exact(2)) {
            out[i as usize] = xy[0];
            out[OBS_PIXELS + i as usize] = xy[1];
        }
    }

    /// The dense image, [`OBS_LEN`] floats.
    pub fn to_dense(&self) -> Vec<f32> {
        let mut out = vec![0.0; OBS_LEN];
        self.scatter_into(&mut out);
        out
    }

    /// An owned copy.
    pub fn to_image(&self) -> SparseImage {
        SparseImage {
            index: self.index.to_vec(),
            xy: self.xy.to_vec(),
        }
    }
}

/// An observation with only its set pixels, owned (the trainer keeps its records so).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SparseImage {
    /// Pixel indices `row * 100 + col`, ascending.
    pub index: Vec<u16>,
    /// (x, y) of each pixel, interleaved.
    pub xy: Vec<f32>,
}

impl SparseImage {
    /// The set pixels of a dense image of [`OBS_LEN`] floats (`[channel][row][col]`): those
    /// where either channel's bits are not zero, so that [`Pixels::to_dense`] gives back the
    /// same bits. Panics if `dense` is not [`OBS_LEN`] long.
    pub fn from_dense(dense: &[f32]) -> Self {
        assert_eq!(dense.len(), OBS_LEN, "a dense observation is 2 x 100 x 100");
        let mut image = Self::default();
        for i in 0..OBS_PIXELS {
            let (x, y) = (dense[i], dense[OBS_PIXELS + i]);
            if x.to_bits() != 0 || y.to_bits() != 0 {
                image.index.push(i as u16);
                image.xy.extend_from_slice(&[x, y]);
            }
        }
        image
    }

    /// The borrowed view.
    pub fn pixels(&self) -> Pixels<'_> {
        Pixels {
            index: &self.index,
            xy: &self.xy,
        }
    }

    /// Writes the image into a zeroed dense buffer of [`OBS_LEN`] floats.
    pub fn scatter_into(&self, out: &mut [f32]) {
        self.pixels().scatter_into(out)
    }

    /// Approximate heap bytes.
    pub fn heap_bytes(&self) -> usize {
        self.index.capacity() * 2 + self.xy.capacity() * 4
    }
}

/// One image/action pair with the expert's view of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShardRecord<'a> {
    /// The observation's set pixels (see [`SparseImage::from_dense`]).
    pub image: Pixels<'a>,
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
    /// The DAgger round its sequences belong to (0: expert rollouts); only its key says it.
    dagger_round: u32,
}

/// A shard's tensors, decoded, in record order (the version 2 layout).
#[derive(Debug, Clone, PartialEq)]
struct Columns {
    pixel_offsets: Vec<i64>,
    pixel_index: Vec<u16>,
    pixel_values: Vec<f32>,
    actions: Vec<f32>,
    states: Vec<f32>,
    state_index: Vec<i64>,
    q_values: Vec<f32>,
    sequence_ids: Vec<i64>,
    step_ids: Vec<i64>,
}

impl Default for Columns {
    fn default() -> Self {
        Self {
            pixel_offsets: vec![0],
            pixel_index: vec![],
            pixel_values: vec![],
            actions: vec![],
            states: vec![],
            state_index: vec![],
            q_values: vec![],
            sequence_ids: vec![],
            step_ids: vec![],
        }
    }
}

impl Columns {
    fn len(&self) -> usize {
        self.sequence_ids.len()
    }

    /// Record `i`; the offsets are known to be in bounds and ascending (the reader checks
    /// them before it builds `Columns`).
    fn record(&self, i: usize) -> ShardRecord<'_> {
        fn arr(v: &[f32], i: usize, k: usize) -> &[f32] {
            &v[i * k..(i + 1) * k]
        }
        let (a, b) = (
            self.pixel_offsets[i] as usize,
            self.pixel_offsets[i + 1] as usize,
        );
        ShardRecord {
            image: Pixels {
                index: &self.pixel_index[a..b],
                xy: &self.pixel_values[2 * a..2 * b],
            },
            action: arr(&self.actions, i, 2).try_into().unwrap(),
            state: arr(&self.states, i, STATE_LEN).try_into().unwrap(),
            state_index: self.state_index[i],
            q_values: arr(&self.q_values, i, NUM_ACTIONS).try_into().unwrap(),
            sequence_id: self.sequence_ids[i],
            step_id: self.step_ids[i],
        }
    }

    fn push(&mut self, r: &ShardRecord<'_>) {
        self.pixel_index.extend_from_slice(r.image.index);
        self.pixel_values.extend_from_slice(r.image.xy);
        self.pixel_offsets.push(self.pixel_index.len() as i64);
        self.actions.extend_from_slice(&r.action);
        self.states.extend_from_slice(&r.state);
        self.state_index.push(r.state_index);
        self.q_values.extend_from_slice(&r.q_values);
        self.sequence_ids.push(r.sequence_id);
        self.step_ids.push(r.step_id);
    }

    /// Appends the little-endian bytes of tensor `name` to `out`.
    fn append_tensor(&self, name: &str, out: &mut Vec<u8>) {
        fn le<const W: usize, T: Copy>(v: &[T], to: fn(T) -> [u8; W], out: &mut Vec<u8>) {
            out.reserve(v.len() * W);
            for &x in v {
                out.extend_from_slice(&to(x));
            }
        }
        match name {
            "pixel_offsets" => le(&self.pixel_offsets, i64::to_le_bytes, out),
            "sequence_ids" => le(&self.sequence_ids, i64::to_le_bytes, out),
            "state_index" => le(&self.state_index, i64::to_le_bytes, out),
            "step_ids" => le(&self.step_ids, i64::to_le_bytes, out),
            "actions" => le(&self.actions, f32::to_le_bytes, out),
            "pixel_values" => le(&self.pixel_values, f32::to_le_bytes, out),
            "q_values" => le(&self.q_values, f32::to_le_bytes, out),
            "states" => le(&self.states, f32::to_le_bytes, out),
            _ => le(&self.pixel_index, u16::to_le_bytes, out),
        }
    }

    /// The shape of tensor `name` (version 2).
    fn shape_of(&self, name: &str) -> Vec<usize> {
        let (n, p) = (self.len(), self.pixel_index.len());
        match name {
            "pixel_offsets" => vec![n + 1],
            "pixel_index" => vec![p],
            "pixel_values" => vec![p, 2],
            "actions" => vec![n, 2],
            "states" => vec![n, STATE_LEN],
            "q_values" => vec![n, NUM_ACTIONS],
            _ => vec![n],
        }
    }
}

fn all_finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// What makes `r` unfit to follow the record `(sequence, step)` = `previous` in a shard of
/// sequences `begin..end`, if anything: pixels that are not ascending indices inside 100 x 100
/// each with two values, a stored pixel that is zero in both channels, a value that is not
/// finite, a sequence outside the range, a negative step or state index, or (sequence, step)
/// not after the previous record's. The writer refuses such a record and the reader such a
/// shard: one rule, so that what reads is exactly what could have been written.
fn record_problem(
    r: &ShardRecord<'_>,
    (b, e): (u64, u64),
    previous: Option<(i64, i64)>,
) -> Option<String> {
    let Pixels { index, xy } = r.image;
    if xy.len() != 2 * index.len() {
        return Some(format!(
            "{} pixels with {} values, a pixel has two (x, y)",
            index.len(),
            xy.len()
        ));
    }
    if let Some(k) = (0..index.len())
        .find(|&k| index[k] as usize >= OBS_PIXELS || (k > 0 && index[k] <= index[k - 1]))
    {
        return Some(format!(
            "pixel index {} (pixel {k}) is not ascending inside {OBS_SIDE} x {OBS_SIDE}",
            index[k]
        ));
    }
    if !all_finite(xy) {
        return Some("observation holds a non-finite value".into());
    }
    if let Some(k) = xy
        .chunks_exact(2)
        .position(|p| p[0].to_bits() == 0 && p[1].to_bits() == 0)
    {
        return Some(format!(
            "pixel {} is stored as (0, 0): a shard stores only the set pixels",
            index[k]
        ));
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
            dagger_round: 0,
        }
    }

    /// The same writer for the learned-policy sequences of DAgger round `round` (from 1): the
    /// shard's bytes are a shard's like any other, its key is
    /// [`crate::keys::dagger_shard_key`]'s.
    pub fn in_dagger_round(mut self, round: u32) -> Self {
        self.dagger_round = round;
        self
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

    /// Appends a record. Refused (and nothing appended) when its pixels are not ascending
    /// indices inside 100 x 100 with two values each, a stored pixel is (0, 0), a value is not
    /// finite, the sequence is outside the job's range, a state index or step is negative, or
    /// (sequence, step) does not follow the previous record's.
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
    /// `record.image` is ignored.
    pub fn push_observation(&mut self, obs: &Observation, record: &ShardRecord<'_>) -> Result<()> {
        if obs.width != OBS_SIDE || obs.height != OBS_SIDE || obs.data.len() != OBS_LEN {
            return Err(Error::InvalidRecord {
                index: self.len(),
                reason: format!(
                    "observation is {}x{} pixels, a shard holds {OBS_SIDE}x{OBS_SIDE}",
                    obs.width, obs.height
                ),
            });
        }
        let image = SparseImage::from_dense(&obs.data);
        self.push(&ShardRecord {
            image: image.pixels(),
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
                    image: Pixels::default(),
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
            let shape = self.cols.shape_of(name);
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

    /// The shard's key in campaign `campaign_id` (`shards/{size}/{begin:06}-{end:06}.safetensors`,
    /// or `shards/dagger-{round}/...` in a DAgger round).
    pub fn key(&self, campaign_id: &str) -> String {
        dagger_shard_key(
            campaign_id,
            self.dagger_round,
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

/// A parsed, checked shard: whole tensors as slices, or record by record.
#[derive(Debug, Clone)]
pub struct ShardReader {
    key: String,
    meta: ShardMeta,
    /// The version the bytes were written in (1 dense, 2 sparse); decoded the same either way.
    version: u32,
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

    /// Parses shard bytes (already verified against their reference) stored at `key`, of
    /// version 2 or 1. Checks the format, version, metadata, every tensor's dtype and shape,
    /// the pixel offsets, every record by the writer's rule (pixels, range, order, finite
    /// values, no negative step or state index) and, when `key` is a shard key, that it names
    /// the same size and range as the metadata.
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
        let version = match field("version")?.as_str() {
            "2" => SHARD_VERSION,
            "1" => DENSE_SHARD_VERSION,
            other => {
                return Err(bad(format!(
                    "shard format version {other}; this build reads version {SHARD_VERSION} (sparse) and {DENSE_SHARD_VERSION} (dense) (rerun the rollouts with this build)"
                )));
            }
        };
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
        let layout: &[(&str, Dtype)] = if version == SHARD_VERSION {
            &LAYOUT
        } else {
            &DENSE_LAYOUT
        };
        let mut names: Vec<&str> = st.names();
        names.sort_unstable();
        let mut expected: Vec<&str> = layout.iter().map(|(n, _)| *n).collect();
        expected.sort_unstable();
        if names != expected {
            return Err(bad(format!(
                "tensors are {names:?}, a version {version} shard has exactly {expected:?}"
            )));
        }
        let first_dim = |name: &str| -> Result<usize> {
            Ok(st
                .tensor(name)
                .map_err(|e| bad(e.to_string()))?
                .shape()
                .first()
                .copied()
                .unwrap_or(0))
        };
        let n = first_dim("sequence_ids")?;
        let p = if version == SHARD_VERSION {
            first_dim("pixel_index")?
        } else {
            0
        };
        let raw = |name: &str, dtype: Dtype| -> Result<&[u8]> {
            let t = st.tensor(name).map_err(|e| bad(e.to_string()))?;
            let want = match name {
                "observations" => vec![n, OBS_CHANNELS, OBS_SIDE, OBS_SIDE],
                "pixel_offsets" => vec![n + 1],
                "pixel_index" => vec![p],
                "pixel_values" => vec![p, 2],
                "actions" => vec![n, 2],
                "states" => vec![n, STATE_LEN],
                "q_values" => vec![n, NUM_ACTIONS],
                _ => vec![n],
            };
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
        let mut cols = Columns {
            actions: f32s("actions")?,
            states: f32s("states")?,
            state_index: i64s("state_index")?,
            q_values: f32s("q_values")?,
            sequence_ids: i64s("sequence_ids")?,
            step_ids: i64s("step_ids")?,
            ..Columns::default()
        };
        if version == SHARD_VERSION {
            let offsets = i64s("pixel_offsets")?;
            if offsets.first() != Some(&0)
                || offsets.last() != Some(&(p as i64))
                || offsets.windows(2).any(|w| w[1] < w[0])
            {
                return Err(bad(format!(
                    "pixel_offsets do not ascend from 0 to the {p} pixels"
                )));
            }
            cols.pixel_offsets = offsets;
            cols.pixel_index = raw("pixel_index", Dtype::U16)?
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            cols.pixel_values = f32s("pixel_values")?;
        } else {
            let dense = raw("observations", Dtype::F32)?;
            let mut image = vec![0f32; OBS_LEN];
            for record in dense.chunks_exact(OBS_LEN * 4) {
                for (v, c) in image.iter_mut().zip(record.chunks_exact(4)) {
                    *v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                }
                let sparse = SparseImage::from_dense(&image);
                cols.pixel_index.extend_from_slice(&sparse.index);
                cols.pixel_values.extend_from_slice(&sparse.xy);
                cols.pixel_offsets.push(cols.pixel_index.len() as i64);
            }
        }
        let shard = Self {
            key: key.to_string(),
            meta: ShardMeta {
                size,
                size_label: label.clone(),
                sequence_begin,
                sequence_end,
            },
            version,
            cols,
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

    /// The format version the shard was written in: [`SHARD_VERSION`] or
    /// [`DENSE_SHARD_VERSION`].
    pub fn version(&self) -> u32 {
        self.version
    }

    /// Number of records N.
    pub fn len(&self) -> usize {
        self.cols.len()
    }

    /// Whether the shard holds no record.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every observation dense, [N, 2, 100, 100] flattened (what version 1 stored).
    pub fn dense_observations(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.len() * OBS_LEN];
        for (r, dense) in self.records().zip(out.chunks_exact_mut(OBS_LEN)) {
            r.image.scatter_into(dense);
        }
        out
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
    /// Set pixels over all records (the length of `pixel_index`).
    pub fn pixel_count(&self) -> usize {
        self.cols.pixel_index.len()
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

    /// A writer of `n` records whose images set most pixels, and those images dense.
    fn sample_with_images(n: usize) -> (ShardWriter, Vec<f32>) {
        let size = CuboidSize::parse_cm("6x14").unwrap();
        let mut w = ShardWriter::new(size, 10, 13);
        let mut all = Vec::with_capacity(n * OBS_LEN);
        let mut obs = vec![0.0f32; OBS_LEN];
        for i in 0..n {
            for (j, o) in obs.iter_mut().enumerate() {
                *o = ((i * 7919 + j) % 1000) as f32 * 1e-4 - 0.05;
            }
            all.extend_from_slice(&obs);
            let image = SparseImage::from_dense(&obs);
            let f = i as f32;
            w.push(&ShardRecord {
                image: image.pixels(),
                action: [0.03 * f, -0.01],
                state: [0.0, 0.01 * f, 1.5, -0.1, -0.2],
                state_index: 1000 + i as i64,
                q_values: [f, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -20.0],
                sequence_id: 10 + (i / 3) as i64,
                step_id: (i % 3) as i64,
            })
            .unwrap();
        }
        (w, all)
    }

    fn sample(n: usize) -> ShardWriter {
        sample_with_images(n).0
    }

    /// One record with the given pixels.
    fn record(image: Pixels<'_>) -> ShardRecord<'_> {
        ShardRecord {
            image,
            action: [0.0; 2],
            state: [0.0; 5],
            state_index: 0,
            q_values: [0.0; 8],
            sequence_id: 11,
            step_id: 0,
        }
    }

    #[test]
    fn matches_the_safetensors_crate_serialisation() {
        let w = sample(5);
        let mine = w.to_bytes();
        let owned: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = LAYOUT
            .iter()
            .map(|(name, dt)| {
                let mut bytes = vec![];
                w.cols.append_tensor(name, &mut bytes);
                (*name, *dt, w.cols.shape_of(name), bytes)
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
            ("version", "2"),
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
        let (w, dense) = sample_with_images(7);
        let bytes = w.to_bytes();
        assert_eq!(bytes, sample(7).to_bytes());
        let key = w.key("c1");
        assert_eq!(key, "campaigns/c1/shards/6x14/000010-000013.safetensors");
        let r = ShardReader::parse(&key, &bytes).unwrap();
        assert_eq!((r.len(), r.version()), (7, SHARD_VERSION));
        assert_eq!(r.meta(), w.meta());
        assert_eq!(r.sequence_count(), 3);
        for (i, rec) in r.records().enumerate() {
            assert_eq!(rec.state_index, 1000 + i as i64);
            assert_eq!(rec.action, [0.03 * i as f32, -0.01]);
        }
        let back = r.dense_observations();
        assert_eq!(back.len(), dense.len());
        assert!(
            back.iter()
                .zip(&dense)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "the dense images come back bit for bit"
        );
        assert_eq!(r.q_values()[8 * 6], 6.0);
    }

    #[test]
    fn sparse_images_keep_every_bit_of_the_dense_ones() {
        let mut dense = vec![0.0f32; OBS_LEN];
        dense[5] = 0.25; // x only
        dense[OBS_PIXELS + 7] = -0.5; // y only
        dense[OBS_PIXELS - 1] = -0.0; // a negative zero is a set pixel
        dense[OBS_LEN - 1] = 1e-30;
        let image = SparseImage::from_dense(&dense);
        assert_eq!(image.index, vec![5, 7, (OBS_PIXELS - 1) as u16]);
        let back = image.pixels().to_dense();
        assert!(
            back.iter()
                .zip(&dense)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        assert!(
            SparseImage::from_dense(&vec![0.0; OBS_LEN])
                .pixels()
                .is_empty()
        );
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
        let ok = record(Pixels {
            index: &[3, 9],
            xy: &[0.1, 0.2, 0.0, -0.3],
        });
        for (image, what) in [
            (
                Pixels {
                    index: &[3, 9],
                    xy: &[0.1, 0.2],
                },
                "a pixel has two",
            ),
            (
                Pixels {
                    index: &[9, 3],
                    xy: &[0.1, 0.2, 0.3, 0.4],
                },
                "not ascending",
            ),
            (
                Pixels {
                    index: &[10_000],
                    xy: &[0.1, 0.2],
                },
                "not ascending inside 100 x 100",
            ),
            (
                Pixels {
                    index: &[3],
                    xy: &[0.0, 0.0],
                },
                "only the set pixels",
            ),
            (
                Pixels {
                    index: &[3],
                    xy: &[f32::NAN, 0.0],
                },
                "non-finite",
            ),
        ] {
            let e = w
                .push(&ShardRecord { image, ..ok })
                .unwrap_err()
                .to_string();
            assert!(e.contains(what), "{e}");
        }
        for (rec, what) in [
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
        let e = err(&patch("\"version\":\"2\"", "\"version\":\"3\""), &key);
        assert!(e.contains("version 3") && e.contains(&key), "{e}");
        // A version 2 header over dense tensors, or the other way round, is refused.
        let e = err(&patch("\"version\":\"2\"", "\"version\":\"1\""), &key);
        assert!(e.contains("a version 1 shard has exactly"), "{e}");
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
        // Data layout (LAYOUT) of one record: pixel_offsets (2 x 8 bytes), sequence_ids,
        // state_index, step_ids (8 bytes each), actions (2 x 4), then pixel_values.
        let patched = |offset: usize, bytes: &[u8]| {
            let mut b = good.clone();
            b[data + offset..data + offset + bytes.len()].copy_from_slice(bytes);
            ShardReader::parse(&key, &b).unwrap_err().to_string()
        };
        let e = patched(48, &f32::NAN.to_le_bytes());
        assert!(
            e.contains("record 0: observation holds a non-finite value"),
            "{e}"
        );
        let e = patched(40, &f32::INFINITY.to_le_bytes());
        assert!(e.contains("record 0: action, state or q_values"), "{e}");
        let e = patched(24, &(-1i64).to_le_bytes());
        assert!(e.contains("state index -1 must not be negative"), "{e}");
        let e = patched(16, &13i64.to_le_bytes());
        assert!(
            e.contains("sequence 13 is outside the shard's range 10..13"),
            "{e}"
        );
        let e = patched(8, &5i64.to_le_bytes());
        assert!(e.contains("pixel_offsets do not ascend"), "{e}");
        let e = patched(0, &(-1i64).to_le_bytes());
        assert!(e.contains("pixel_offsets do not ascend"), "{e}");
    }

    /// A dense shard written by the build before sparse observations (version 1, the seed
    /// of the fuzz corpus) still reads, as the same records a version 2 shard holds.
    #[test]
    fn dense_version_1_shards_still_read() {
        let v1 = include_bytes!("../tests/fixtures/shard-v1.safetensors");
        let old = ShardReader::parse("v1.safetensors", v1).unwrap();
        assert_eq!(old.version(), DENSE_SHARD_VERSION);
        assert!(!old.is_empty() && old.pixel_count() > 0);
        let mut w = ShardWriter::new(
            old.meta().size,
            old.meta().sequence_begin,
            old.meta().sequence_end,
        );
        for r in old.records() {
            w.push(&r).unwrap();
        }
        let new = ShardReader::parse("v2.safetensors", &w.to_bytes()).unwrap();
        assert_eq!(new.version(), SHARD_VERSION);
        assert_eq!(new.cols, old.cols);
        assert_eq!(new.dense_observations(), old.dense_observations());
    }
}

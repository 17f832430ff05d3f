//! The image/action shard format of `docs/SERVICE-CONTRACT.md` ("Shard format"): one
//! safetensors file per rollouts job with `observations` [N, 2, 100, 100] F32, `actions`
//! [N, 2] F32, `states` [N, 5] F32, `state_index` [N] I64, `q_values` [N, 8] F32,
//! `sequence_ids` [N] I64, `step_ids` [N] I64 and the metadata `format` = `pushgen-shard`,
//! `version` = `1`, `size_cm`, `sequence_begin`, `sequence_end`.
//!
//! The trainer's own reader and writer, used by its data loader and by the local rollout
//! generator ([`crate::rollouts`]). `pushgen-artifacts` owns the format for the service; both
//! follow the contract, and the tests here pin the layout.

use crate::model::IMAGE_LEN;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;

/// Value of the `format` metadata entry.
pub const SHARD_FORMAT: &str = "pushgen-shard";
/// Value of the `version` metadata entry.
pub const SHARD_VERSION: &str = "1";

/// Why a shard could not be read.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ShardError {
    /// Not a safetensors file, or a tensor's bytes do not match its header.
    #[error("not a readable safetensors file: {0}")]
    Safetensors(String),
    /// A metadata entry is missing or wrong.
    #[error("metadata {key}: {reason}")]
    Metadata {
        /// The entry.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A tensor is missing or has the wrong dtype or shape.
    #[error("tensor {name}: {reason}")]
    Tensor {
        /// The tensor.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Every record of one shard, column by column, in (sequence, step) order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ShardRecords {
    /// The cuboid size, `6x14` (cm, short side first).
    pub size_cm: String,
    /// First sequence of the job's range.
    pub sequence_begin: u64,
    /// End (exclusive) of the job's range.
    pub sequence_end: u64,
    /// [N, 2, 100, 100]: x and y of the cuboid's points relative to the fingertip, m.
    pub observations: Vec<f32>,
    /// [N, 2]: the expert's push (fingertip displacement), m.
    pub actions: Vec<f32>,
    /// [N, 5]: cuboid x, y, theta, fingertip x, y before the push.
    pub states: Vec<f32>,
    /// [N]: the expert's discrete state.
    pub state_index: Vec<i64>,
    /// [N, 8]: the expert's Q-values in that state.
    pub q_values: Vec<f32>,
    /// [N]: sequence index, global within the size.
    pub sequence_ids: Vec<i64>,
    /// [N]: step within the sequence.
    pub step_ids: Vec<i64>,
}

impl ShardRecords {
    /// Number of records.
    pub fn len(&self) -> usize {
        self.sequence_ids.len()
    }

    /// Whether there are no records.
    pub fn is_empty(&self) -> bool {
        self.sequence_ids.is_empty()
    }

    /// The record's image, channel-major.
    pub fn observation(&self, i: usize) -> &[f32] {
        &self.observations[i * IMAGE_LEN..(i + 1) * IMAGE_LEN]
    }

    /// The safetensors bytes of the shard.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ShardError> {
        let n = self.len();
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let i64s = |v: &[i64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let columns: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
            (
                "observations",
                Dtype::F32,
                vec![n, 2, 100, 100],
                f32s(&self.observations),
            ),
            ("actions", Dtype::F32, vec![n, 2], f32s(&self.actions)),
            ("states", Dtype::F32, vec![n, 5], f32s(&self.states)),
            ("state_index", Dtype::I64, vec![n], i64s(&self.state_index)),
            ("q_values", Dtype::F32, vec![n, 8], f32s(&self.q_values)),
            (
                "sequence_ids",
                Dtype::I64,
                vec![n],
                i64s(&self.sequence_ids),
            ),
            ("step_ids", Dtype::I64, vec![n], i64s(&self.step_ids)),
        ];
        let views = columns
            .iter()
            .map(|(name, dtype, shape, data)| {
                TensorView::new(*dtype, shape.clone(), data)
                    .map(|v| (*name, v))
                    .map_err(|e| ShardError::Safetensors(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let metadata = HashMap::from([
            ("format".to_string(), SHARD_FORMAT.to_string()),
            ("version".to_string(), SHARD_VERSION.to_string()),
            ("size_cm".to_string(), self.size_cm.clone()),
            (
                "sequence_begin".to_string(),
                self.sequence_begin.to_string(),
            ),
            ("sequence_end".to_string(), self.sequence_end.to_string()),
        ]);
        safetensors::serialize(views, Some(metadata))
            .map_err(|e| ShardError::Safetensors(e.to_string()))
    }

    /// Parses and checks a shard (metadata, dtypes, shapes against each other).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ShardError> {
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| ShardError::Safetensors(e.to_string()))?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| ShardError::Safetensors(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |key: &'static str| {
            meta.get(key).cloned().ok_or(ShardError::Metadata {
                key,
                reason: "missing".into(),
            })
        };
        let format = get("format")?;
        if format != SHARD_FORMAT {
            return Err(ShardError::Metadata {
                key: "format",
                reason: format!("{format:?}, not {SHARD_FORMAT:?}"),
            });
        }
        let version = get("version")?;
        if version != SHARD_VERSION {
            return Err(ShardError::Metadata {
                key: "version",
                reason: format!("{version:?}: this trainer reads version {SHARD_VERSION}"),
            });
        }
        let number = |key: &'static str| -> Result<u64, ShardError> {
            get(key)?.parse().map_err(|_| ShardError::Metadata {
                key,
                reason: "not an integer".into(),
            })
        };
        let n = st
            .tensor("sequence_ids")
            .map_err(|e| ShardError::Tensor {
                name: "sequence_ids",
                reason: e.to_string(),
            })?
            .shape()
            .first()
            .copied()
            .unwrap_or(0);
        let column = |name: &'static str, dtype: Dtype, shape: &[usize]| {
            let view = st.tensor(name).map_err(|e| ShardError::Tensor {
                name,
                reason: e.to_string(),
            })?;
            if view.dtype() != dtype || view.shape() != shape {
                return Err(ShardError::Tensor {
                    name,
                    reason: format!(
                        "{:?} {:?}, expected {dtype:?} {shape:?}",
                        view.dtype(),
                        view.shape()
                    ),
                });
            }
            Ok(view.data())
        };
        let f32s = |d: &[u8]| {
            d.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect::<Vec<f32>>()
        };
        let i64s = |d: &[u8]| {
            d.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect::<Vec<i64>>()
        };
        Ok(Self {
            size_cm: get("size_cm")?,
            sequence_begin: number("sequence_begin")?,
            sequence_end: number("sequence_end")?,
            observations: f32s(column("observations", Dtype::F32, &[n, 2, 100, 100])?),
            actions: f32s(column("actions", Dtype::F32, &[n, 2])?),
            states: f32s(column("states", Dtype::F32, &[n, 5])?),
            state_index: i64s(column("state_index", Dtype::I64, &[n])?),
            q_values: f32s(column("q_values", Dtype::F32, &[n, 8])?),
            sequence_ids: i64s(column("sequence_ids", Dtype::I64, &[n])?),
            step_ids: i64s(column("step_ids", Dtype::I64, &[n])?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_records() -> ShardRecords {
        let mut observations = vec![0f32; 2 * IMAGE_LEN];
        observations[17] = 0.25;
        observations[IMAGE_LEN + 10_000 + 3] = -0.125;
        ShardRecords {
            size_cm: "6x14".into(),
            sequence_begin: 4,
            sequence_end: 6,
            observations,
            actions: vec![0.0, 0.01, -0.02, 0.0],
            states: (0..10).map(|i| i as f32).collect(),
            state_index: vec![11, 12],
            q_values: (0..16).map(|i| -(i as f32)).collect(),
            sequence_ids: vec![4, 5],
            step_ids: vec![0, 0],
        }
    }

    #[test]
    fn round_trip_and_contract_layout() {
        let shard = two_records();
        let bytes = shard.to_bytes().unwrap();
        assert_eq!(ShardRecords::from_bytes(&bytes).unwrap(), shard);
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut names = st.names();
        names.sort();
        assert_eq!(
            names,
            [
                "actions",
                "observations",
                "q_values",
                "sequence_ids",
                "state_index",
                "states",
                "step_ids"
            ]
        );
        assert_eq!(st.tensor("observations").unwrap().shape(), [2, 2, 100, 100]);
    }

    #[test]
    fn wrong_format_or_shape_is_refused() {
        let mut shard = two_records();
        shard.q_values.truncate(8);
        // The writer checks the byte count of each column against its shape.
        assert!(shard.to_bytes().is_err());
        let bytes = two_records().to_bytes().unwrap();
        let mut cut = bytes.clone();
        cut.truncate(bytes.len() - 3);
        assert!(matches!(
            ShardRecords::from_bytes(&cut),
            Err(ShardError::Safetensors(_))
        ));
    }
}

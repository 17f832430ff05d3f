//! The versioned binary format of `transitions.bin` and `expert.bin`:
//!
//! magic "PUSHGENM" | kind u8 (1 = transitions, 2 = solution) | version u32 LE |
//! header length u32 LE | header JSON (parameters and array lengths) | arrays, little-endian |
//! sha256 of everything before it (32 bytes).
//!
//! A file of another version, kind or size is refused with an error saying what to rebuild.
//!
//! The bytes may come from anywhere (an artifact store, a file given on the command line), so
//! reading never trusts them: the parameters in the header are validated (which bounds the
//! state space to 1,000 x 1,000 cells x 360 bins) before any length is computed from them,
//! every array length is checked against the bytes actually present before anything is
//! allocated for it, and arithmetic on lengths is checked.

use super::{ACTIONS, MdpError, Solution, SolveParams, TransitionParams, TransitionTable};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::ops::Range;

const MAGIC: &[u8; 8] = b"PUSHGENM";
/// Version of the expert file format; files of another version are refused. Version 2 added
/// the state range of a chunk and the solve parameters.
pub const FORMAT_VERSION: u32 = 2;
const KIND_TRANSITIONS: u8 = 1;
const KIND_SOLUTION: u8 = 2;

#[derive(Serialize, Deserialize)]
struct Header {
    params: TransitionParams,
    /// States the arrays cover (a chunk of a transition table covers a sub-range).
    states: Range<usize>,
    lens: Vec<usize>,
    solve: Option<SolveParams>,
    sweeps: usize,
    residual: f64,
}

fn encode(kind: u8, header: &Header, arrays: &[&[u8]]) -> Vec<u8> {
    let json = serde_json::to_vec(header).expect("header serialises");
    let mut out =
        Vec::with_capacity(64 + json.len() + arrays.iter().map(|a| a.len()).sum::<usize>());
    out.extend_from_slice(MAGIC);
    out.push(kind);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    for a in arrays {
        out.extend_from_slice(a);
    }
    let digest = Sha256::digest(&out);
    out.extend_from_slice(&digest);
    out
}

fn decode<'a>(
    what: &'static str,
    kind: u8,
    bytes: &'a [u8],
) -> Result<(Header, &'a [u8]), MdpError> {
    let bad = |reason: String| MdpError::BadFormat { what, reason };
    if bytes.len() < 8 + 1 + 4 + 4 + 32 || &bytes[..8] != MAGIC {
        return Err(bad("it does not start with the pushgen expert magic".into()));
    }
    let (body, digest) = bytes.split_at(bytes.len() - 32);
    if Sha256::digest(body).as_slice() != digest {
        return Err(bad(
            "checksum mismatch: the file is damaged or truncated".into()
        ));
    }
    if body[8] != kind {
        return Err(bad(format!(
            "it holds artifact kind {}, expected {kind}",
            body[8]
        )));
    }
    let version = u32::from_le_bytes(body[9..13].try_into().unwrap());
    if version != FORMAT_VERSION {
        return Err(bad(format!(
            "format version {version}; this pushgen reads version {FORMAT_VERSION}: rebuild the expert"
        )));
    }
    let hlen = u32::from_le_bytes(body[13..17].try_into().unwrap()) as usize;
    let header: Header = serde_json::from_slice(
        body.get(17..17 + hlen)
            .ok_or_else(|| bad("short header".into()))?,
    )
    .map_err(|e| bad(format!("header: {e}")))?;
    header
        .params
        .validate()
        .map_err(|e| bad(format!("header parameters: {e}")))?;
    if let Some(solve) = &header.solve {
        solve
            .validate()
            .map_err(|e| bad(format!("header solve parameters: {e}")))?;
    }
    Ok((header, &body[17 + hlen..]))
}

struct Reader<'a> {
    rest: &'a [u8],
    what: &'static str,
}

impl<'a> Reader<'a> {
    /// The next `n` elements of `width` bytes, refused (before anything is allocated) when
    /// fewer bytes are left than the header's length claims.
    fn take(&mut self, n: usize, width: usize) -> Result<&'a [u8], MdpError> {
        match n.checked_mul(width) {
            Some(bytes) if bytes <= self.rest.len() => {
                let (a, b) = self.rest.split_at(bytes);
                self.rest = b;
                Ok(a)
            }
            _ => Err(MdpError::BadFormat {
                what: self.what,
                reason: format!(
                    "the header says {n} elements of {width} bytes, only {} bytes of arrays are left",
                    self.rest.len()
                ),
            }),
        }
    }
    fn u32s(&mut self, n: usize) -> Result<Vec<u32>, MdpError> {
        Ok(self
            .take(n, 4)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn u16s(&mut self, n: usize) -> Result<Vec<u16>, MdpError> {
        Ok(self
            .take(n, 2)?
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, MdpError> {
        Ok(self
            .take(n, 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    /// Refuses bytes left over after the last array.
    fn finish(&self) -> Result<(), MdpError> {
        if self.rest.is_empty() {
            Ok(())
        } else {
            Err(MdpError::BadFormat {
                what: self.what,
                reason: format!("{} bytes follow the last array", self.rest.len()),
            })
        }
    }
}

fn le<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|x| f(*x)).collect()
}

impl TransitionTable {
    /// Encodes the table or chunk.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header {
            params: self.params,
            states: self.states.clone(),
            lens: vec![self.offsets.len(), self.next.len()],
            solve: None,
            sweeps: 0,
            residual: 0.0,
        };
        encode(
            KIND_TRANSITIONS,
            &header,
            &[
                &le(&self.offsets, u32::to_le_bytes),
                &le(&self.next, u32::to_le_bytes),
                &le(&self.counts, u16::to_le_bytes),
            ],
        )
    }
    /// Decodes and verifies a table written by [`TransitionTable::to_bytes`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, MdpError> {
        let what = "transition table";
        let (h, rest) = decode(what, KIND_TRANSITIONS, bytes)?;
        let bad = |reason: String| MdpError::BadFormat { what, reason };
        let [n_offsets, n_next] = h.lens[..] else {
            return Err(bad("the header needs two array lengths".into()));
        };
        // The space is validated (at most 3.6e8 states), so this cannot overflow.
        if h.states.start > h.states.end
            || h.states.end > h.params.space.len()
            || n_offsets != h.states.len() * ACTIONS + 1
        {
            return Err(bad(format!(
                "states {:?} and {n_offsets} row offsets do not fit a space of {} states",
                h.states,
                h.params.space.len()
            )));
        }
        let mut r = Reader { rest, what };
        let offsets = r.u32s(n_offsets)?;
        let next = r.u32s(n_next)?;
        let counts = r.u16s(n_next)?;
        r.finish()?;
        if offsets.first() != Some(&0)
            || offsets.last().map(|o| *o as usize) != Some(n_next)
            || offsets.windows(2).any(|w| w[0] > w[1])
            || next.iter().any(|s| *s as usize >= h.params.space.len())
        {
            return Err(bad(
                "row offsets or successor states are out of range".into()
            ));
        }
        Ok(Self {
            states: h.states,
            params: h.params,
            offsets,
            next,
            counts,
        })
    }
}

impl Solution {
    /// Encodes the solution.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header {
            params: self.params,
            states: 0..self.values.len(),
            lens: vec![self.values.len()],
            solve: Some(self.solve),
            sweeps: self.sweeps,
            residual: self.residual,
        };
        encode(
            KIND_SOLUTION,
            &header,
            &[
                &le(&self.values, f32::to_le_bytes),
                &le(&self.q, f32::to_le_bytes),
                &self.policy,
            ],
        )
    }
    /// Decodes and verifies a solution written by [`Solution::to_bytes`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, MdpError> {
        let what = "expert solution";
        let (h, rest) = decode(what, KIND_SOLUTION, bytes)?;
        let bad = |reason: String| MdpError::BadFormat { what, reason };
        let n = h.params.space.len();
        let (Some(solve), &[len]) = (h.solve, &h.lens[..]) else {
            return Err(bad(
                "the header lacks the solve parameters or the length".into()
            ));
        };
        if len != n {
            return Err(bad(format!("{len} values for a space of {n} states")));
        }
        let mut r = Reader { rest, what };
        let values = r.f32s(n)?;
        let q = r.f32s(n * ACTIONS)?;
        let policy = r.take(n, 1)?.to_vec();
        r.finish()?;
        if policy.iter().any(|a| *a as usize >= ACTIONS) {
            return Err(bad("a policy entry is not an action".into()));
        }
        Ok(Self {
            params: h.params,
            values,
            q,
            policy,
            solve,
            sweeps: h.sweeps,
            residual: h.residual,
        })
    }
}

#[cfg(test)]
mod tests {
    //! Regressions found by fuzzing (`pushgen-fuzz run transitions expert`): headers whose
    //! lengths or parameters would overflow or allocate without bound must be refused.
    use super::*;
    use crate::geometry::CuboidSize;
    use crate::mdp::StateSpace;
    use crate::world::{CuboidParams, PhysicsParams};

    fn params(space: StateSpace) -> TransitionParams {
        TransitionParams {
            cuboid: CuboidParams::new(CuboidSize::parse_cm("6x14").unwrap()),
            physics: PhysicsParams::default(),
            space,
            samples: 1,
            seed: 1,
            randomisation: crate::evaluation::Randomisation::NONE,
        }
    }

    /// 2 x 2 cells, 12 bins: 48 states.
    fn tiny() -> StateSpace {
        StateSpace {
            x_min: -0.05,
            x_max: 0.05,
            y_min: -0.05,
            y_max: 0.05,
            cell: 0.05,
            ori_bins: 12,
        }
    }

    fn header(space: StateSpace, states: Range<usize>, lens: Vec<usize>) -> Header {
        Header {
            params: params(space),
            states,
            lens,
            solve: Some(SolveParams::default()),
            sweeps: 1,
            residual: 0.0,
        }
    }

    fn reason(e: MdpError) -> String {
        match e {
            MdpError::BadFormat { reason, .. } => reason,
            other => panic!("not a format error: {other}"),
        }
    }

    #[test]
    fn a_header_claiming_more_elements_than_bytes_is_refused_before_allocating() {
        let offsets = vec![0u8; 4 * (ACTIONS + 1)];
        for n_next in [1_000_000_000_000usize, usize::MAX / 2, usize::MAX] {
            let h = header(tiny(), 0..1, vec![ACTIONS + 1, n_next]);
            let bytes = encode(KIND_TRANSITIONS, &h, &[&offsets]);
            let e = reason(TransitionTable::from_bytes(&bytes).unwrap_err());
            assert!(e.contains(&format!("says {n_next} elements")), "{e}");
        }
    }

    #[test]
    fn a_header_whose_space_is_not_valid_is_refused_before_its_size_is_computed() {
        // 1e-300 m cells: nx * ny * bins overflowed (a panic) before the space was checked.
        let space = StateSpace {
            cell: 1e-300,
            ..tiny()
        };
        let h = header(space, 0..0, vec![usize::MAX]);
        let bytes = encode(KIND_SOLUTION, &h, &[]);
        let e = reason(Solution::from_bytes(&bytes).unwrap_err());
        assert!(
            e.starts_with("header parameters") && e.contains("cell"),
            "{e}"
        );
        let bytes = encode(KIND_TRANSITIONS, &h, &[]);
        let e = reason(TransitionTable::from_bytes(&bytes).unwrap_err());
        assert!(e.starts_with("header parameters"), "{e}");
        let mut h = header(tiny(), 0..48, vec![48]);
        h.solve = Some(SolveParams {
            discount: 2.0,
            ..SolveParams::default()
        });
        let e = reason(Solution::from_bytes(&encode(KIND_SOLUTION, &h, &[])).unwrap_err());
        assert!(e.contains("discount"), "{e}");
    }

    #[test]
    fn bytes_after_the_last_array_are_refused() {
        let values = vec![0u8; 4 * 48];
        let q = vec![0u8; 4 * 48 * ACTIONS];
        let policy = vec![0u8; 48];
        let h = header(tiny(), 0..48, vec![48]);
        let exact = encode(KIND_SOLUTION, &h, &[&values, &q, &policy]);
        Solution::from_bytes(&exact).unwrap();
        let longer = encode(KIND_SOLUTION, &h, &[&values, &q, &policy, &[0]]);
        let e = reason(Solution::from_bytes(&longer).unwrap_err());
        assert!(e.contains("1 bytes follow the last array"), "{e}");
    }
}

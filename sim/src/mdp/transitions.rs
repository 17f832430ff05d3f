//! Estimating the transition table: for each non-goal state and action, `samples` continuous
//! states drawn inside the cell from a ChaCha8 stream keyed by (seed, state, action) alone are
//! pushed in the physics world and their next cells counted; chunks over state ranges merge to
//! exactly the table of one run.
//!
//! With [`TransitionParams::randomisation`] on, sample `j` of (state `s`, action `a`) is pushed
//! under the physics `crate::evaluation::trial_conditions` draws for index
//! `(s * ACTIONS + a) * samples + j` (stream `2^62 + index` of the seed, apart from the cells'
//! streams), so a robust table too depends only on its parameters, never on the chunking.

use super::{ACTIONS, MdpError, StateSpace, TransitionParams};
use crate::actions::PushAction;
use crate::evaluation::trial_conditions;
use crate::geometry::{Pose2, Vec2};
use crate::world::{FINGERTIP_RADIUS, PushWorld, SceneState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};

/// Sparse transition counts for a contiguous range of states, in compressed-row form: the
/// successors of (state `s`, action `a`) are `next[offsets[r]..offsets[r + 1]]` with
/// `r = (s - states.start) * ACTIONS + a`, sorted by next state.
#[derive(Debug, Clone, PartialEq)]
pub struct TransitionTable {
    /// What produced the counts.
    pub params: TransitionParams,
    /// The states covered.
    pub states: Range<usize>,
    /// Row offsets, one row per (state, action), plus the end.
    pub offsets: Vec<u32>,
    /// Successor states.
    pub next: Vec<u32>,
    /// How many samples reached each successor.
    pub counts: Vec<u16>,
}

/// Fraction of a (state, action)'s samples in which the fingertip started overlapping the
/// cuboid is dropped; after this many rejections a sample is given up.
const MAX_REJECTIONS: usize = 64;

/// Estimates the transitions of `states` (a sub-range of the state space). `progress` is
/// called with the number of states finished since its last call.
pub fn estimate_transitions(
    params: &TransitionParams,
    states: Range<usize>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<TransitionTable, MdpError> {
    params.validate()?;
    let space = params.space;
    if states.start > states.end || states.end > space.len() {
        return Err(MdpError::BadChunks(format!(
            "range {states:?} is not inside 0..{}",
            space.len()
        )));
    }
    let world = PushWorld::new(params.cuboid, params.physics)?;
    let done = AtomicU64::new(0);
    let rows: Vec<Vec<Vec<(u32, u16)>>> = states
        .clone()
        .into_par_iter()
        .map(|s| {
            let row = state_transitions(&world, params, s);
            if done.fetch_add(1, Ordering::Relaxed) % 64 == 63 {
                progress(64);
            }
            row
        })
        .collect::<Result<_, _>>()?;
    progress(done.load(Ordering::Relaxed) % 64);
    let mut table = TransitionTable {
        params: *params,
        states,
        offsets: Vec::with_capacity(rows.len() * ACTIONS + 1),
        next: Vec::new(),
        counts: Vec::new(),
    };
    table.offsets.push(0);
    for per_action in rows {
        for succ in per_action {
            for (n, c) in succ {
                table.next.push(n);
                table.counts.push(c);
            }
            table.offsets.push(table.next.len() as u32);
        }
    }
    Ok(table)
}

fn state_transitions(
    world: &PushWorld,
    params: &TransitionParams,
    s: usize,
) -> Result<Vec<Vec<(u32, u16)>>, MdpError> {
    let space = &params.space;
    let mut out = vec![Vec::new(); ACTIONS];
    if space.is_goal(s) {
        return Ok(out); // terminal: no transitions
    }
    for (a, action) in PushAction::ALL.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        rng.set_stream((s * ACTIONS + a) as u64);
        let mut nexts: Vec<u32> = Vec::with_capacity(params.samples);
        for j in 0..params.samples {
            let drawn;
            let world = if params.randomisation.is_none() {
                world
            } else {
                let index = ((s * ACTIONS + a) * params.samples + j) as u64;
                let conditions = trial_conditions(&params.randomisation, params.seed, index);
                drawn = PushWorld::new(
                    params.cuboid.perturbed(&conditions.physics)?,
                    params.physics,
                )?;
                &drawn
            };
            let Some((rel, theta)) = (0..MAX_REJECTIONS).find_map(|_| {
                let (rel, theta) = sample_in_cell(space, s, &mut rng);
                let fp = world.footprint(Pose2::new(0.0, 0.0, theta));
                (fp.distance_to_point(rel) >= FINGERTIP_RADIUS).then_some((rel, theta))
            }) else {
                continue;
            };
            let scene = SceneState {
                cuboid: Pose2::new(0.0, 0.0, theta),
                fingertip: rel,
            };
            let d = action.displacement(params.cuboid.body(), &scene);
            let after = world.push(&scene, d)?.after;
            let rel_after = after.fingertip - after.cuboid.centre();
            nexts.push(space.discretise(rel_after, after.cuboid.ori_deg()).0 as u32);
        }
        nexts.sort_unstable();
        for n in nexts {
            match out[a].last_mut() {
                Some((last, c)) if *last == n => *c += 1,
                _ => out[a].push((n, 1)),
            }
        }
    }
    Ok(out)
}

/// Concatenates chunks that tile the state space in order into one table.
pub fn merge_chunks(chunks: Vec<TransitionTable>) -> Result<TransitionTable, MdpError> {
    let mut it = chunks.into_iter();
    let mut merged = it
        .next()
        .ok_or_else(|| MdpError::BadChunks("no chunks".into()))?;
    if merged.states.start != 0 {
        return Err(MdpError::BadChunks(
            "the first chunk must start at state 0".into(),
        ));
    }
    for c in it {
        if c.params != merged.params {
            return Err(MdpError::BadChunks(
                "chunks were made with different parameters".into(),
            ));
        }
        if c.states.start != merged.states.end {
            return Err(MdpError::BadChunks(format!(
                "chunk {:?} does not follow {:?}",
                c.states, merged.states
            )));
        }
        let base = *merged.offsets.last().unwrap();
        merged
            .offsets
            .extend(c.offsets[1..].iter().map(|o| o + base));
        merged.next.extend(c.next);
        merged.counts.extend(c.counts);
        merged.states.end = c.states.end;
    }
    if merged.states.end != merged.params.space.len() {
        return Err(MdpError::BadChunks(format!(
            "chunks cover 0..{} of 0..{}",
            merged.states.end,
            merged.params.space.len()
        )));
    }
    Ok(merged)
}

impl TransitionTable {
    /// Successors of (s, a) with their counts.
    pub fn successors(&self, s: usize, a: usize) -> impl Iterator<Item = (usize, u16)> + '_ {
        let r = (s - self.states.start) * ACTIONS + a;
        let (lo, hi) = (self.offsets[r] as usize, self.offsets[r + 1] as usize);
        self.next[lo..hi]
            .iter()
            .zip(&self.counts[lo..hi])
            .map(|(n, c)| (*n as usize, *c))
    }
}

/// A uniform sample inside the cell of `s`: relative fingertip position and theta (rad). The
/// three draws are made in the order x, y, orientation.
fn sample_in_cell(space: &StateSpace, s: usize, rng: &mut ChaCha8Rng) -> (Vec2, f64) {
    let (fx, fy, fo) = (
        rng.random::<f64>(),
        rng.random::<f64>(),
        rng.random::<f64>(),
    );
    let (rel, ori_deg) = space.point_in_cell(s, fx, fy, fo);
    (rel, ori_deg.to_radians())
}

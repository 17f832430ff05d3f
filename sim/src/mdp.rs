//! The MDP expert: a discretised state space, a transition table learned by sampling pushes in
//! the physics world, value iteration, and the expert policy that looks its action up.
//!
//! State: the fingertip's position relative to the cuboid's centre, in world axes, on a square
//! grid of `cell` metres over `[x_min, x_max) x [y_min, y_max)`, and the cuboid's orientation
//! `ori` in `ori_bins` equal bins over [0, 180). The bins are aligned with the goal region
//! (75 and 105 degrees are bin edges), so "the state is a goal state" and "the cuboid is in the
//! goal region" are the same statement. A position outside the grid is clamped to the nearest
//! boundary cell (documented rule: the grid is chosen large enough that this happens only far
//! from the cuboid, where every action is a pure fingertip move).
//!
//! Transitions: for each non-goal state and action, `samples` continuous states are drawn
//! uniformly inside the cell (rejecting fingertips that overlap the cuboid) from a generator
//! seeded by (seed, state, action) alone, pushed, and the next cells counted. Estimation over a
//! range of state indices is therefore independent of how the states are split into chunks:
//! merged chunks equal one run over all states, byte for byte.
//!
//! Rewards: +10 on reaching the goal region, and a cost for every push ([`PushCost`]): the
//! paper's -1 per push (the default), or -1 per 3 cm of commanded fingertip travel (a 3 cm
//! push costs the paper's -1, a 1 cm push a third of it). Charging travel lowers the expert's
//! travel by 3-5% but, on a 1 cm grid, lets it loop on tiny pushes in a few trials (8x18:
//! 0.96 success); see BENCHMARKS.md. Discount [`DISCOUNT`]; value iteration stops when no
//! value changes by more than [`TOLERANCE`] in a sweep. All three are [`SolveParams`] fields.

use crate::actions::PushAction;
use crate::geometry::{GOAL_MAX_DEG, GOAL_MIN_DEG, Pose2, Vec2, normalize_ori_deg};
use crate::policy::{Policy, PolicyError, PolicyStep};
use crate::world::{
    CuboidParams, FINGERTIP_RADIUS, PhysicsParams, PushWorld, SceneState, SimError,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Number of actions.
pub const ACTIONS: usize = PushAction::ALL.len();
/// Reward for a push that reaches the goal region.
pub const GOAL_REWARD: f64 = 10.0;
/// Reward (cost) of a push under [`PushCost::PerPush`], and of 3 cm of travel under
/// [`PushCost::PerTravel`].
pub const PUSH_REWARD: f64 = -1.0;
/// Default discount factor of value iteration.
pub const DISCOUNT: f64 = 0.95;
/// Default stopping tolerance: value iteration stops when the largest change of a value in one
/// sweep is at most this.
pub const TOLERANCE: f64 = 1e-6;
/// Default limit of sweeps.
pub const MAX_SWEEPS: usize = 2000;
/// Travel that [`PushCost::PerTravel`] charges [`PUSH_REWARD`] for, m.
pub const TRAVEL_COST_UNIT_M: f64 = 0.03;

/// How value iteration charges a push.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PushCost {
    /// The paper's reward: -1 for every push, whatever its length.
    PerPush,
    /// -1 per [`TRAVEL_COST_UNIT_M`] of the action's commanded fingertip travel.
    PerTravel,
}

impl PushCost {
    /// The reward of taking `action`.
    pub fn reward(self, action: PushAction) -> f64 {
        match self {
            PushCost::PerPush => PUSH_REWARD,
            PushCost::PerTravel => PUSH_REWARD * action.nominal_length() / TRAVEL_COST_UNIT_M,
        }
    }
}

/// How an MDP is solved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SolveParams {
    /// The cost of a push.
    pub cost: PushCost,
    /// Discount factor, in (0, 1).
    pub discount: f64,
    /// Stop when no value changes by more than this in a sweep.
    pub tolerance: f64,
    /// Stop after this many sweeps even if the tolerance is not met.
    pub max_sweeps: usize,
}

impl Default for SolveParams {
    fn default() -> Self {
        Self {
            cost: PushCost::PerPush,
            discount: DISCOUNT,
            tolerance: TOLERANCE,
            max_sweeps: MAX_SWEEPS,
        }
    }
}

impl SolveParams {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), MdpError> {
        if !(self.discount > 0.0 && self.discount < 1.0) {
            return Err(MdpError::InvalidParameter {
                name: "discount",
                message: format!("{} is outside (0, 1)", self.discount),
            });
        }
        if !(self.tolerance >= 0.0 && self.tolerance.is_finite()) {
            return Err(MdpError::InvalidParameter {
                name: "tolerance",
                message: format!("{} is not a finite number >= 0", self.tolerance),
            });
        }
        if !(1..=1_000_000).contains(&self.max_sweeps) {
            return Err(MdpError::InvalidParameter {
                name: "max_sweeps",
                message: format!("{} is outside [1, 1000000]", self.max_sweeps),
            });
        }
        Ok(())
    }

    /// Value of a state from which no sampled push was possible (the cell lies inside the
    /// cuboid): the value of paying the dearest push forever without reaching the goal.
    pub fn blocked_value(&self) -> f64 {
        let dearest = PushAction::ALL
            .iter()
            .map(|a| self.cost.reward(*a))
            .fold(0.0, f64::min);
        dearest / (1.0 - self.discount)
    }
}

/// Errors of the MDP expert.
#[derive(Debug, thiserror::Error)]
pub enum MdpError {
    /// A parameter is out of range.
    #[error("invalid {name}: {message}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong and what is allowed.
        message: String,
    },
    /// The physics refused a sampled push.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Chunks do not cover the state space exactly once, in order.
    #[error("transition chunks do not tile the state space: {0}")]
    BadChunks(String),
    /// A file is not a pushgen expert artifact, or is damaged.
    #[error("not a valid pushgen {what} file: {reason}")]
    BadFormat {
        /// Which artifact was expected.
        what: &'static str,
        /// What was wrong.
        reason: String,
    },
}

/// The discretisation of the MDP.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StateSpace {
    /// Lower x bound of the relative fingertip position, m.
    pub x_min: f64,
    /// Upper x bound, m.
    pub x_max: f64,
    /// Lower y bound, m.
    pub y_min: f64,
    /// Upper y bound, m.
    pub y_max: f64,
    /// Grid cell side, m.
    pub cell: f64,
    /// Orientation bins over [0, 180) degrees (a multiple of 12, so 75 and 105 are bin edges).
    pub ori_bins: usize,
}

impl Default for StateSpace {
    /// 1 cm cells over +-32 cm and 5-degree bins: every start of the evaluation protocol (the
    /// fingertip up to 20 cm from the surface of cuboids up to 18 cm long) lies inside.
    fn default() -> Self {
        Self {
            x_min: -0.32,
            x_max: 0.32,
            y_min: -0.32,
            y_max: 0.32,
            cell: 0.01,
            ori_bins: 36,
        }
    }
}

impl StateSpace {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), MdpError> {
        let bad = |name, message: String| Err(MdpError::InvalidParameter { name, message });
        if !(self.cell >= 0.002 && self.cell <= 0.05) {
            return bad(
                "cell",
                format!("{} m is outside [0.002, 0.05] m", self.cell),
            );
        }
        if !(self.x_max > self.x_min && self.y_max > self.y_min) {
            return bad("bounds", "each max must exceed its min".into());
        }
        if self.x_max - self.x_min > 2.0 || self.y_max - self.y_min > 2.0 {
            return bad("bounds", "the grid may span at most 2 m".into());
        }
        if self.nx() == 0 || self.ny() == 0 {
            return bad(
                "bounds",
                format!("each side must span at least one {} m cell", self.cell),
            );
        }
        if self.ori_bins == 0 || !self.ori_bins.is_multiple_of(12) || self.ori_bins > 360 {
            return bad(
                "ori_bins",
                format!("{} must be a multiple of 12 in [12, 360]", self.ori_bins),
            );
        }
        Ok(())
    }
    /// Cells along x.
    pub fn nx(&self) -> usize {
        libm::round((self.x_max - self.x_min) / self.cell) as usize
    }
    /// Cells along y.
    pub fn ny(&self) -> usize {
        libm::round((self.y_max - self.y_min) / self.cell) as usize
    }
    /// Number of states.
    pub fn len(&self) -> usize {
        self.nx() * self.ny() * self.ori_bins
    }
    /// Whether the space is empty (never, once validated).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Width of an orientation bin, degrees.
    pub fn bin_deg(&self) -> f64 {
        180.0 / self.ori_bins as f64
    }
    /// State index of grid cell (ix, iy) and bin io.
    pub fn index(&self, ix: usize, iy: usize, io: usize) -> usize {
        (io * self.ny() + iy) * self.nx() + ix
    }
    /// Grid cell and bin of a state index.
    pub fn coords(&self, s: usize) -> (usize, usize, usize) {
        let (nx, ny) = (self.nx(), self.ny());
        (s % nx, (s / nx) % ny, s / (nx * ny))
    }
    /// The state of a relative fingertip position and orientation, and whether it was clamped.
    pub fn discretise(&self, rel: Vec2, ori_deg: f64) -> (usize, bool) {
        let fx = libm::floor((rel.x - self.x_min) / self.cell);
        let fy = libm::floor((rel.y - self.y_min) / self.cell);
        let (nx, ny) = (self.nx() as f64, self.ny() as f64);
        let clamped = fx < 0.0 || fy < 0.0 || fx >= nx || fy >= ny;
        let ix = fx.clamp(0.0, nx - 1.0) as usize;
        let iy = fy.clamp(0.0, ny - 1.0) as usize;
        let io = ((normalize_ori_deg(ori_deg) / self.bin_deg()) as usize).min(self.ori_bins - 1);
        (self.index(ix, iy, io), clamped)
    }
    /// Whether orientation bin `io` lies inside the goal region.
    pub fn is_goal_bin(&self, io: usize) -> bool {
        let lo = io as f64 * self.bin_deg();
        lo >= GOAL_MIN_DEG - 1e-9 && lo + self.bin_deg() <= GOAL_MAX_DEG + 1e-9
    }
    /// Whether state `s` is a goal (terminal) state.
    pub fn is_goal(&self, s: usize) -> bool {
        self.is_goal_bin(self.coords(s).2)
    }
    /// A uniform sample inside the cell of `s`: relative fingertip position and theta (rad).
    fn sample(&self, s: usize, rng: &mut ChaCha8Rng) -> (Vec2, f64) {
        let (ix, iy, io) = self.coords(s);
        let x = self.x_min + (ix as f64 + rng.random::<f64>()) * self.cell;
        let y = self.y_min + (iy as f64 + rng.random::<f64>()) * self.cell;
        let o = (io as f64 + rng.random::<f64>()) * self.bin_deg();
        (Vec2::new(x, y), o.to_radians())
    }
}

/// Everything that determines a transition table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TransitionParams {
    /// The cuboid.
    pub cuboid: CuboidParams,
    /// The physics settings.
    pub physics: PhysicsParams,
    /// The discretisation.
    pub space: StateSpace,
    /// Continuous samples per (state, action).
    pub samples: usize,
    /// Seed of the samples.
    pub seed: u64,
}

impl TransitionParams {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), MdpError> {
        self.space.validate()?;
        self.cuboid.validate()?;
        self.physics.validate()?;
        if !(1..=1000).contains(&self.samples) {
            return Err(MdpError::InvalidParameter {
                name: "samples",
                message: format!("{} is outside [1, 1000]", self.samples),
            });
        }
        Ok(())
    }
}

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
        for _ in 0..params.samples {
            let Some((rel, theta)) = (0..MAX_REJECTIONS).find_map(|_| {
                let (rel, theta) = space.sample(s, &mut rng);
                let fp = world.footprint(Pose2::new(0.0, 0.0, theta));
                (fp.distance_to_point(rel) >= FINGERTIP_RADIUS).then_some((rel, theta))
            }) else {
                continue;
            };
            let scene = SceneState {
                cuboid: Pose2::new(0.0, 0.0, theta),
                fingertip: rel,
            };
            let d = action.displacement(params.cuboid.size, &scene);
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

/// The solved MDP: values, Q-values and the greedy policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// What the transitions were made with.
    pub params: TransitionParams,
    /// Optimal value of each state.
    pub values: Vec<f32>,
    /// Q-values, `q[s * ACTIONS + a]`.
    pub q: Vec<f32>,
    /// Greedy action index per state (ties to the lowest index).
    pub policy: Vec<u8>,
    /// How it was solved.
    pub solve: SolveParams,
    /// Sweeps value iteration ran.
    pub sweeps: usize,
    /// Largest value change in the last sweep.
    pub residual: f64,
}

/// Solves the MDP by value iteration (Jacobi sweeps, parallel over states: the result does not
/// depend on the thread count).
pub fn value_iteration(table: &TransitionTable, solve: &SolveParams) -> Result<Solution, MdpError> {
    solve.validate()?;
    let n = table.params.space.len();
    if table.states != (0..n) {
        return Err(MdpError::BadChunks(
            "value iteration needs the whole table".into(),
        ));
    }
    let space = table.params.space;
    let goal: Vec<bool> = (0..n).map(|s| space.is_goal(s)).collect();
    let mut v = vec![0.0f64; n];
    let mut next_v = vec![0.0f64; n];
    let mut sweeps = 0;
    let mut residual = f64::INFINITY;
    let push_reward = PushAction::ALL.map(|a| solve.cost.reward(a));
    let blocked = solve.blocked_value();
    let q_of = |s: usize, a: usize, v: &[f64]| -> Option<f64> {
        let mut total = 0u32;
        let mut acc = 0.0;
        for (sn, c) in table.successors(s, a) {
            let r = push_reward[a] + if goal[sn] { GOAL_REWARD } else { 0.0 };
            let future = if goal[sn] {
                0.0
            } else {
                solve.discount * v[sn]
            };
            acc += c as f64 * (r + future);
            total += c as u32;
        }
        (total > 0).then(|| acc / total as f64)
    };
    while sweeps < solve.max_sweeps && residual > solve.tolerance {
        next_v.par_iter_mut().enumerate().for_each(|(s, out)| {
            *out = if goal[s] {
                0.0
            } else {
                (0..ACTIONS)
                    .filter_map(|a| q_of(s, a, &v))
                    .fold(None, |m: Option<f64>, q| Some(m.map_or(q, |m| m.max(q))))
                    .unwrap_or(blocked)
            };
        });
        residual = v
            .par_iter()
            .zip(&next_v)
            .map(|(a, b)| (a - b).abs())
            .reduce(|| 0.0, f64::max);
        std::mem::swap(&mut v, &mut next_v);
        sweeps += 1;
    }
    let mut q = vec![0.0f32; n * ACTIONS];
    let mut policy = vec![PushAction::Perpendicular3.index() as u8; n];
    q.par_chunks_mut(ACTIONS)
        .zip(policy.par_iter_mut())
        .enumerate()
        .for_each(|(s, (qs, p))| {
            let mut best = f64::NEG_INFINITY;
            for (a, q_out) in qs.iter_mut().enumerate() {
                let val = if goal[s] {
                    0.0
                } else {
                    q_of(s, a, &v).unwrap_or(blocked)
                };
                *q_out = val as f32;
                if val > best {
                    best = val;
                    *p = a as u8;
                }
            }
        });
    Ok(Solution {
        params: table.params,
        values: v.iter().map(|x| *x as f32).collect(),
        q,
        policy,
        solve: *solve,
        sweeps,
        residual,
    })
}

/// What the expert decided in one scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertDecision {
    /// The discrete state the scene falls in.
    pub state: usize,
    /// The greedy action.
    pub action: PushAction,
    /// Q-values of the state, in [`PushAction::ALL`] order.
    pub q: [f32; ACTIONS],
}

/// The MDP expert as a policy: discretise the simulator state, look the action up.
#[derive(Debug, Clone)]
pub struct ExpertPolicy {
    solution: Arc<Solution>,
}

impl ExpertPolicy {
    /// The expert of a solved MDP.
    pub fn new(solution: Arc<Solution>) -> Self {
        Self { solution }
    }
    /// The action the expert takes in `scene`.
    pub fn action(&self, scene: &SceneState) -> PushAction {
        self.decide(scene).action
    }

    /// The expert's decision in `scene`: its discrete state, the action and the Q-values.
    pub fn decide(&self, scene: &SceneState) -> ExpertDecision {
        let rel = scene.fingertip - scene.cuboid.centre();
        let (s, _) = self
            .solution
            .params
            .space
            .discretise(rel, scene.cuboid.ori_deg());
        let mut q = [0.0f32; ACTIONS];
        q.copy_from_slice(&self.solution.q[s * ACTIONS..(s + 1) * ACTIONS]);
        ExpertDecision {
            state: s,
            action: PushAction::ALL[self.solution.policy[s] as usize],
            q,
        }
    }

    /// The solution it looks actions up in.
    pub fn solution(&self) -> &Solution {
        &self.solution
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> &str {
        "expert"
    }
    fn act(
        &mut self,
        _observation: Option<&crate::camera::Observation>,
        scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        let a = self.action(scene);
        Ok(PolicyStep::push(
            a.displacement(self.solution.params.cuboid.size, scene),
        ))
    }
}

// ---- binary format -------------------------------------------------------------------------
//
// magic "PUSHGENM" | kind u8 (1 = transitions, 2 = solution) | version u32 LE |
// header length u32 LE | header JSON (parameters and array lengths) | arrays, little-endian |
// sha256 of everything before it (32 bytes).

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
    Ok((header, &body[17 + hlen..]))
}

struct Reader<'a> {
    rest: &'a [u8],
    what: &'static str,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], MdpError> {
        if self.rest.len() < n {
            return Err(MdpError::BadFormat {
                what: self.what,
                reason: "arrays shorter than the header says".into(),
            });
        }
        let (a, b) = self.rest.split_at(n);
        self.rest = b;
        Ok(a)
    }
    fn u32s(&mut self, n: usize) -> Result<Vec<u32>, MdpError> {
        Ok(self
            .take(4 * n)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn u16s(&mut self, n: usize) -> Result<Vec<u16>, MdpError> {
        Ok(self
            .take(2 * n)?
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, MdpError> {
        Ok(self
            .take(4 * n)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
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
        let policy = r.take(n)?.to_vec();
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

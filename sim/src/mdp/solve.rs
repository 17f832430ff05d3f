//! Value iteration over a transition table: Jacobi sweeps, parallel over states, so the
//! values do not depend on the thread count.

use super::{ACTIONS, GOAL_REWARD, MdpError, SolveParams, TransitionParams, TransitionTable};
use crate::actions::PushAction;
use rayon::prelude::*;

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

impl Solution {
    /// Whether this expert was built for `body`: the same shape and, to 1e-9 m, the same size.
    pub fn is_for(&self, body: crate::geometry::Body) -> bool {
        let built = self.params.cuboid.body();
        built.shape == body.shape
            && (built.size.long - body.size.long).abs() < 1e-9
            && (built.size.short - body.size.short).abs() < 1e-9
    }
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
    let push_reward = PushAction::ALL.map(|a| solve.cost.reward(a.nominal_length()));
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

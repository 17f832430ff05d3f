//! A solved MDP expert read back from the store: the `solve` job's `expert.pge`, which the
//! workers' `rollouts` and `evaluate(expert)` jobs and the trainers' `dagger` jobs all load,
//! verified against its recorded sha256 and checked to be the expert of the object the job
//! pushes.

use crate::{ArtifactKind, ArtifactRef, ArtifactStore, Error, Result};
use pushgen_sim::Body;
use pushgen_sim::mdp::Solution;

/// The expert stored at `r`, which must be the expert of `body` (its shape and size).
///
/// # Errors
///
/// The store's error when it cannot be read (or reads back damaged), and
/// [`Error::InvalidExpert`] when its bytes do not decode or it is another object's expert.
pub async fn read_expert(store: &ArtifactStore, r: &ArtifactRef, body: Body) -> Result<Solution> {
    let bytes = store.get_verified(r).await?;
    let invalid = |reason: String| Error::InvalidExpert {
        key: r.key.clone(),
        reason,
    };
    let solution = Solution::from_bytes(&bytes).map_err(|e| invalid(e.to_string()))?;
    if !solution.is_for(body) {
        return Err(invalid(format!(
            "it holds the expert of a {} cm {}, not a {} cm {}",
            solution.params.cuboid.size, solution.params.cuboid.shape, body.size, body.shape
        )));
    }
    Ok(solution)
}

/// The one expert among a job's `inputs` (the others are skipped), read by [`read_expert`].
///
/// # Errors
///
/// [`Error::ExpertInputs`] unless exactly one input is an expert, else [`read_expert`]'s.
pub async fn read_the_expert(
    store: &ArtifactStore,
    inputs: &[ArtifactRef],
    body: Body,
) -> Result<Solution> {
    let experts: Vec<&ArtifactRef> = inputs
        .iter()
        .filter(|r| r.kind == ArtifactKind::Expert)
        .collect();
    let [expert] = experts[..] else {
        return Err(Error::ExpertInputs {
            count: experts.len(),
        });
    };
    read_expert(store, expert, body).await
}

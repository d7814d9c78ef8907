//! Starting points from the caller (warm starts) and uniform random ones.

use crate::chain::Actions;
use crate::error::DdpError;
use crate::eval::Evaluator;
use nalgebra::DMatrix;
use rand::rngs::StdRng;

/// Warm starts (clipped into the bounds; missing actions drawn at random) followed by
/// `random` uniform starts, as a `P × S` matrix.
pub(crate) fn initial_points(
    evaluator: &Evaluator<'_>,
    warm: &[Actions],
    random: usize,
    rng: &mut StdRng,
) -> Result<DMatrix<f64>, DdpError> {
    let chain = evaluator.chain();
    let p = evaluator.n_params();
    let mut cols = Vec::with_capacity(warm.len() + random);
    for w in warm {
        let mut filled = chain.random_actions(evaluator.stage(), rng);
        for b in evaluator.blocks() {
            if let Some(Some(a)) = w.get(b.stage) {
                if a.len() != b.dim {
                    return Err(DdpError::Dimension {
                        what: "warm-start action",
                        expected: b.dim,
                        got: a.len(),
                    });
                }
                DdpError::check_finite("warm-start action", a.iter())?;
                let mut a = a.clone();
                if let Some(bounds) = chain.action_bounds(b.stage) {
                    bounds.clip(a.as_mut_slice());
                }
                filled[b.stage] = Some(a);
            }
        }
        cols.push(evaluator.pack(&filled)?);
    }
    for _ in 0..random {
        cols.push(evaluator.pack(&chain.random_actions(evaluator.stage(), rng))?);
    }
    if cols.is_empty() {
        return Err(DdpError::Invalid {
            what: "starts",
            why: "no warm start and no random start".into(),
        });
    }
    Ok(DMatrix::from_fn(p, cols.len(), |i, j| cols[j][i]))
}

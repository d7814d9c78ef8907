//! Derivative-free planners over the same [`Evaluator`]: exhaustive grid search (the
//! oracle for tests), uniform random search, and the cross-entropy method (as in PETS).
//! Candidates are evaluated in batches through the models.

use crate::chain::{Actions, Chain};
use crate::error::DdpError;
use crate::eval::{EvalConfig, Evaluator};
use crate::planner::{Plan, PlanStats, finish_plan, initial_points};
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Instant;

/// A derivative-free planner: it searches a prepared [`Evaluator`], and [`plan`](Self::plan)
/// prepares one from the chain, the stage and the observed state.
pub trait Search {
    /// What a search finds: a [`Plan`], or a plan and what the search saw on the way.
    type Found;

    /// Searches with a prepared evaluator, starting from `warm_starts` where the method
    /// takes any (the grids take none: a non-empty list is an error).
    fn search(
        &self,
        evaluator: &Evaluator<'_>,
        warm_starts: &[Actions],
    ) -> Result<Self::Found, DdpError>;

    /// Searches for stages `stage..N` from the observed `x`.
    fn plan(
        &self,
        chain: &Chain,
        stage: usize,
        x: &[f64],
        eval: EvalConfig,
        warm_starts: &[Actions],
    ) -> Result<Self::Found, DdpError> {
        self.search(&Evaluator::new(chain, stage, x, eval)?, warm_starts)
    }
}

/// The error of a grid given warm starts: its points are fixed.
pub(crate) fn no_warm_starts(what: &'static str, warm_starts: &[Actions]) -> Result<(), DdpError> {
    if warm_starts.is_empty() {
        Ok(())
    } else {
        Err(DdpError::Invalid {
            what,
            why: format!("takes no warm starts, got {}", warm_starts.len()),
        })
    }
}

/// Best column of a batch evaluation, first one on ties.
fn best_of(values: &[f64]) -> Option<(usize, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (i, v) in values.iter().enumerate() {
        if v.is_finite() && best.is_none_or(|(_, b)| *v > b) {
            best = Some((i, *v));
        }
    }
    best
}

/// Exhaustive search over a regular grid of `points_per_dim` values per action
/// parameter (limits included), so `points_per_dim^P` plans.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GridSearch {
    /// Grid points per action dimension (≥ 1; 1 means the centre of the box).
    pub points_per_dim: usize,
    /// Plans per batch through the models.
    pub batch_size: usize,
    /// Refuse grids larger than this.
    pub max_plans: usize,
}

impl Default for GridSearch {
    fn default() -> Self {
        Self {
            points_per_dim: 21,
            batch_size: 1024,
            max_plans: 50_000_000,
        }
    }
}

impl GridSearch {
    /// A grid of `points_per_dim` points per dimension.
    pub fn new(points_per_dim: usize) -> Self {
        Self {
            points_per_dim,
            ..Self::default()
        }
    }

    /// Searches the grid with a prepared evaluator.
    fn search_grid(&self, evaluator: &Evaluator<'_>) -> Result<Plan, DdpError> {
        let started = Instant::now();
        let values = self.values(evaluator)?;
        let (best, _) = best_of(&values)
            .ok_or_else(|| DdpError::Numerical("no grid plan has a finite value".into()))?;
        let stats = PlanStats {
            starts: values.len(),
            evaluations: values.len(),
            batches: values.len().div_ceil(self.batch_size),
            best_start: best,
            ..PlanStats::default()
        };
        finish_plan(evaluator, &self.point(evaluator, best), stats, started)
    }

    /// Number of grid plans for `n_params` parameters, if within `max_plans`.
    pub fn size(&self, n_params: usize) -> Result<usize, DdpError> {
        let g = self.points_per_dim;
        if g == 0 || self.batch_size == 0 {
            return Err(DdpError::Invalid {
                what: "grid search",
                why: "points_per_dim and batch_size must be positive".into(),
            });
        }
        u32::try_from(n_params)
            .ok()
            .and_then(|p| g.checked_pow(p))
            .filter(|t| *t <= self.max_plans)
            .ok_or_else(|| DdpError::Invalid {
                what: "grid search",
                why: format!(
                    "{g}^{n_params} plans exceed the limit of {}",
                    self.max_plans
                ),
            })
    }

    /// The grid coordinates of plan `index`: its mixed-radix digits, parameter 0
    /// fastest.
    pub fn digits(&self, n_params: usize, index: usize) -> Vec<usize> {
        let g = self.points_per_dim.max(1);
        let mut idx = index;
        (0..n_params)
            .map(|_| {
                let d = idx % g;
                idx /= g;
                d
            })
            .collect()
    }

    /// The parameters of grid plan `index` (limits included; one point is the centre).
    pub fn point(&self, evaluator: &Evaluator<'_>, index: usize) -> DVector<f64> {
        let (lo, hi) = evaluator.param_bounds();
        self.point_in(&lo, &hi, index)
    }

    fn point_in(&self, lo: &DVector<f64>, hi: &DVector<f64>, index: usize) -> DVector<f64> {
        let g = self.points_per_dim;
        let digits = self.digits(lo.len(), index);
        DVector::from_fn(digits.len(), |i, _| {
            if g <= 1 {
                0.5 * (lo[i] + hi[i])
            } else {
                lo[i] + (hi[i] - lo[i]) * (digits[i] as f64) / ((g - 1) as f64)
            }
        })
    }

    /// `J` of every grid plan, by plan index (`-∞` where not finite).
    pub fn values(&self, evaluator: &Evaluator<'_>) -> Result<Vec<f64>, DdpError> {
        let p = evaluator.n_params();
        let total = self.size(p)?;
        let (lo, hi) = evaluator.param_bounds();
        let mut plans = DMatrix::zeros(p, total);
        for j in 0..total {
            plans.set_column(j, &self.point_in(&lo, &hi, j));
        }
        evaluator.values(&plans, self.batch_size)
    }
}

/// Uniform random search: `samples` plans drawn in the bounds (plus warm starts).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RandomSearch {
    /// Number of random plans.
    pub samples: usize,
    /// Plans per batch through the models.
    pub batch_size: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for RandomSearch {
    fn default() -> Self {
        Self {
            samples: 1000,
            batch_size: 1024,
            seed: 0,
        }
    }
}

impl Search for GridSearch {
    type Found = Plan;

    fn search(&self, evaluator: &Evaluator<'_>, warm_starts: &[Actions]) -> Result<Plan, DdpError> {
        no_warm_starts("grid search", warm_starts)?;
        self.search_grid(evaluator)
    }
}

impl Search for RandomSearch {
    type Found = Plan;

    fn search(&self, evaluator: &Evaluator<'_>, warm_starts: &[Actions]) -> Result<Plan, DdpError> {
        let started = Instant::now();
        if self.batch_size == 0 {
            return Err(DdpError::Invalid {
                what: "random search",
                why: "batch_size must be positive".into(),
            });
        }
        let mut rng = StdRng::seed_from_u64(self.seed);
        let all = initial_points(evaluator, warm_starts, self.samples, &mut rng)?;
        let mut stats = PlanStats {
            starts: all.ncols(),
            ..PlanStats::default()
        };
        let mut best: Option<(f64, DVector<f64>)> = None;
        let mut first = 0;
        while first < all.ncols() {
            let n = self.batch_size.min(all.ncols() - first);
            let batch = all.columns(first, n).into_owned();
            let eval = evaluator.evaluate(&batch)?;
            stats.evaluations += n;
            stats.batches += 1;
            if let Some((j, v)) = best_of(&eval.value)
                && best.as_ref().is_none_or(|(b, _)| v > *b)
            {
                best = Some((v, batch.column(j).into_owned()));
                stats.best_start = first + j;
            }
            first += n;
        }
        let (_, params) =
            best.ok_or_else(|| DdpError::Numerical("no random plan has a finite value".into()))?;
        finish_plan(evaluator, &params, stats, started)
    }
}

/// The cross-entropy method: a diagonal Gaussian over the (normalised) actions, refitted
/// to the best `elites` of `population` samples each iteration; the first warm start (if
/// any) is the initial mean.
#[derive(Debug, Clone, PartialEq)]
pub struct Cem {
    /// Samples per iteration (one batch).
    pub population: usize,
    /// Samples the distribution is refitted to.
    pub elites: usize,
    /// Iterations.
    pub iterations: usize,
    /// Weight of the old distribution in the refit (0: plain refit).
    pub smoothing: f64,
    /// Floor of the standard deviation (normalised units).
    pub min_std: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for Cem {
    fn default() -> Self {
        Self {
            population: 64,
            elites: 8,
            iterations: 10,
            smoothing: 0.1,
            min_std: 1e-4,
            seed: 0,
        }
    }
}

impl Search for Cem {
    type Found = Plan;

    fn search(&self, evaluator: &Evaluator<'_>, warm_starts: &[Actions]) -> Result<Plan, DdpError> {
        let started = Instant::now();
        if self.population == 0 || self.elites == 0 || self.elites > self.population {
            return Err(DdpError::Invalid {
                what: "CEM",
                why: "need 0 < elites ≤ population".into(),
            });
        }
        let p = evaluator.n_params();
        let mut rng = StdRng::seed_from_u64(self.seed);
        let (lo, hi) = evaluator.param_bounds();
        let width = &hi - &lo;
        let mut mean = DVector::from_element(p, 0.5);
        if let Some(w) = warm_starts.first() {
            let init = initial_points(evaluator, std::slice::from_ref(w), 0, &mut rng)?;
            for i in 0..p {
                if width[i] > 0.0 {
                    mean[i] = ((init[(i, 0)] - lo[i]) / width[i]).clamp(0.0, 1.0);
                }
            }
        }
        let mut std = DVector::from_element(p, 0.5);
        let mut stats = PlanStats {
            starts: self.population,
            ..PlanStats::default()
        };
        let mut best: Option<(f64, DVector<f64>)> = None;
        for _ in 0..self.iterations {
            let batch = DMatrix::from_fn(p, self.population, |i, j| {
                let u = if j == 0 {
                    mean[i]
                } else {
                    (mean[i] + std[i] * standard_normal(&mut rng)).clamp(0.0, 1.0)
                };
                lo[i] + width[i] * u
            });
            let eval = evaluator.evaluate(&batch)?;
            stats.evaluations += self.population;
            stats.batches += 1;
            stats.iterations += 1;
            let mut order: Vec<usize> = (0..self.population)
                .filter(|j| eval.value[*j].is_finite())
                .collect();
            if order.is_empty() {
                return Err(DdpError::Numerical(
                    "no CEM sample has a finite value".into(),
                ));
            }
            order.sort_by(|a, b| eval.value[*b].total_cmp(&eval.value[*a]));
            let top = order[0];
            if best.as_ref().is_none_or(|(b, _)| eval.value[top] > *b) {
                best = Some((eval.value[top], batch.column(top).into_owned()));
            }
            let elites = &order[..self.elites.min(order.len())];
            for i in 0..p {
                if width[i] <= 0.0 {
                    continue;
                }
                let us: Vec<f64> = elites
                    .iter()
                    .map(|j| (batch[(i, *j)] - lo[i]) / width[i])
                    .collect();
                let m = us.iter().sum::<f64>() / us.len() as f64;
                let v = us.iter().map(|u| (u - m) * (u - m)).sum::<f64>() / us.len() as f64;
                mean[i] = self.smoothing * mean[i] + (1.0 - self.smoothing) * m;
                std[i] =
                    (self.smoothing * std[i] + (1.0 - self.smoothing) * v.sqrt()).max(self.min_std);
            }
        }
        let (_, params) =
            best.ok_or_else(|| DdpError::Numerical("CEM found no finite plan".into()))?;
        finish_plan(evaluator, &params, stats, started)
    }
}

/// A standard normal draw (Box–Muller), so that only `rand` is needed.
fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

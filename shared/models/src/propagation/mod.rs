//! How a Gaussian input N(μ, Σ) is pushed through an MLP (ARCHITECTURE.md, “Stochastic network”): the selectable
//! modes, the moments each gives, and each mode's reverse pass (adjoints of the input
//! mean and covariance from adjoints of the output mean and covariance).

pub mod bivariate;
mod full;
mod tangent;
#[cfg(test)]
mod tests;

pub(crate) use full::FullTape;
pub(crate) use tangent::{Gate, TangentTape};

use crate::mlp::{GradientMode, Mlp, PropTape};
use crate::special::SpecialFns;
use crate::{BatchCov, ModelError};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// How the mean net (and, with [`ErrorTerm::Expected`], the error net) pushes a
/// Gaussian input through itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PropagationMode {
    /// The paper: exact moments of each unit, but the covariance between hidden units is
    /// dropped (diagonal) after every layer. Off by a factor of order one in the output
    /// covariance at any input variance (README, "Propagation modes").
    #[default]
    Diagonal,
    /// First order at the mean: `E[y] = F(μ)`, `Cov[y] = J Σ Jᵀ` with J = ∂F/∂x at μ. Exact as
    /// Σ → 0; ignores curvature (the ReLU kinks the input distribution straddles). Its
    /// covariance is piecewise constant in μ (a ReLU net is piecewise linear).
    Linearized,
    /// Each hidden unit as its best linear function of the input plus an independent
    /// residual: keeps the covariance that hidden units share through the input (rank ≤
    /// input dim, exact for Gaussian pre-activations by Stein's lemma: Cov[ReLU(p), x] =
    /// Φ(α)·Cov[p, x]) and each unit's exact variance, drops the covariance between the
    /// residuals. Costs about (input dim + 2) diagonal propagations.
    LowRank,
    /// The full covariance between hidden units with the exact second moments of every
    /// pair of rectified Gaussians (bivariate normal integrals). The reference: most
    /// accurate, O(h²) bivariate integrals and O(h³) products per layer and input.
    FullCovariance,
}

impl PropagationMode {
    /// Every mode, in the order of their names in configs.
    pub const ALL: [Self; 4] = [
        Self::Diagonal,
        Self::Linearized,
        Self::LowRank,
        Self::FullCovariance,
    ];

    /// Name as used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Diagonal => "diagonal",
            Self::Linearized => "linearized",
            Self::LowRank => "low_rank",
            Self::FullCovariance => "full_covariance",
        }
    }
}

/// Which error-net term enters the predicted covariance (the noise ΔF(x)·η, η ~ N(0, I)
/// independent of x, adds diag(E[ΔF(x)²]) to Cov[F(x)]; its mean is zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorTerm {
    /// diag(ΔF(μ)²): the error net at the input mean (the paper).
    #[default]
    AtMean,
    /// `diag(E[ΔF(x)²]) = E[ΔF]² + Var[ΔF]` per output, x ~ N(μ, Σ), with the error net
    /// propagated in the same mode as the mean net (costs as much again).
    Expected,
}

impl ErrorTerm {
    /// Every term, in the order of their names in configs.
    pub const ALL: [Self; 2] = [Self::AtMean, Self::Expected];

    /// Name as used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::AtMean => "at_mean",
            Self::Expected => "expected",
        }
    }
}

named_enum_parsing!(PropagationMode, "propagation mode");
named_enum_parsing!(ErrorTerm, "error term");

/// What a propagation recorded for its reverse pass.
#[derive(Debug, Clone)]
pub(crate) enum NetTape {
    Diagonal(PropTape),
    Tangent(TangentTape),
    Full(FullTape),
}

/// Output moments of a net for a batch (the net's own units).
#[derive(Debug, Clone)]
pub(crate) struct NetMoments {
    /// `out × n`.
    pub mean: DMatrix<f64>,
    /// `n` matrices `out × out`.
    pub cov: Vec<DMatrix<f64>>,
    pub tape: Option<NetTape>,
}

/// Adjoints of the input moments: for a scalar f of the outputs, ∂f/∂μᵢ (`in × n`) and
/// ∂f/∂Σᵢ (`n` symmetric `in × in`, every entry of Σᵢ taken as its own variable).
#[derive(Debug, Clone, PartialEq)]
pub struct InputAdjoint {
    /// ∂f/∂μᵢ, one column per input: `in × n`.
    pub mean: DMatrix<f64>,
    /// ∂f/∂Σᵢ, one symmetric `in × in` matrix per input.
    pub cov: Vec<DMatrix<f64>>,
}

/// Adjoints of the output moments of a scalar f: ∂f/∂E[yᵢ] (`out × n`, one column per
/// input) and, when f depends on the covariances, ∂f/∂Cov[yᵢ] (`n` matrices `out × out`).
#[derive(Debug, Clone, Copy)]
pub struct OutputAdjoint<'a> {
    /// ∂f/∂E[yᵢ], one column per input: `out × n`.
    pub mean: &'a DMatrix<f64>,
    /// ∂f/∂Cov[yᵢ], one `out × out` matrix per input; `None`: f does not depend on them.
    pub cov: Option<&'a [DMatrix<f64>]>,
}

impl<'a> OutputAdjoint<'a> {
    /// Adjoints of the means only (f does not depend on the covariances).
    pub fn of_mean(mean: &'a DMatrix<f64>) -> Self {
        Self { mean, cov: None }
    }

    /// Adjoints of the means and of the covariances.
    pub fn of_moments(mean: &'a DMatrix<f64>, cov: &'a [DMatrix<f64>]) -> Self {
        Self {
            mean,
            cov: Some(cov),
        }
    }
}

/// The input covariances as dense matrices (zero for deterministic inputs).
pub(crate) fn dense_covs(cov: &BatchCov, d: usize, n: usize) -> Vec<DMatrix<f64>> {
    match cov {
        BatchCov::Zero => vec![DMatrix::zeros(d, d); n],
        BatchCov::Diagonal(v) => v
            .column_iter()
            .map(|c| DMatrix::from_diagonal(&c.into_owned()))
            .collect(),
        BatchCov::Full(list) => list.iter().map(|s| (s + s.transpose()) * 0.5).collect(),
    }
}

/// Propagates N(μᵢ, Σᵢ) through `net` in a mode; `record` keeps a tape (with the
/// gradient mode for [`PropagationMode::Diagonal`]).
pub(crate) fn propagate(
    net: &Mlp,
    mode: PropagationMode,
    mu: &DMatrix<f64>,
    cov: &BatchCov,
    fns: SpecialFns,
    record: Option<GradientMode>,
) -> NetMoments {
    let (d, n) = mu.shape();
    match mode {
        PropagationMode::Diagonal => {
            let prop = net.propagate(mu, cov, fns, record);
            let cov = match &prop.last_var {
                Some(u) => net.output_covs(u),
                None => vec![DMatrix::zeros(net.output_dim(), net.output_dim()); n],
            };
            NetMoments {
                mean: prop.mean,
                cov,
                tape: prop.tape.map(NetTape::Diagonal),
            }
        }
        PropagationMode::Linearized | PropagationMode::LowRank => {
            let gate = if mode == PropagationMode::Linearized {
                Gate::Hard
            } else {
                Gate::Soft(fns)
            };
            let (mean, cov, tape) =
                tangent::propagate(net, gate, mu, dense_covs(cov, d, n), record.is_some());
            NetMoments {
                mean,
                cov,
                tape: tape.map(NetTape::Tangent),
            }
        }
        PropagationMode::FullCovariance => {
            let (mean, cov, tape) =
                full::propagate(net, mu, dense_covs(cov, d, n), fns, record.is_some());
            NetMoments {
                mean,
                cov,
                tape: tape.map(NetTape::Full),
            }
        }
    }
}

/// The reverse pass of a propagation: from the output moments' adjoints to those of the
/// input moments. The backends get the covariance adjoints symmetrised.
pub(crate) fn backward(
    net: &Mlp,
    tape: &NetTape,
    output: OutputAdjoint<'_>,
) -> Result<InputAdjoint, ModelError> {
    let sym: Option<Vec<DMatrix<f64>>> = output
        .cov
        .map(|list| list.iter().map(|g| (g + g.transpose()) * 0.5).collect());
    let output = OutputAdjoint {
        mean: output.mean,
        cov: sym.as_deref(),
    };
    match tape {
        NetTape::Diagonal(t) => net.vjp_moments(t, output),
        NetTape::Tangent(t) => Ok(tangent::backward(net, t, output)),
        NetTape::Full(t) => Ok(full::backward(net, t, output)),
    }
}

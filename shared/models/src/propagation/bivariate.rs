//! Bivariate normal integrals for the full-covariance propagation: the orthant
//! probability P(U > h, V > k) (Genz's BVND after Drezner & Wesolowsky, ~1e-15) and the
//! moments of a standardised pair over the quadrant where both rectifiers are open.

use std::f64::consts::{FRAC_1_SQRT_2, PI};

const INV_SQRT_2PI: f64 = 0.398_942_280_401_432_7;

/// Gauss–Legendre nodes (positive half) and weights, 6, 12 and 20 points.
const X6: [f64; 3] = [0.932469514203152, 0.6612093864662646, 0.23861918608319693];
const W6: [f64; 3] = [0.1713244923791705, 0.3607615730481386, 0.46791393457269104];
const X12: [f64; 6] = [
    0.9815606342467192,
    0.9041172563704748,
    0.7699026741943047,
    0.5873179542866175,
    0.3678314989981802,
    0.12523340851146894,
];
const W12: [f64; 6] = [
    0.047175336386511835,
    0.10693932599531857,
    0.16007832854334633,
    0.20316742672306584,
    0.23349253653835478,
    0.24914704581340288,
];
const X20: [f64; 10] = [
    0.9931285991850949,
    0.9639719272779138,
    0.912234428251326,
    0.8391169718222189,
    0.7463319064601508,
    0.636053680726515,
    0.5108670019508271,
    0.37370608871541955,
    0.22778585114164507,
    0.07652652113349734,
];
const W20: [f64; 10] = [
    0.017614007139152264,
    0.04060142980038705,
    0.06267204833410904,
    0.08327674157670474,
    0.10193011981724048,
    0.11819453196151831,
    0.1316886384491765,
    0.14209610931838215,
    0.14917298647260382,
    0.15275338713072598,
];

/// |ρ| is kept this far from 1 so that √(1 − ρ²) never vanishes (the moments are
/// continuous there; the error this makes is O(√(2·1e-12)) relative at worst).
const RHO_MAX: f64 = 1.0 - 1e-12;

/// Standard normal cdf (libm's erfc).
pub fn norm_cdf(x: f64) -> f64 {
    0.5 * libm::erfc(-x * FRAC_1_SQRT_2)
}

/// Standard normal density.
pub fn norm_pdf(x: f64) -> f64 {
    INV_SQRT_2PI * (-0.5 * x * x).exp()
}

/// P(U > h, V > k) for standard normals with correlation `r` ∈ [−1, 1].
pub fn orthant(h: f64, k: f64, r: f64) -> f64 {
    let (x, w): (&[f64], &[f64]) = if r.abs() < 0.3 {
        (&X6, &W6)
    } else if r.abs() < 0.75 {
        (&X12, &W12)
    } else {
        (&X20, &W20)
    };
    let p = if r.abs() < 0.925 {
        orthant_moderate(h, k, r, x, w)
    } else {
        orthant_strong(h, k, r, x, w)
    };
    p.clamp(0.0, 1.0)
}

/// |r| < 0.925: Plackett's integral over asin(r) by Gauss–Legendre.
fn orthant_moderate(h: f64, k: f64, r: f64, x: &[f64], w: &[f64]) -> f64 {
    let hk = h * k;
    let hs = (h * h + k * k) / 2.0;
    let asr = r.asin();
    let mut s = 0.0;
    for (xi, wi) in x.iter().zip(w) {
        for sign in [-1.0, 1.0] {
            let sn = (asr * (sign * xi + 1.0) / 2.0).sin();
            s += wi * ((sn * hk - hs) / (1.0 - sn * sn)).exp();
        }
    }
    s * asr / (4.0 * PI) + norm_cdf(-h) * norm_cdf(-k)
}

/// |r| ≥ 0.925: Drezner & Wesolowsky's expansion about |r| = 1 plus a correction
/// integral (Genz).
fn orthant_strong(h: f64, k: f64, r: f64, x: &[f64], w: &[f64]) -> f64 {
    let (k, hk) = if r < 0.0 { (-k, -h * k) } else { (k, h * k) };
    let mut bvn = 0.0;
    if r.abs() < 1.0 {
        let a2 = (1.0 - r) * (1.0 + r);
        let a = a2.sqrt();
        let bs = (h - k) * (h - k);
        let c = (4.0 - hk) / 8.0;
        let d = (12.0 - hk) / 16.0;
        let asr = -(bs / a2 + hk) / 2.0;
        if asr > -100.0 {
            bvn = a
                * asr.exp()
                * (1.0 - c * (bs - a2) * (1.0 - d * bs / 5.0) / 3.0 + c * d * a2 * a2 / 5.0);
        }
        if hk > -100.0 {
            let b = bs.sqrt();
            bvn -= (-hk / 2.0).exp()
                * (2.0 * PI).sqrt()
                * norm_cdf(-b / a)
                * b
                * (1.0 - c * bs * (1.0 - d * bs / 5.0) / 3.0);
        }
        let a = a / 2.0;
        for (xi, wi) in x.iter().zip(w) {
            for sign in [-1.0, 1.0] {
                let xs = (a * (sign * xi + 1.0)).powi(2);
                let rs = (1.0 - xs).sqrt();
                let asr = -(bs / xs + hk) / 2.0;
                if asr > -100.0 {
                    let sp = 1.0 + c * xs * (1.0 + d * xs);
                    let ep = (-hk * xs / (2.0 * (1.0 + rs) * (1.0 + rs))).exp() / rs;
                    bvn += a * wi * asr.exp() * (ep - sp);
                }
            }
        }
        bvn = -bvn / (2.0 * PI);
    }
    if r > 0.0 {
        bvn + norm_cdf(-h.max(k))
    } else {
        -bvn + (norm_cdf(-h) - norm_cdf(-k)).max(0.0)
    }
}

/// Moments of standard normals (U, V) with correlation ρ over the quadrant
/// {U > −a, V > −b}: p = P(quadrant), eu = E[U; ·], ev = E[V; ·], euv = E[UV; ·]
/// (Rosenbaum 1961).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuadrantMoments {
    /// P(U > −a, V > −b).
    pub p: f64,
    /// E[U; U > −a, V > −b] (the integral of U over the quadrant, not conditional).
    pub eu: f64,
    /// E[V; U > −a, V > −b].
    pub ev: f64,
    /// E[UV; U > −a, V > −b].
    pub euv: f64,
}

impl QuadrantMoments {
    /// E[(U + a)⁺(V + b)⁺].
    pub fn product(&self, a: f64, b: f64) -> f64 {
        self.euv + b * self.eu + a * self.ev + a * b * self.p
    }
}

/// E[(c + r·Z)⁺] for Z standard normal, r > 0.
fn rectified_mean(c: f64, r: f64) -> f64 {
    let z = c / r;
    c * norm_cdf(z) + r * norm_pdf(z)
}

/// E[(V + b)⁺ | U = −a] and E[(U + a)⁺ | V = −b] for the pair of [`quadrant_moments`].
pub fn conditional_rectified_means(a: f64, b: f64, rho: f64) -> (f64, f64) {
    let rho = rho.clamp(-RHO_MAX, RHO_MAX);
    let r = ((1.0 - rho) * (1.0 + rho)).sqrt();
    (
        rectified_mean(b - rho * a, r),
        rectified_mean(a - rho * b, r),
    )
}

/// [`QuadrantMoments`] for thresholds −a, −b and correlation `rho` (clamped to
/// ±(1 − 1e-12)).
pub fn quadrant_moments(a: f64, b: f64, rho: f64) -> QuadrantMoments {
    let rho = rho.clamp(-RHO_MAX, RHO_MAX);
    let (h, k) = (-a, -b);
    let r = ((1.0 - rho) * (1.0 + rho)).sqrt();
    let p = orthant(h, k, rho);
    let (ph, pk) = (norm_pdf(h), norm_pdf(k));
    // P(V > k | U = h) and P(U > h | V = k).
    let ck = norm_cdf((rho * h - k) / r);
    let ch = norm_cdf((rho * k - h) / r);
    // h² − 2ρhk + k² without the cancellation at ρ → 1, h ≈ k.
    let quad = ((h - k) * (h - k) + 2.0 * (1.0 - rho) * h * k) / (r * r);
    QuadrantMoments {
        p,
        eu: ph * ck + rho * pk * ch,
        ev: pk * ch + rho * ph * ck,
        euv: rho * p + rho * h * ph * ck + rho * k * pk * ch + r * (-0.5 * quad).exp() / (2.0 * PI),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// Simpson's rule of f over [lo, hi] with n (even) intervals.
    fn simpson(f: impl Fn(f64) -> f64, lo: f64, hi: f64, n: usize) -> f64 {
        let step = (hi - lo) / n as f64;
        let mut s = f(lo) + f(hi);
        for i in 1..n {
            s += f(lo + i as f64 * step) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        s * step / 3.0
    }

    /// The quadrant moments by a 1-D integral over U of the conditional law of V.
    fn oracle(a: f64, b: f64, rho: f64) -> [f64; 4] {
        let r = (1.0 - rho * rho).sqrt();
        let cond = |u: f64| {
            // V | U = u ~ N(ρu, r²) over V > −b: P, E[V; ·].
            let z = (rho * u + b) / r;
            (norm_cdf(z), rho * u * norm_cdf(z) + r * norm_pdf(z))
        };
        let lo = -a;
        let hi = lo.max(0.0) + 12.0;
        // Steps well below the width r of the conditional cdf's edge.
        let n = (((hi - lo) * 20.0 / r) as usize).max(20_000) / 2 * 2;
        [
            simpson(|u| norm_pdf(u) * cond(u).0, lo, hi, n),
            simpson(|u| norm_pdf(u) * u * cond(u).0, lo, hi, n),
            simpson(|u| norm_pdf(u) * cond(u).1, lo, hi, n),
            simpson(|u| norm_pdf(u) * u * cond(u).1, lo, hi, n),
        ]
    }

    #[test]
    fn gauss_legendre_weights_integrate_polynomials() {
        for (x, w) in [
            (&X6[..], &W6[..]),
            (&X12[..], &W12[..]),
            (&X20[..], &W20[..]),
        ] {
            let deg = 4 * x.len() - 2;
            let s: f64 = x
                .iter()
                .zip(w)
                .map(|(x, w)| 2.0 * w * x.powi(deg as i32))
                .sum();
            assert!((s - 2.0 / (deg as f64 + 1.0)).abs() < 1e-14, "{deg}: {s}");
        }
    }

    #[test]
    fn orthant_matches_closed_forms_and_integrals() {
        for rho in [-0.99, -0.93, -0.5, 0.0, 0.2, 0.6, 0.8, 0.95, 0.999] {
            let p = orthant(0.0, 0.0, rho);
            let want = 0.25 + rho.asin() / (2.0 * PI);
            assert!((p - want).abs() < 1e-14, "ρ {rho}: {p} vs {want}");
        }
        assert!((orthant(0.3, -1.2, 0.0) - norm_cdf(-0.3) * norm_cdf(1.2)).abs() < 1e-15);
        assert!((orthant(0.3, -1.2, 1.0) - norm_cdf(-0.3)).abs() < 1e-15);
        assert!((orthant(0.3, -1.2, -1.0) - (norm_cdf(-0.3) - norm_cdf(-1.2))).abs() < 1e-15);
        for (a, b) in [(0.5, -0.7), (-2.0, 1.5), (3.0, 2.5), (-0.1, -0.2)] {
            for rho in [-0.97, -0.6, -0.1, 0.4, 0.9, 0.97] {
                let p = orthant(-a, -b, rho);
                let o = oracle(a, b, rho)[0];
                assert!((p - o).abs() < 1e-10, "a {a} b {b} ρ {rho}: {p} vs {o}");
            }
        }
    }

    #[test]
    fn quadrant_moments_match_integrals() {
        for (a, b) in [
            (0.5, -0.7),
            (-2.0, 1.5),
            (3.0, 2.5),
            (-0.1, -0.2),
            (1.0, 1.0),
        ] {
            for rho in [-0.999, -0.97, -0.6, -0.1, 0.0, 0.4, 0.9, 0.97, 0.999_999] {
                let q = quadrant_moments(a, b, rho);
                let o = oracle(a, b, rho);
                for (name, got, want) in [("p", q.p, o[0]), ("eu", q.eu, o[1])]
                    .into_iter()
                    .chain([("ev", q.ev, o[2]), ("euv", q.euv, o[3])])
                {
                    assert!(
                        (got - want).abs() < 1e-8,
                        "a {a} b {b} ρ {rho} {name}: {got} vs {want}"
                    );
                }
            }
        }
    }
}

//! Special functions for the ReLU moment formulas: a branch-free `exp` and `erfc` that
//! the compiler can vectorise (erfc to ~1.2e-7 relative), the precise libm versions,
//! and the moments of ReLU(p) for p ~ N(m, s²) with their partial derivatives
//! (ARCHITECTURE.md, “Stochastic network”).
//!
//! The moment kernel runs over whole slices; on x86-64 with AVX2 it is dispatched at run
//! time to a copy compiled for AVX2 (the workspace builds for baseline x86-64).

#![allow(unsafe_code)]

use serde::{Deserialize, Serialize};

const LOG2E: f64 = std::f64::consts::LOG2_E;
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
/// 1.5·2^52: adding it rounds to an integer held in the low mantissa bits.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
const INV_SQRT_2PI: f64 = 0.398_942_280_401_432_7;
const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// Which implementation of exp/erfc the moment formulas use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum SpecialFns {
    /// Vectorisable approximations: exp to ~1e-15, erfc to ~1.2e-7 relative.
    #[default]
    Fast,
    /// libm's erfc and std's exp (~1e-16), scalar.
    Precise,
}

/// exp(x) without branches or calls, ~2 ulp for x in [-708, 709]; 0 below -708,
/// +inf above 709.78.
#[inline(always)]
pub fn fast_exp(x: f64) -> f64 {
    let xc = x.clamp(-708.0, 709.0);
    let t = xc * LOG2E + ROUND_MAGIC;
    let kf = t - ROUND_MAGIC;
    let k = (t.to_bits() as i64).wrapping_sub(ROUND_MAGIC.to_bits() as i64);
    let r = (xc - kf * LN2_HI) - kf * LN2_LO;
    // Taylor series to degree 12 on |r| <= ln2/2 (error < 2e-16).
    let mut p = 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let scale = f64::from_bits((k.wrapping_add(1023) as u64) << 52);
    let y = p * scale;
    let y = if x < -708.0 { 0.0 } else { y };
    if x > 709.78 { f64::INFINITY } else { y }
}

/// Numerical Recipes' `erfcc` polynomial in t = 1/(1 + |x|/2), highest degree first.
const ERFCC: [f64; 10] = [
    0.170_872_77,
    -0.822_152_23,
    1.488_515_87,
    -1.135_203_98,
    0.278_868_07,
    -0.186_288_06,
    0.096_784_18,
    0.374_091_96,
    1.000_023_68,
    -1.265_512_23,
];

/// erfc(|x|)/2 style tail helper: returns `(tail, e)` where tail = Φ(−|α|) for
/// α = x·√2 — i.e. ½·erfc(|x|) — computed with the Numerical Recipes `erfcc` rational
/// form (fractional error < 1.2e-7).
#[inline(always)]
fn half_erfc_abs(z: f64) -> f64 {
    let z = z.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = ERFCC[1..].iter().fold(ERFCC[0], |p, &c| p * t + c);
    0.5 * t * fast_exp(-z * z + p)
}

/// erfc(x), vectorisable, fractional error < 1.2e-7 for all x.
#[inline(always)]
pub fn fast_erfc(x: f64) -> f64 {
    let h = 2.0 * half_erfc_abs(x);
    if x >= 0.0 { h } else { 2.0 - h }
}

/// Standard normal cdf Φ(a) = ½·erfc(−a/√2) with the fast erfc.
#[inline(always)]
pub fn fast_norm_cdf(a: f64) -> f64 {
    0.5 * fast_erfc(-a * FRAC_1_SQRT_2)
}

/// Moments of r = ReLU(p), p ~ N(m, v), and their partial derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReluMoments {
    /// `E[r]`.
    pub mean: f64,
    /// `Var[r]`.
    pub var: f64,
    /// `∂E[r]/∂m = Φ(α)`.
    pub dmean_dm: f64,
    /// `∂E[r]/∂v = φ(α)/(2s)` (0 when v = 0: then v cannot move with the mean).
    pub dmean_dv: f64,
    /// `∂Var[r]/∂m = 2·E[r]·(1 − Φ)`.
    pub dvar_dm: f64,
    /// `∂Var[r]/∂v = Φ − E[r]·φ/s`.
    pub dvar_dv: f64,
}

/// The moment formulas given the tail probability of |α| and the density.
#[inline(always)]
fn moments_from(m: f64, v: f64, s: f64, alpha: f64, tail: f64, pdf: f64) -> ReluMoments {
    // Φ and Q = 1 − Φ, each computed without cancellation.
    let (cdf, q) = if alpha >= 0.0 {
        (1.0 - tail, tail)
    } else {
        (tail, 1.0 - tail)
    };
    let spdf = s * pdf;
    let mean = (m * cdf + spdf).max(0.0);
    let var = s * s * cdf - spdf * spdf + m * m * cdf * q + m * spdf * (1.0 - 2.0 * cdf);
    let var = var.max(0.0);
    let inv_s = if v > 0.0 { 1.0 / s } else { 0.0 };
    let pdf_over_s = pdf * inv_s;
    ReluMoments {
        mean,
        var,
        dmean_dm: cdf,
        dmean_dv: 0.5 * pdf_over_s,
        dvar_dm: 2.0 * mean * q,
        dvar_dv: cdf - mean * pdf_over_s,
    }
}

/// α of a ReLU input N(m, v): `ratio` (= m/s, used where v > 0) or, at v = 0, ±∞ (0 at
/// m = 0), which the moment formulas turn into the limits (max(0, m), 0).
#[inline(always)]
fn relu_alpha(m: f64, v: f64, ratio: f64) -> f64 {
    if v > 0.0 {
        ratio
    } else if m > 0.0 {
        f64::INFINITY
    } else if m < 0.0 {
        f64::NEG_INFINITY
    } else {
        0.0
    }
}

/// ReLU moments with the fast special functions.
#[inline(always)]
pub fn relu_moments_fast(m: f64, v: f64) -> ReluMoments {
    let v = v.max(0.0);
    let s = v.sqrt();
    let s_safe = s.max(1e-300);
    let alpha = relu_alpha(m, v, m / s_safe);
    let a2 = alpha * alpha;
    let pdf = INV_SQRT_2PI * fast_exp(-0.5 * a2);
    let tail = half_erfc_abs(alpha * FRAC_1_SQRT_2);
    moments_from(m, v, s, alpha, tail, pdf)
}

/// exp(x) in f32 for the f32 prediction path, branch-free: Cody-Waite reduction and a
/// degree-7 Taylor polynomial on |r| ≤ ln2/2 (truncation < 6e-9, below f32's rounding);
/// 0 below -87, +inf above 88.7.
#[inline(always)]
fn fast_exp_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5·2^23
    let xc = x.clamp(-87.0, 88.0);
    let t = xc * std::f32::consts::LOG2_E + MAGIC;
    let kf = t - MAGIC;
    let k = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let r = (xc - kf * 0.693_359_4) - kf * -2.121_944_4e-4;
    let mut p = 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let scale = f32::from_bits((k.wrapping_add(127) as u32) << 23);
    let y = p * scale;
    let y = if x < -87.0 { 0.0 } else { y };
    if x > 88.7 { f32::INFINITY } else { y }
}

/// [`half_erfc_abs`] in f32 (the same rational form; fractional error ≈ 2e-7).
#[inline(always)]
fn half_erfc_abs_f32(z: f32) -> f32 {
    let z = z.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = ERFCC[1..]
        .iter()
        .fold(ERFCC[0] as f32, |p, &c| p * t + c as f32);
    0.5 * t * fast_exp_f32(-z * z + p)
}

/// ReLU moments of the f32 prediction path: [`relu_moments_fast`] with the density and
/// the tail probability (exp and erfc) taken in f32, the rest in f64 (relative error of
/// Φ ≈ 2e-7 instead of 1.2e-7).
#[inline(always)]
pub fn relu_moments_fast_f32(m: f64, v: f64) -> ReluMoments {
    let v = v.max(0.0);
    let s = v.sqrt();
    let s_safe = s.max(1e-300);
    let alpha = relu_alpha(m, v, m / s_safe);
    let a = alpha as f32;
    let pdf = INV_SQRT_2PI * f64::from(fast_exp_f32(-0.5 * a * a));
    let tail = f64::from(half_erfc_abs_f32(a * std::f32::consts::FRAC_1_SQRT_2));
    moments_from(m, v, s, alpha, tail, pdf)
}

/// ReLU moments with libm's erfc and std's exp.
pub fn relu_moments_precise(m: f64, v: f64) -> ReluMoments {
    let v = v.max(0.0);
    let s = v.sqrt();
    let alpha = relu_alpha(m, v, m / s);
    let pdf = if alpha.is_finite() {
        INV_SQRT_2PI * (-0.5 * alpha * alpha).exp()
    } else {
        0.0
    };
    let tail = 0.5 * libm::erfc(alpha.abs() * FRAC_1_SQRT_2);
    moments_from(m, v, s, alpha, tail, pdf)
}

/// Output slices of the moment kernel; all have the length of the inputs.
#[derive(Debug)]
pub struct MomentOut<'a> {
    /// Receives E[ReLU(p)] per input ([`ReluMoments::mean`]).
    pub mean: &'a mut [f64],
    /// Receives Var[ReLU(p)] per input ([`ReluMoments::var`]).
    pub var: &'a mut [f64],
    /// The four partial derivatives, in the order `dmean_dm`, `dmean_dv`, `dvar_dm`,
    /// `dvar_dv` of [`ReluMoments`], or `None` when no tape is wanted.
    pub derivs: Option<[&'a mut [f64]; 4]>,
}

/// The slice kernel of one scalar moment function, expanded in place (a generic
/// function taking the moment function was not inlined into the target-feature copies,
/// and ran 2.5× slower).
macro_rules! moment_kernel {
    ($moments:ident, $m:expr, $v:expr, $out:expr) => {{
        let (m, v, out): (&[f64], &[f64], &mut MomentOut<'_>) = ($m, $v, $out);
        let n = m.len();
        let (mean, var) = (&mut out.mean[..n], &mut out.var[..n]);
        let v = &v[..n];
        match &mut out.derivs {
            Some([a, b, c, d]) => {
                let (a, b, c, d) = (&mut a[..n], &mut b[..n], &mut c[..n], &mut d[..n]);
                for i in 0..n {
                    let r = $moments(m[i], v[i]);
                    mean[i] = r.mean;
                    var[i] = r.var;
                    a[i] = r.dmean_dm;
                    b[i] = r.dmean_dv;
                    c[i] = r.dvar_dm;
                    d[i] = r.dvar_dv;
                }
            }
            None => {
                for i in 0..n {
                    let r = $moments(m[i], v[i]);
                    mean[i] = r.mean;
                    var[i] = r.var;
                }
            }
        }
    }};
}

#[inline(always)]
fn kernel_generic(m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
    moment_kernel!(relu_moments_fast, m, v, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn kernel_avx2(m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
    kernel_generic(m, v, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn kernel_f32_avx2(m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
    moment_kernel!(relu_moments_fast_f32, m, v, out)
}

// No FMA contraction happens without explicit `mul_add`, so this gives the same bits as
// the scalar formula, eight lanes at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f")]
fn kernel_avx512(m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
    kernel_generic(m, v, out)
}

/// Elementwise ReLU moments over slices (`m` pre-activation means, `v` variances).
pub fn relu_moments_slice(which: SpecialFns, m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
    assert_eq!(m.len(), v.len(), "relu_moments_slice: length mismatch");
    assert!(out.mean.len() >= m.len() && out.var.len() >= m.len());
    match which {
        SpecialFns::Precise => {
            for i in 0..m.len() {
                let r = relu_moments_precise(m[i], v[i]);
                out.mean[i] = r.mean;
                out.var[i] = r.var;
                if let Some([a, b, c, d]) = &mut out.derivs {
                    a[i] = r.dmean_dm;
                    b[i] = r.dmean_dv;
                    c[i] = r.dvar_dm;
                    d[i] = r.dvar_dv;
                }
            }
        }
        SpecialFns::Fast => {
            #[cfg(target_arch = "x86_64")]
            {
                if crate::simd::level() == crate::simd::Level::Avx512 {
                    // SAFETY: AVX-512F and AVX2 were detected on this CPU.
                    unsafe { kernel_avx512(m, v, out) };
                    return;
                }
                if crate::simd::level() == crate::simd::Level::Avx2 {
                    // SAFETY: the CPU supports AVX2 (checked just above), which is the
                    // only requirement of the target-feature function.
                    unsafe { kernel_avx2(m, v, out) };
                    return;
                }
            }
            kernel_generic(m, v, out)
        }
    }
}

/// [`relu_moments_slice`] of the f32 prediction path ([`relu_moments_fast_f32`] per
/// element).
pub fn relu_moments_slice_f32(m: &[f64], v: &[f64], out: &mut MomentOut<'_>) {
    assert_eq!(m.len(), v.len(), "relu_moments_slice_f32: length mismatch");
    assert!(out.mean.len() >= m.len() && out.var.len() >= m.len());
    #[cfg(target_arch = "x86_64")]
    if crate::simd::level() != crate::simd::Level::Base {
        // SAFETY: AVX2 and FMA were detected on this CPU (every level above Base has them).
        unsafe { kernel_f32_avx2(m, v, out) };
        return;
    }
    moment_kernel!(relu_moments_fast_f32, m, v, out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};
    use rand_distr::StandardNormal;

    #[test]
    fn fast_exp_matches_std() {
        let mut worst = 0.0f64;
        let mut x = -708.0;
        while x < 709.0 {
            let rel = (fast_exp(x) - x.exp()).abs() / x.exp();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 1e-15, "fast_exp worst relative error {worst:e}");
        assert_eq!(fast_exp(-800.0), 0.0);
        assert_eq!(fast_exp(f64::NEG_INFINITY), 0.0);
        assert!(fast_exp(800.0).is_infinite());
    }

    #[test]
    fn fast_erfc_accuracy_vs_libm() {
        let mut worst = 0.0f64;
        let mut x = -6.0;
        // erfc(27) ≈ 5e-319 is at the edge of the subnormals; stop at 26.
        while x < 26.0 {
            let r = libm::erfc(x);
            let rel = (fast_erfc(x) - r).abs() / r;
            worst = worst.max(rel);
            x += 0.001;
        }
        println!("fast_erfc worst relative error on [-6, 26]: {worst:e}");
        assert!(worst < 1.3e-7, "fast_erfc worst relative error {worst:e}");
        // Cdf at the far tails: exact limits.
        assert_eq!(fast_norm_cdf(f64::INFINITY), 1.0);
        assert_eq!(fast_norm_cdf(f64::NEG_INFINITY), 0.0);
    }

    /// Monte Carlo moments of ReLU(m + s z) from shared standard normal draws, with the
    /// standard errors of the two estimates.
    fn mc_moments(z: &[f64], m: f64, s: f64) -> (f64, f64, f64, f64) {
        let n = z.len() as f64;
        let mut sum = 0.0;
        for &zi in z {
            sum += (m + s * zi).max(0.0);
        }
        let mean = sum / n;
        let (mut c2, mut c4) = (0.0, 0.0);
        for &zi in z {
            let d = (m + s * zi).max(0.0) - mean;
            let d2 = d * d;
            c2 += d2;
            c4 += d2 * d2;
        }
        let var = c2 / (n - 1.0);
        let mu4 = c4 / n;
        let se_mean = (var / n).sqrt();
        let se_var = ((mu4 - var * var).max(0.0) / n).sqrt();
        (mean, var, se_mean, se_var)
    }

    #[test]
    fn relu_moments_vs_monte_carlo() {
        const N: usize = 1_000_000;
        let mut rng = StdRng::seed_from_u64(11);
        let z: Vec<f64> = (0..N).map(|_| rng.sample(StandardNormal)).collect();
        let alphas = [
            -8.0, -6.0, -4.0, -3.0, -2.0, -1.0, -0.5, -0.1, 0.0, 0.1, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0,
            8.0,
        ];
        let scales = [1e-8, 1e-4, 1e-2, 1.0, 30.0];
        for &s in &scales {
            for &a in &alphas {
                let m = a * s;
                let (mc_mean, mc_var, se_m, se_v) = mc_moments(&z, m, s);
                for (name, r) in [
                    ("fast", relu_moments_fast(m, s * s)),
                    ("fast_f32", relu_moments_fast_f32(m, s * s)),
                    ("precise", relu_moments_precise(m, s * s)),
                ] {
                    // 5 standard errors, plus a floor far below any formula error
                    // (a dropped term is O(s²·φ(α)), thousands of SE here).
                    let tol_m = 5.0 * se_m + 1e-9 * s;
                    let tol_v = 5.0 * se_v + 1e-9 * s * s;
                    assert!(
                        (r.mean - mc_mean).abs() <= tol_m,
                        "{name} mean m={m} s={s}: {} vs MC {mc_mean} (tol {tol_m:e})",
                        r.mean
                    );
                    assert!(
                        (r.var - mc_var).abs() <= tol_v,
                        "{name} var m={m} s={s}: {} vs MC {mc_var} (tol {tol_v:e})",
                        r.var
                    );
                }
            }
        }
    }

    /// Quadrature oracle: composite Simpson over z in [max(-α, -14), 14] of the first and
    /// central second moment, accurate to ~1e-13 relative.
    fn quad_moments(m: f64, s: f64) -> (f64, f64) {
        let a = m / s;
        let lo = (-a).max(-14.0);
        let hi = 14.0f64.max(lo + 1.0);
        // Composite Simpson of Σ term(w, r, p) over the grid: weight w, r = max(0, α + z),
        // p = φ(z).
        let simpson = |term: &dyn Fn(f64, f64, f64) -> f64| {
            let n = 200_000;
            let h = (hi - lo) / n as f64;
            let mut sum = 0.0;
            for i in 0..=n {
                let z = lo + h * i as f64;
                let w = if i == 0 || i == n {
                    1.0
                } else if i % 2 == 1 {
                    4.0
                } else {
                    2.0
                };
                let r = (a + z).max(0.0);
                let p = (-0.5 * z * z).exp() * INV_SQRT_2PI;
                sum += term(w, r, p);
            }
            sum * (h / 3.0)
        };
        let e1 = simpson(&|w, r, p| w * r * p);
        // Central second moment about the mean, in units of s.
        let c2 = simpson(&|w, r, p| w * (r - e1) * (r - e1) * p);
        // Mass below the kink contributes (0 − e1)² Φ(−α).
        let below = 0.5 * libm::erfc(a * FRAC_1_SQRT_2);
        let c2 = c2 + e1 * e1 * below;
        (e1 * s, c2 * s * s)
    }

    #[test]
    fn relu_moments_vs_quadrature_tight() {
        for &a in &[-5.0, -3.0, -2.0, -1.0, -0.3, 0.0, 0.4, 1.0, 2.5, 5.0] {
            let s = 0.7;
            let m = a * s;
            let (qm, qv) = quad_moments(m, s);
            let p = relu_moments_precise(m, s * s);
            assert!((p.mean - qm).abs() <= 1e-10 * s, "precise mean a={a}");
            assert!((p.var - qv).abs() <= 1e-10 * s * s, "precise var a={a}");
            // erfc's 1.2e-7 relative error (2e-7 with f32 exp/erfc), amplified by the
            // cancellation in the far left tail (values there are ~s·φ(α)/α², so bounded
            // in absolute terms).
            for (f, what, rel) in [
                (relu_moments_fast(m, s * s), "fast", 1.0),
                (relu_moments_fast_f32(m, s * s), "fast_f32", 2.0),
            ] {
                assert!(
                    (f.mean - qm).abs() <= rel * 3e-7 * s * (qm / s).max(0.05),
                    "{what} mean a={a}"
                );
                assert!(
                    (f.var - qv).abs() <= rel * 1e-6 * s * s * (qv / (s * s)).max(0.05),
                    "{what} var a={a}"
                );
            }
        }
    }

    #[test]
    fn relu_moment_limits() {
        for f in [
            relu_moments_fast,
            relu_moments_fast_f32,
            relu_moments_precise,
        ] {
            let r = f(2.5, 0.0);
            assert_eq!(
                (r.mean, r.var, r.dmean_dm, r.dmean_dv),
                (2.5, 0.0, 1.0, 0.0)
            );
            let r = f(-2.5, 0.0);
            assert_eq!((r.mean, r.var, r.dmean_dm), (0.0, 0.0, 0.0));
            let r = f(0.0, 0.0);
            assert_eq!((r.mean, r.var), (0.0, 0.0));
            assert!((r.dmean_dm - 0.5).abs() < 1e-7);
            // s = 1e-8 (v = 1e-16): α = ±1e8.
            let r = f(1.0, 1e-16);
            assert!((r.mean - 1.0).abs() < 1e-15 && (r.var - 1e-16).abs() < 1e-20);
            let r = f(-1.0, 1e-16);
            assert!(r.mean == 0.0 && r.var == 0.0);
            // m = 0, tiny s: mean = s/√(2π), var = s²(1/2 − 1/(2π)).
            let s = 1e-8;
            let r = f(0.0, s * s);
            assert!((r.mean - s * INV_SQRT_2PI).abs() < 1e-7 * s * INV_SQRT_2PI);
            let want = s * s * (0.5 - 0.5 / std::f64::consts::PI);
            assert!((r.var - want).abs() < 1e-6 * want);
            assert!(r.mean.is_finite() && r.dmean_dv.is_finite());
        }
    }

    #[test]
    fn relu_derivatives_vs_finite_differences() {
        for &(m, v) in &[(0.3, 0.5), (-1.2, 0.4), (2.0, 0.1), (0.0, 1.0), (-0.2, 3.0)] {
            let r = relu_moments_precise(m, v);
            let h = 1e-6;
            let fm = |dm: f64, dv: f64| relu_moments_precise(m + dm, v + dv);
            let (p, q) = (fm(h, 0.0), fm(-h, 0.0));
            let d_mean_dm = (p.mean - q.mean) / (2.0 * h);
            let d_var_dm = (p.var - q.var) / (2.0 * h);
            let (p, q) = (fm(0.0, h), fm(0.0, -h));
            let d_mean_dv = (p.mean - q.mean) / (2.0 * h);
            let d_var_dv = (p.var - q.var) / (2.0 * h);
            for (a, b, what) in [
                (r.dmean_dm, d_mean_dm, "dmean/dm"),
                (r.dmean_dv, d_mean_dv, "dmean/dv"),
                (r.dvar_dm, d_var_dm, "dvar/dm"),
                (r.dvar_dv, d_var_dv, "dvar/dv"),
            ] {
                assert!(
                    (a - b).abs() < 1e-7 * (1.0 + b.abs()),
                    "{what} at ({m},{v}): {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn slice_kernel_matches_scalar() {
        let m: Vec<f64> = (0..37).map(|i| (i as f64 - 18.0) * 0.31).collect();
        let v: Vec<f64> = (0..37)
            .map(|i| if i % 5 == 0 { 0.0 } else { 0.01 * i as f64 })
            .collect();
        let mut bufs = vec![vec![0.0; 37]; 6];
        let [a, b, c, d, e, f] = &mut bufs[..] else {
            unreachable!()
        };
        let mut out = MomentOut {
            mean: a,
            var: b,
            derivs: Some([c, d, e, f]),
        };
        relu_moments_slice(SpecialFns::Fast, &m, &v, &mut out);
        for i in 0..37 {
            let r = relu_moments_fast(m[i], v[i]);
            assert_eq!(bufs[0][i], r.mean);
            assert_eq!(bufs[5][i], r.dvar_dv);
        }
    }
}

//! Run-time dispatch to code compiled for AVX-512 or AVX2+FMA (the workspace builds for
//! baseline x86-64). A closure given to [`dispatch`] is inlined into a function with the
//! wider target features, so its loops are vectorised for them.

#![allow(unsafe_code)]

use std::sync::atomic::{AtomicU8, Ordering};

/// Instruction set level available on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// AVX-512F with AVX2 and FMA.
    Avx512,
    /// AVX2 and FMA.
    Avx2,
    /// Neither (or not x86-64).
    Base,
}

static LEVEL: AtomicU8 = AtomicU8::new(0);

/// The detected level (cached).
#[inline]
pub fn level() -> Level {
    match LEVEL.load(Ordering::Relaxed) {
        1 => Level::Avx512,
        2 => Level::Avx2,
        3 => Level::Base,
        _ => {
            let l = detect();
            LEVEL.store(
                match l {
                    Level::Avx512 => 1,
                    Level::Avx2 => 2,
                    Level::Base => 3,
                },
                Ordering::Relaxed,
            );
            l
        }
    }
}

fn detect() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        // TASKLEVEL_NO_SIMD=1 forces the portable path, TASKLEVEL_SIMD=avx2 the AVX2 one
        // (to test them on an AVX-512 machine).
        if std::env::var_os("TASKLEVEL_NO_SIMD").is_some() {
            return Level::Base;
        }
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        if avx2 && std::env::var("TASKLEVEL_SIMD").is_ok_and(|v| v == "avx2") {
            return Level::Avx2;
        }
        if avx2 && std::is_x86_feature_detected!("avx512f") {
            return Level::Avx512;
        }
        if avx2 {
            return Level::Avx2;
        }
    }
    Level::Base
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f")]
fn run_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Runs `f` compiled for the widest available instruction set.
#[inline(always)]
pub fn dispatch<R>(f: impl FnOnce(Level) -> R) -> R {
    let l = level();
    #[cfg(target_arch = "x86_64")]
    {
        match l {
            // SAFETY: the features these functions enable were detected on this CPU.
            Level::Avx512 => return unsafe { run_avx512(|| f(l)) },
            Level::Avx2 => return unsafe { run_avx2(|| f(l)) },
            Level::Base => {}
        }
    }
    f(l)
}

/// Optimiser states below this magnitude are set to zero. A parameter whose gradient
/// stays zero (a dead ReLU unit) has its moving averages decay by ρ or β₁ every step;
/// after a few thousand steps they reach the subnormal range, where every multiply costs
/// ~100 cycles: the Adam preset's retrains at 30–60 samples measured 3.5× slower per
/// update. States this small change nothing else: they enter the update only through
/// `s + ε` (AdaDelta, ε ≥ 1e-300 ≫ this) or `step·m/(√v + ε̂)` (< 1e-280, far below
/// the ulp of any parameter), so the parameters stay bit-identical in practice.
pub const STATE_FLUSH: f64 = 1e-290;

#[inline(always)]
fn flush(x: f64) -> f64 {
    if x.abs() < STATE_FLUSH { 0.0 } else { x }
}

/// AdaDelta update of one tensor (s1: `E[g²]`, s2: `E[Δx²]`). With AVX-512 the square roots
/// use `vrsqrt14pd` plus one Newton step (relative error < 1e-8), else exact.
pub fn adadelta(p: &mut [f64], g: &[f64], s1: &mut [f64], s2: &mut [f64], rho: f64, eps: f64) {
    let n = p.len().min(g.len()).min(s1.len()).min(s2.len());
    let (p, g, s1, s2) = (&mut p[..n], &g[..n], &mut s1[..n], &mut s2[..n]);
    #[cfg(target_arch = "x86_64")]
    {
        if level() == Level::Avx512 {
            // SAFETY: AVX-512F was detected on this CPU.
            unsafe { x86::adadelta_avx512(p, g, s1, s2, rho, eps) };
            return;
        }
    }
    adadelta_scalar(p, g, s1, s2, rho, eps, 0);
}

/// Reference AdaDelta from element `from` on.
pub fn adadelta_scalar(
    p: &mut [f64],
    g: &[f64],
    s1: &mut [f64],
    s2: &mut [f64],
    rho: f64,
    eps: f64,
    from: usize,
) {
    for i in from..p.len() {
        let gi = g[i];
        let msg = flush(rho * s1[i] + (1.0 - rho) * gi * gi);
        s1[i] = msg;
        let dx = ((s2[i] + eps) / (msg + eps)).sqrt() * gi;
        s2[i] = flush(rho * s2[i] + (1.0 - rho) * dx * dx);
        p[i] -= dx;
    }
}

/// Adam update of one tensor given the bias-corrected step and ε̂.
#[allow(clippy::too_many_arguments)]
pub fn adam(
    p: &mut [f64],
    g: &[f64],
    s1: &mut [f64],
    s2: &mut [f64],
    b1: f64,
    b2: f64,
    step: f64,
    eps_hat: f64,
) {
    let n = p.len().min(g.len()).min(s1.len()).min(s2.len());
    let (p, g, s1, s2) = (&mut p[..n], &g[..n], &mut s1[..n], &mut s2[..n]);
    #[cfg(target_arch = "x86_64")]
    {
        if level() == Level::Avx512 {
            // SAFETY: AVX-512F was detected on this CPU.
            unsafe { x86::adam_avx512(p, g, s1, s2, b1, b2, step, eps_hat) };
            return;
        }
        if level() == Level::Avx2 {
            // SAFETY: AVX2 and FMA were detected on this CPU.
            unsafe { x86::adam_avx2(p, g, s1, s2, b1, b2, step, eps_hat) };
            return;
        }
    }
    adam_scalar(p, g, s1, s2, b1, b2, step, eps_hat);
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn adam_scalar(
    p: &mut [f64],
    g: &[f64],
    s1: &mut [f64],
    s2: &mut [f64],
    b1: f64,
    b2: f64,
    step: f64,
    eps_hat: f64,
) {
    for i in 0..p.len() {
        let gi = g[i];
        s1[i] = flush(b1 * s1[i] + (1.0 - b1) * gi);
        s2[i] = flush(b2 * s2[i] + (1.0 - b2) * gi * gi);
        p[i] -= step * s1[i] / (s2[i].sqrt() + eps_hat);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// Lanes with |x| < [`STATE_FLUSH`](super::STATE_FLUSH) set to zero.
    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    fn flush(x: __m512d) -> __m512d {
        let keep =
            _mm512_cmp_pd_mask::<_CMP_GE_OQ>(_mm512_abs_pd(x), _mm512_set1_pd(super::STATE_FLUSH));
        _mm512_maskz_mov_pd(keep, x)
    }

    #[target_feature(enable = "avx2,fma,avx512f")]
    pub(super) fn adadelta_avx512(
        p: &mut [f64],
        g: &[f64],
        s1: &mut [f64],
        s2: &mut [f64],
        rho: f64,
        eps: f64,
    ) {
        let n = p.len();
        assert!(g.len() >= n && s1.len() >= n && s2.len() >= n);
        let full = n / 8 * 8;
        let (vr, v1r, ve) = (
            _mm512_set1_pd(rho),
            _mm512_set1_pd(1.0 - rho),
            _mm512_set1_pd(eps),
        );
        let (half, three_half) = (_mm512_set1_pd(0.5), _mm512_set1_pd(1.5));
        // 1/√x with one Newton step: y·(1.5 − 0.5·x·y²).
        let rsqrt = |x: __m512d| {
            let y = _mm512_rsqrt14_pd(x);
            let xy2 = _mm512_mul_pd(_mm512_mul_pd(x, y), y);
            _mm512_mul_pd(y, _mm512_fnmadd_pd(half, xy2, three_half))
        };
        let mut i = 0;
        while i < full {
            // SAFETY: i + 8 ≤ n ≤ every slice's length (asserted above).
            unsafe {
                let gi = _mm512_loadu_pd(g.as_ptr().add(i));
                let a = _mm512_loadu_pd(s1.as_ptr().add(i));
                let b = _mm512_loadu_pd(s2.as_ptr().add(i));
                let msg = flush(_mm512_fmadd_pd(
                    vr,
                    a,
                    _mm512_mul_pd(v1r, _mm512_mul_pd(gi, gi)),
                ));
                _mm512_storeu_pd(s1.as_mut_ptr().add(i), msg);
                let num = _mm512_add_pd(b, ve);
                let dx = _mm512_mul_pd(
                    _mm512_mul_pd(num, rsqrt(num)),
                    _mm512_mul_pd(rsqrt(_mm512_add_pd(msg, ve)), gi),
                );
                let nb = flush(_mm512_fmadd_pd(
                    vr,
                    b,
                    _mm512_mul_pd(v1r, _mm512_mul_pd(dx, dx)),
                ));
                _mm512_storeu_pd(s2.as_mut_ptr().add(i), nb);
                let pi = _mm512_loadu_pd(p.as_ptr().add(i));
                _mm512_storeu_pd(p.as_mut_ptr().add(i), _mm512_sub_pd(pi, dx));
            }
            i += 8;
        }
        super::adadelta_scalar(p, g, s1, s2, rho, eps, full);
    }

    /// Adam with √v = v·rsqrt(v) and 1/(√v + ε̂) by `vrcp14pd`, each with one Newton step
    /// (relative error < 1e-8).
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn adam_avx512(
        p: &mut [f64],
        g: &[f64],
        s1: &mut [f64],
        s2: &mut [f64],
        b1: f64,
        b2: f64,
        step: f64,
        eps_hat: f64,
    ) {
        let n = p.len();
        assert!(g.len() >= n && s1.len() >= n && s2.len() >= n);
        let full = n / 8 * 8;
        let (vb1, v1b1, vb2, v1b2) = (
            _mm512_set1_pd(b1),
            _mm512_set1_pd(1.0 - b1),
            _mm512_set1_pd(b2),
            _mm512_set1_pd(1.0 - b2),
        );
        let (vstep, veps, tiny) = (
            _mm512_set1_pd(step),
            _mm512_set1_pd(eps_hat),
            _mm512_set1_pd(1e-300),
        );
        let (half, three_half, two) = (
            _mm512_set1_pd(0.5),
            _mm512_set1_pd(1.5),
            _mm512_set1_pd(2.0),
        );
        let mut i = 0;
        while i < full {
            // SAFETY: i + 8 ≤ n ≤ every slice's length (asserted above).
            unsafe {
                let gi = _mm512_loadu_pd(g.as_ptr().add(i));
                let m = flush(_mm512_fmadd_pd(
                    vb1,
                    _mm512_loadu_pd(s1.as_ptr().add(i)),
                    _mm512_mul_pd(v1b1, gi),
                ));
                let v = flush(_mm512_fmadd_pd(
                    vb2,
                    _mm512_loadu_pd(s2.as_ptr().add(i)),
                    _mm512_mul_pd(v1b2, _mm512_mul_pd(gi, gi)),
                ));
                _mm512_storeu_pd(s1.as_mut_ptr().add(i), m);
                _mm512_storeu_pd(s2.as_mut_ptr().add(i), v);
                let vs = _mm512_max_pd(v, tiny);
                let y = _mm512_rsqrt14_pd(vs);
                let y = _mm512_mul_pd(
                    y,
                    _mm512_fnmadd_pd(half, _mm512_mul_pd(_mm512_mul_pd(vs, y), y), three_half),
                );
                let den = _mm512_add_pd(_mm512_mul_pd(vs, y), veps);
                let r = _mm512_rcp14_pd(den);
                let r = _mm512_mul_pd(r, _mm512_fnmadd_pd(den, r, two));
                let pi = _mm512_loadu_pd(p.as_ptr().add(i));
                _mm512_storeu_pd(
                    p.as_mut_ptr().add(i),
                    _mm512_fnmadd_pd(_mm512_mul_pd(vstep, m), r, pi),
                );
            }
            i += 8;
        }
        super::adam_scalar(
            &mut p[full..],
            &g[full..n],
            &mut s1[full..n],
            &mut s2[full..n],
            b1,
            b2,
            step,
            eps_hat,
        );
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn adam_avx2(
        p: &mut [f64],
        g: &[f64],
        s1: &mut [f64],
        s2: &mut [f64],
        b1: f64,
        b2: f64,
        step: f64,
        eps_hat: f64,
    ) {
        super::adam_scalar(p, g, s1, s2, b1, b2, step, eps_hat)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn vector_optimisers_match_the_scalar_reference() {
        let n = 1003;
        let g: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.37).sin() * 0.1).collect();
        let mk = || {
            let p: Vec<f64> = (0..n).map(|i| (i as f64 * 0.01).cos()).collect();
            let s1: Vec<f64> = (0..n).map(|i| 1e-4 * (i % 7) as f64).collect();
            let s2: Vec<f64> = (0..n).map(|i| 1e-5 * (i % 5) as f64).collect();
            (p, s1, s2)
        };
        let (mut p, mut s1, mut s2) = mk();
        let (mut q, mut t1, mut t2) = mk();
        for _ in 0..3 {
            super::adadelta(&mut p, &g, &mut s1, &mut s2, 0.9, 1e-6);
            super::adadelta_scalar(&mut q, &g, &mut t1, &mut t2, 0.9, 1e-6, 0);
        }
        let (mut a, mut a1, mut a2) = mk();
        let (mut b, mut c1, mut c2) = mk();
        for _ in 0..3 {
            super::adam(&mut a, &g, &mut a1, &mut a2, 0.9, 0.999, 1e-3, 1e-8);
            super::adam_scalar(&mut b, &g, &mut c1, &mut c2, 0.9, 0.999, 1e-3, 1e-8);
        }
        for i in 0..n {
            let step = (b[i] - (i as f64 * 0.01).cos()).abs();
            assert!(
                (a[i] - b[i]).abs() <= 1e-12 + 1e-7 * step,
                "adam p[{i}] {} vs {}",
                a[i],
                b[i]
            );
        }
        for i in 0..n {
            let dp = (p[i] - q[i]).abs();
            assert!(
                dp < 1e-12 + 1e-7 * (q[i] - (i as f64 * 0.01).cos()).abs(),
                "p[{i}] {} vs {}",
                p[i],
                q[i]
            );
            assert!((s2[i] - t2[i]).abs() <= 1e-7 * t2[i].abs() + 1e-300);
        }
    }

    /// With zero gradients the states decay geometrically; they must end at zero, never
    /// in the (slow) subnormal range, on the vector and the scalar path alike.
    #[test]
    fn decaying_states_skip_the_subnormal_range() {
        let n = 19;
        let g = vec![0.0; n];
        for vector in [true, false] {
            let (mut p, mut s1, mut s2) = (vec![0.5; n], vec![1e-3; n], vec![1e-3; n]);
            let (mut q, mut t1, mut t2) = (vec![0.5; n], vec![1e-3; n], vec![1e-3; n]);
            for _ in 0..8000 {
                if vector {
                    super::adadelta(&mut p, &g, &mut s1, &mut s2, 0.9, 1e-6);
                    super::adam(&mut q, &g, &mut t1, &mut t2, 0.9, 0.9, 1e-3, 1e-8);
                } else {
                    super::adadelta_scalar(&mut p, &g, &mut s1, &mut s2, 0.9, 1e-6, 0);
                    super::adam_scalar(&mut q, &g, &mut t1, &mut t2, 0.9, 0.9, 1e-3, 1e-8);
                }
                for x in s1.iter().chain(&s2).chain(&t1).chain(&t2) {
                    assert!(*x == 0.0 || x.is_normal(), "subnormal state {x:e}");
                }
            }
            assert!(
                s1.iter()
                    .chain(&s2)
                    .chain(&t1)
                    .chain(&t2)
                    .all(|&x| x == 0.0)
            );
        }
    }
}

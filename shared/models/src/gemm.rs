//! Dense products through `matrixmultiply::dgemm` with explicit strides, so transposed
//! operands cost nothing: nalgebra's `tr_mul`/`gemm_tr` take a slow path for the
//! weight-gradient shapes (~5× slower than its plain product on this machine).

#![allow(unsafe_code)]

use crate::simd;
use nalgebra::DMatrix;

/// Whether an operand is used as stored or transposed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// As stored.
    N,
    /// Transposed.
    T,
}

/// Shape and strides of op(A) for a column-major matrix.
fn view(a: &DMatrix<f64>, op: Op) -> (usize, usize, isize, isize) {
    let (r, c) = a.shape();
    match op {
        Op::N => (r, c, 1, r as isize),
        Op::T => (c, r, r as isize, 1),
    }
}

/// Whether an `m × k` by `k × n` product goes to the register-tiled kernels (very large
/// ones go to `matrixmultiply`); one rule for the plain and the packed products, so both
/// take the same path and give the same bits.
fn tiled(m: usize, n: usize, k: usize) -> bool {
    (m as u64) * (n as u64) * (k as u64) <= 64 * 1024 * 1024
}

/// C ← α·op(A)·op(B) + β·C. Shapes are the caller's invariant (checked, panics on a
/// programming error; never on data).
///
/// With AVX2/AVX-512 available, `A·op(B)` and `Aᵀ·B` go through register-tiled kernels
/// without packing (the batches here are narrow: packing the weight matrix on every
/// call cost matrixmultiply as much as the products); other cases and very large
/// products use `matrixmultiply::dgemm` with strides.
pub fn gemm(
    alpha: f64,
    a: &DMatrix<f64>,
    ta: Op,
    b: &DMatrix<f64>,
    tb: Op,
    beta: f64,
    c: &mut DMatrix<f64>,
) {
    let (m, k, rsa, csa) = view(a, ta);
    let (k2, n, rsb, csb) = view(b, tb);
    assert_eq!(k, k2, "gemm: inner dimensions differ");
    assert_eq!(c.shape(), (m, n), "gemm: output shape");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if beta == 0.0 {
            c.fill(0.0);
        } else {
            *c *= beta;
        }
        return;
    }
    let small = tiled(m, n, k);
    if small && simd::level() != simd::Level::Base {
        let (rsb, csb) = (rsb as usize, csb as usize);
        match (ta, tb) {
            (Op::N, _) => {
                let args = (
                    m,
                    k,
                    n,
                    a.as_slice(),
                    b.as_slice(),
                    rsb,
                    csb,
                    alpha,
                    beta,
                    c.as_mut_slice(),
                );
                if simd::level() == simd::Level::Avx512 {
                    // SAFETY: AVX-512F, AVX2 and FMA were detected on this CPU.
                    unsafe { axpy_avx512(args) }
                } else {
                    // SAFETY: AVX2 and FMA were detected on this CPU.
                    unsafe { axpy_avx2(args) }
                }
                return;
            }
            // The portable dot kernel measured 6.6 GFLOP/s under AVX2 (spilled
            // accumulators): there matrixmultiply is used instead.
            (Op::T, Op::N) if simd::level() == simd::Level::Avx512 => {
                let args = (
                    k,
                    m,
                    n,
                    a.as_slice(),
                    b.as_slice(),
                    alpha,
                    beta,
                    c.as_mut_slice(),
                );
                // SAFETY: AVX-512F, AVX2 and FMA were detected on this CPU.
                unsafe { dot_avx512(args) }
                return;
            }
            _ => {}
        }
    }
    let rsc = 1isize;
    let csc = m as isize;
    // SAFETY: the strides describe exactly the column-major storage of `a`, `b` and `c`
    // whose shapes were checked above, so every element read or written lies inside the
    // respective slice; `c` is borrowed mutably, so it cannot alias `a` or `b`.
    unsafe {
        matrixmultiply::dgemm(
            m,
            k,
            n,
            alpha,
            a.as_ptr(),
            rsa,
            csa,
            b.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            rsc,
            csc,
        );
    }
}

/// C = A·B on raw column-major slices through the register-tiled kernels: A is `m × k`,
/// B(p, q) = b[p·rsb + q·csb] (k × n), C is `m × n` with leading dimension m. Each
/// element is the same sequential FMA chain as in [`gemm`], so results are bit-identical
/// to it. Returns false (and does nothing) without AVX2/AVX-512: callers fall back.
#[allow(clippy::too_many_arguments)]
pub(crate) fn axpy_slices(
    m: usize,
    k: usize,
    n: usize,
    a: &[f64],
    b: &[f64],
    rsb: usize,
    csb: usize,
    c: &mut [f64],
) -> bool {
    if m == 0 || n == 0 || k == 0 {
        return false;
    }
    // The kernels bound-check their tiles; these make the contract explicit.
    assert!(a.len() >= m * k && c.len() >= m * n);
    assert!((k - 1) * rsb + (n - 1) * csb < b.len());
    let args = (m, k, n, a, b, rsb, csb, 1.0, 0.0, c);
    match simd::level() {
        // SAFETY: AVX-512F, AVX2 and FMA were detected on this CPU.
        simd::Level::Avx512 => unsafe { axpy_avx512(args) },
        // SAFETY: AVX2 and FMA were detected on this CPU.
        simd::Level::Avx2 => unsafe { axpy_avx2(args) },
        simd::Level::Base => return false,
    }
    true
}

type AxpyArgs<'a> = (
    usize,
    usize,
    usize,
    &'a [f64],
    &'a [f64],
    usize,
    usize,
    f64,
    f64,
    &'a mut [f64],
);
type DotArgs<'a> = (
    usize,
    usize,
    usize,
    &'a [f64],
    &'a [f64],
    f64,
    f64,
    &'a mut [f64],
);

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f")]
fn axpy_avx512(x: AxpyArgs<'_>) {
    avx512::axpy(x.0, x.1, x.2, x.3, x.4, x.5, x.6, x.7, x.8, x.9)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn axpy_avx2(x: AxpyArgs<'_>) {
    avx2::axpy(x.0, x.1, x.2, x.3, x.4, x.5, x.6, x.7, x.8, x.9)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f")]
fn dot_avx512(x: DotArgs<'_>) {
    avx512::dot(x.0, x.1, x.2, x.3, x.4, x.5, x.6, x.7)
}

#[inline(always)]
fn store(c: &mut f64, alpha: f64, beta: f64, v: f64) {
    *c = if beta == 0.0 {
        alpha * v
    } else {
        alpha * v + beta * *c
    };
}

/// One MR × NR tile of C = A·B: A is `m × k` column-major, B(p, q) = b[p·rsb + q·csb].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn axpy_tile<const MR: usize, const NR: usize>(
    i0: usize,
    q0: usize,
    m: usize,
    k: usize,
    a: &[f64],
    b: &[f64],
    rsb: usize,
    csb: usize,
    alpha: f64,
    beta: f64,
    c: &mut [f64],
) {
    let mut acc = [[0.0f64; MR]; NR];
    for p in 0..k {
        let col = &a[p * m + i0..p * m + i0 + MR];
        for j in 0..NR {
            let bj = b[p * rsb + (q0 + j) * csb];
            for i in 0..MR {
                acc[j][i] = col[i].mul_add(bj, acc[j][i]);
            }
        }
    }
    for j in 0..NR {
        let cc = &mut c[(q0 + j) * m + i0..(q0 + j) * m + i0 + MR];
        for i in 0..MR {
            store(&mut cc[i], alpha, beta, acc[j][i]);
        }
    }
}

/// Rows `[r0, m)` of columns `[q0, q0 + NR)` in tiles of MR rows; returns the first row
/// not covered.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn axpy_rows<const MR: usize, const NR: usize>(
    r0: usize,
    q0: usize,
    m: usize,
    k: usize,
    a: &[f64],
    b: &[f64],
    rsb: usize,
    csb: usize,
    alpha: f64,
    beta: f64,
    c: &mut [f64],
) -> usize {
    let mut i0 = r0;
    while i0 + MR <= m {
        axpy_tile::<MR, NR>(i0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
        i0 += MR;
    }
    i0
}

/// Columns `[q0, q0 + NR)` of C: rows in tiles of MR, the rows left over in tiles of 8,
/// 4, 2 and 1 (as many side-by-side chains as the columns allow).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn axpy_cols<const MR: usize, const NR: usize>(
    q0: usize,
    m: usize,
    k: usize,
    a: &[f64],
    b: &[f64],
    rsb: usize,
    csb: usize,
    alpha: f64,
    beta: f64,
    c: &mut [f64],
) {
    let r = axpy_rows::<MR, NR>(0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
    let r = axpy_rows::<8, NR>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
    short_cols::<NR>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
}

/// Rows `[r0, m)` (fewer than 8) of columns `[q0, q0 + NR)` in tiles of 4, 2 and 1 rows.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn short_cols<const NR: usize>(
    r0: usize,
    q0: usize,
    m: usize,
    k: usize,
    a: &[f64],
    b: &[f64],
    rsb: usize,
    csb: usize,
    alpha: f64,
    beta: f64,
    c: &mut [f64],
) {
    let r = axpy_rows::<4, NR>(r0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
    let r = axpy_rows::<2, NR>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
    axpy_rows::<1, NR>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
}

/// Rows `[r0, m)` (fewer than 8: a short C such as an output layer's, or the rows a
/// tall kernel leaves) of every column: 8-column blocks, then 4, 2 and 1, so that even
/// one row runs eight chains side by side.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn short_rows(
    r0: usize,
    m: usize,
    k: usize,
    n: usize,
    a: &[f64],
    b: &[f64],
    rsb: usize,
    csb: usize,
    alpha: f64,
    beta: f64,
    c: &mut [f64],
) {
    let mut q0 = 0;
    while q0 + 8 <= n {
        short_cols::<8>(r0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
        q0 += 8;
    }
    if q0 + 4 <= n {
        short_cols::<4>(r0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
        q0 += 4;
    }
    if q0 + 2 <= n {
        short_cols::<2>(r0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
        q0 += 2;
    }
    if q0 < n {
        short_cols::<1>(r0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
    }
}

/// op(A)·op(B) into a new matrix.
pub fn matmul(a: &DMatrix<f64>, ta: Op, b: &DMatrix<f64>, tb: Op) -> DMatrix<f64> {
    let m = view(a, ta).0;
    let n = view(b, tb).1;
    let mut c = DMatrix::zeros(m, n);
    gemm(1.0, a, ta, b, tb, 0.0, &mut c);
    c
}

/// Number format of the products that read a [`PackedMatrix`]: the weights of a
/// prediction and the batch they meet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f64 throughout: the same bits as [`gemm`].
    #[default]
    F64,
    /// The weights rounded to f32 once, the batch to f32 per product, f32 FMA chains
    /// (8 lanes, half the bytes), results widened to f64. Relative error per element
    /// ≈ 1e-7·√k of Σ|a·b|; matrices of fewer than 16 rows stay in f64 (a 16-row f32
    /// panel would be mostly padding). An `Mlp` in this precision also takes the
    /// ReLU moments' exp and erfc in f32 (`special::relu_moments_fast_f32`).
    F32,
}

impl Precision {
    /// Every precision, in the order of their names.
    pub const ALL: [Self; 2] = [Self::F64, Self::F32];

    /// Name in configs and on command lines.
    pub fn name(self) -> &'static str {
        match self {
            Self::F64 => "f64",
            Self::F32 => "f32",
        }
    }
}

named_enum_parsing!(Precision, "precision");

/// A matrix kept for products `A·B` with A fixed (a layer's weights while they are
/// used for predictions): beside the matrix, its rows in 8-row panels, each panel one
/// contiguous `k × 8` run (rows padded with zeros to a multiple of 8). A panel then
/// streams from memory in order: the planner's narrow batches meet each weight matrix
/// cold, and read strided by columns a 200 × 200 one left the prefetcher behind; a
/// short A (an output layer's 2-5 rows) fills whole vector registers. In
/// [`Precision::F32`] the panels are 16 rows of f32 instead.
#[derive(Debug, Clone, Default)]
pub struct PackedMatrix {
    matrix: DMatrix<f64>,
    /// Empty unless the products run on the AVX2 f64 kernels (else they take [`gemm`]).
    panels: Vec<f64>,
    /// 16-row f32 panels; non-empty exactly when the products run in f32.
    panels32: Vec<f32>,
}

/// Panels of `rows` rows: panel r holds rows `r·rows..`, one contiguous `k × rows` run
/// (p-major), zero-padded.
fn pack<T: Copy + Default>(a: &DMatrix<f64>, rows: usize, convert: impl Fn(f64) -> T) -> Vec<T> {
    let (m, k) = a.shape();
    let mut v = vec![T::default(); m.div_ceil(rows) * rows * k];
    for (p, col) in a.column_iter().enumerate() {
        for (i, &x) in col.iter().enumerate() {
            v[((i / rows) * k + p) * rows + i % rows] = convert(x);
        }
    }
    v
}

impl PackedMatrix {
    /// Packs `a` (kept as well) for f64 products.
    pub fn new(a: DMatrix<f64>) -> Self {
        Self::with_precision(a, Precision::F64)
    }

    /// Packs `a` (kept as well) for products in `precision`.
    pub fn with_precision(a: DMatrix<f64>, precision: Precision) -> Self {
        let level = simd::level();
        let (panels, panels32) = match precision {
            Precision::F32 if level != simd::Level::Base && a.nrows() >= 16 => {
                (Vec::new(), pack(&a, 16, |x| x as f32))
            }
            // AVX-512 machines keep their own f64 kernel (its stores round α·acc + β·c
            // once, so mixing would change bits).
            _ if level == simd::Level::Avx2 => (pack(&a, 8, |x| x), Vec::new()),
            _ => (Vec::new(), Vec::new()),
        };
        Self {
            matrix: a,
            panels,
            panels32,
        }
    }

    /// The matrix.
    pub fn matrix(&self) -> &DMatrix<f64> {
        &self.matrix
    }

    /// The precision its products run in (f64 where f32 was asked of a short matrix or
    /// a machine without AVX2).
    pub fn precision(&self) -> Precision {
        if self.panels32.is_empty() {
            Precision::F64
        } else {
            Precision::F32
        }
    }
}

/// C ← α·A·B + β·C for a packed A: in [`Precision::F64`] the same results as [`gemm`]
/// with `Op::N, Op::N` (every element the same sequential FMA chain), read from the
/// panels; in [`Precision::F32`] each element is the f32 FMA chain of the rounded
/// operands, widened.
pub fn gemm_packed(
    alpha: f64,
    a: &PackedMatrix,
    b: &DMatrix<f64>,
    beta: f64,
    c: &mut DMatrix<f64>,
) {
    let (m, k) = a.matrix.shape();
    let n = b.ncols();
    if !a.panels32.is_empty() && n > 0 && k > 0 {
        assert_eq!(b.nrows(), k, "gemm_packed: inner dimensions differ");
        assert_eq!(c.shape(), (m, n), "gemm_packed: output shape");
        thread_local! {
            /// B rounded to f32, reused: a fresh vector per product cost more than the
            /// conversion (page faults).
            static B32: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        B32.with_borrow_mut(|b32| {
            b32.clear();
            b32.extend(b.as_slice().iter().map(|&x| x as f32));
            // SAFETY: f32 panels exist only where AVX2 and FMA were detected.
            unsafe {
                avx2::axpy_packed_f32(m, k, n, &a.panels32, b32, alpha, beta, c.as_mut_slice())
            }
        });
        return;
    }
    let small = tiled(m, n, k);
    if a.panels.is_empty() || !small || m == 0 || n == 0 || k == 0 {
        gemm(alpha, &a.matrix, Op::N, b, Op::N, beta, c);
        return;
    }
    assert_eq!(b.nrows(), k, "gemm_packed: inner dimensions differ");
    assert_eq!(c.shape(), (m, n), "gemm_packed: output shape");
    // SAFETY: panels exist only where AVX2 and FMA were detected.
    unsafe {
        avx2::axpy_packed(
            m,
            k,
            n,
            &a.panels,
            b.as_slice(),
            alpha,
            beta,
            c.as_mut_slice(),
        )
    }
}

/// A·B for a packed A into a new matrix.
pub fn matmul_packed(a: &PackedMatrix, b: &DMatrix<f64>) -> DMatrix<f64> {
    let mut c = DMatrix::zeros(a.matrix.nrows(), b.ncols());
    gemm_packed(1.0, a, b, 0.0, &mut c);
    c
}

/// AVX2 kernel of the tall products with explicit vector registers: 8 × 6 tiles, twelve
/// accumulators (FMA latency times throughput wants about ten in flight).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{axpy_cols, axpy_tile, short_rows, store};
    use std::arch::x86_64::*;

    /// Columns of C in a tile, and rows (4-wide vectors) of it.
    const NR: usize = 6;
    const MV: usize = 2;

    /// One 8 × 6 tile of C = A·B at rows `i0..i0 + 8`, columns `q0..q0 + 6`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    fn tile(
        i0: usize,
        q0: usize,
        m: usize,
        k: usize,
        a: &[f64],
        b: &[f64],
        rsb: usize,
        csb: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        // Bounds of everything the loop reads, checked once.
        assert!(k >= 1 && (k - 1) * m + i0 + 4 * MV <= a.len());
        assert!((k - 1) * rsb + (q0 + NR - 1) * csb < b.len());
        let mut acc = [[_mm256_setzero_pd(); MV]; NR];
        let (ap, bp) = (a.as_ptr(), b.as_ptr());
        for p in 0..k {
            // SAFETY: p·m + i0 + 4·MV ≤ a.len() and p·rsb + (q0 + j)·csb < b.len() for all
            // p < k, j < NR, by the asserts above.
            unsafe {
                let col = ap.add(p * m + i0);
                let av = [_mm256_loadu_pd(col), _mm256_loadu_pd(col.add(4))];
                for (j, accj) in acc.iter_mut().enumerate() {
                    let bj = _mm256_set1_pd(*bp.add(p * rsb + (q0 + j) * csb));
                    for v in 0..MV {
                        accj[v] = _mm256_fmadd_pd(av[v], bj, accj[v]);
                    }
                }
            }
        }
        for (j, accj) in acc.iter().enumerate() {
            for (v, x) in accj.iter().enumerate() {
                let mut lanes = [0.0f64; 4];
                // SAFETY: `lanes` holds exactly 4 elements.
                unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), *x) };
                let off = (q0 + j) * m + i0 + 4 * v;
                for (dst, &l) in c[off..off + 4].iter_mut().zip(&lanes) {
                    store(dst, alpha, beta, l);
                }
            }
        }
    }

    /// C (m × n) = α·A·B + β·C. Every element is one sequential FMA chain over the
    /// inner index, whatever tile computes it.
    ///
    /// Row tiles outside, column tiles inside: an 8-row panel of A (8·k values) stays in
    /// L1 while it meets every column, so A is read from memory once. The planner's
    /// batches are narrow (16 starts): with the column tiles outside, each 200 × 200
    /// weight matrix came from L3 once per six columns.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn axpy(
        m: usize,
        k: usize,
        n: usize,
        a: &[f64],
        b: &[f64],
        rsb: usize,
        csb: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        if n < 4 {
            // One or two columns (a matrix-vector product): A is read once per column
            // pair anyway; tall tiles give the chains.
            let mut q0 = 0;
            if q0 + 2 <= n {
                axpy_cols::<16, 2>(q0, m, k, a, b, rsb, csb, alpha, beta, c);
                q0 += 2;
            }
            if q0 < n {
                axpy_cols::<32, 1>(q0, m, k, a, b, rsb, csb, alpha, beta, c);
            }
            return;
        }
        // Column blocks whose B part (k × block) stays in L2 (128 KiB) across the row
        // tiles; A is read once per block.
        let block = ((16 * 1024 / k.max(1)) / NR * NR).max(NR);
        let mut qa = 0;
        while qa < n {
            let qb = (qa + block).min(n);
            let mut i0 = 0;
            while i0 + 4 * MV <= m {
                let mut q0 = qa;
                while q0 + NR <= qb {
                    tile(i0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
                    q0 += NR;
                }
                if q0 + 4 <= qb {
                    axpy_tile::<8, 4>(i0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
                    q0 += 4;
                }
                if q0 + 2 <= qb {
                    axpy_tile::<8, 2>(i0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
                    q0 += 2;
                }
                if q0 < qb {
                    axpy_tile::<8, 1>(i0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
                }
                i0 += 4 * MV;
            }
            qa = qb;
        }
        let i0 = m - m % (4 * MV);
        if i0 < m {
            short_rows(i0, m, k, n, a, b, rsb, csb, alpha, beta, c);
        }
    }

    /// The loops of a packed product: column blocks whose B part (k × block) stays in
    /// L2 (128 KiB), each `$h`-row panel against every column of the block in tiles of
    /// `$nr`, 4, 2 and 1 columns of `$tile`.
    macro_rules! panel_loop {
        ($tile:ident, $h:expr, $nr:ident, $m:ident, $k:ident, $n:ident, $panels:ident, $b:ident, $alpha:ident, $beta:ident, $c:ident) => {{
            let (m, k, n, h) = ($m, $k, $n, $h);
            let np = m.div_ceil(h);
            assert!($panels.len() == np * h * k && $b.len() >= k * n && $c.len() >= m * n);
            let block = ((128 * 1024 / (k * std::mem::size_of_val(&$b[0]))) / $nr * $nr).max($nr);
            let mut qa = 0;
            while qa < n {
                let qb = (qa + block).min(n);
                for r in 0..np {
                    let panel = &$panels[r * h * k..(r + 1) * h * k];
                    let (i0, rows) = (h * r, (m - h * r).min(h));
                    let mut q0 = qa;
                    while q0 + $nr <= qb {
                        $tile::<$nr>(panel, k, $b, q0, i0, rows, m, $alpha, $beta, $c);
                        q0 += $nr;
                    }
                    if q0 + 4 <= qb {
                        $tile::<4>(panel, k, $b, q0, i0, rows, m, $alpha, $beta, $c);
                        q0 += 4;
                    }
                    if q0 + 2 <= qb {
                        $tile::<2>(panel, k, $b, q0, i0, rows, m, $alpha, $beta, $c);
                        q0 += 2;
                    }
                    if q0 < qb {
                        $tile::<1>(panel, k, $b, q0, i0, rows, m, $alpha, $beta, $c);
                    }
                }
                qa = qb;
            }
        }};
    }

    /// One tile of 8 (padded) rows × PNR columns of C from a packed panel; stores the
    /// first `rows` rows of it at row `i0` of C.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    fn packed_tile<const PNR: usize>(
        panel: &[f64],
        k: usize,
        b: &[f64],
        q0: usize,
        i0: usize,
        rows: usize,
        m: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        assert!(k >= 1 && panel.len() >= 8 * k && (q0 + PNR) * k <= b.len());
        let mut acc = [[_mm256_setzero_pd(); 2]; PNR];
        let (ap, bp) = (panel.as_ptr(), b.as_ptr());
        for p in 0..k {
            // SAFETY: 8·p + 8 ≤ panel.len() and p + (q0 + j)·k < b.len() for all p < k,
            // j < PNR, by the assert above.
            unsafe {
                let a0 = _mm256_loadu_pd(ap.add(8 * p));
                let a1 = _mm256_loadu_pd(ap.add(8 * p + 4));
                for (j, accj) in acc.iter_mut().enumerate() {
                    let bj = _mm256_set1_pd(*bp.add(p + (q0 + j) * k));
                    accj[0] = _mm256_fmadd_pd(a0, bj, accj[0]);
                    accj[1] = _mm256_fmadd_pd(a1, bj, accj[1]);
                }
            }
        }
        for (j, accj) in acc.iter().enumerate() {
            let mut lanes = [0.0f64; 8];
            // SAFETY: `lanes` holds exactly 8 elements.
            unsafe {
                _mm256_storeu_pd(lanes.as_mut_ptr(), accj[0]);
                _mm256_storeu_pd(lanes.as_mut_ptr().add(4), accj[1]);
            }
            let off = (q0 + j) * m + i0;
            for (dst, &l) in c[off..off + rows].iter_mut().zip(&lanes) {
                store(dst, alpha, beta, l);
            }
        }
    }

    /// C (m × n) = α·A·B + β·C from A's 8-row panels (see `PackedMatrix`), B plain
    /// column-major `k × n`: column blocks that stay in L2, each panel against every
    /// column of the block.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn axpy_packed(
        m: usize,
        k: usize,
        n: usize,
        panels: &[f64],
        b: &[f64],
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        panel_loop!(packed_tile, 8, NR, m, k, n, panels, b, alpha, beta, c);
    }
    /// Columns of C in an f32 tile (16 rows: two 8-lane vectors, twelve accumulators).
    const NR32: usize = 6;

    /// One tile of 16 (padded) rows × PNR columns of C from an f32 panel; stores the
    /// first `rows` rows of it, widened, at row `i0` of C.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    fn packed_tile_f32<const PNR: usize>(
        panel: &[f32],
        k: usize,
        b: &[f32],
        q0: usize,
        i0: usize,
        rows: usize,
        m: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        assert!(k >= 1 && panel.len() >= 16 * k && (q0 + PNR) * k <= b.len());
        let mut acc = [[_mm256_setzero_ps(); 2]; PNR];
        let (ap, bp) = (panel.as_ptr(), b.as_ptr());
        for p in 0..k {
            // SAFETY: 16·p + 16 ≤ panel.len() and p + (q0 + j)·k < b.len() for all p < k,
            // j < PNR, by the assert above.
            unsafe {
                let a0 = _mm256_loadu_ps(ap.add(16 * p));
                let a1 = _mm256_loadu_ps(ap.add(16 * p + 8));
                for (j, accj) in acc.iter_mut().enumerate() {
                    let bj = _mm256_set1_ps(*bp.add(p + (q0 + j) * k));
                    accj[0] = _mm256_fmadd_ps(a0, bj, accj[0]);
                    accj[1] = _mm256_fmadd_ps(a1, bj, accj[1]);
                }
            }
        }
        for (j, accj) in acc.iter().enumerate() {
            let mut lanes = [0.0f32; 16];
            // SAFETY: `lanes` holds exactly 16 elements.
            unsafe {
                _mm256_storeu_ps(lanes.as_mut_ptr(), accj[0]);
                _mm256_storeu_ps(lanes.as_mut_ptr().add(8), accj[1]);
            }
            let off = (q0 + j) * m + i0;
            for (dst, &l) in c[off..off + rows].iter_mut().zip(&lanes) {
                store(dst, alpha, beta, f64::from(l));
            }
        }
    }

    /// C (m × n) = α·A·B + β·C from A's 16-row f32 panels and B rounded to f32
    /// (column-major `k × n`), in the loop order of [`axpy_packed`].
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn axpy_packed_f32(
        m: usize,
        k: usize,
        n: usize,
        panels: &[f32],
        b: &[f32],
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        panel_loop!(
            packed_tile_f32,
            16,
            NR32,
            m,
            k,
            n,
            panels,
            b,
            alpha,
            beta,
            c
        );
    }
}

/// AVX-512 kernels with explicit vector registers (auto-vectorisation of the generic
/// tiles spills the accumulators).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::store;
    use std::arch::x86_64::*;

    /// Stores α·acc (+ β·C) at `c[off..off + 8]`.
    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    fn put(c: &mut [f64], off: usize, acc: __m512d, alpha: f64, beta: f64) {
        let dst = &mut c[off..off + 8];
        let va = _mm512_set1_pd(alpha);
        // SAFETY: `dst` holds exactly 8 elements (bounds-checked slice above).
        unsafe {
            let v = if beta == 0.0 {
                _mm512_mul_pd(acc, va)
            } else {
                // α·acc + β·C rounded twice, as `store` does: the same bits as every
                // other kernel (an FMA here would round once).
                _mm512_add_pd(
                    _mm512_mul_pd(acc, va),
                    _mm512_mul_pd(_mm512_loadu_pd(dst.as_ptr()), _mm512_set1_pd(beta)),
                )
            };
            _mm512_storeu_pd(dst.as_mut_ptr(), v);
        }
    }

    /// Tile of MV·8 rows × NR columns of C = A·B (A column-major m × k, B strided).
    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    fn tile<const MV: usize, const NR: usize>(
        i0: usize,
        q0: usize,
        m: usize,
        k: usize,
        a: &[f64],
        b: &[f64],
        rsb: usize,
        csb: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        // Bounds of everything the loop reads, checked once.
        assert!(k >= 1 && (k - 1) * m + i0 + 8 * MV <= a.len());
        assert!((k - 1) * rsb + (q0 + NR - 1) * csb < b.len());
        let mut acc = [[_mm512_setzero_pd(); MV]; NR];
        let (ap, bp) = (a.as_ptr(), b.as_ptr());
        for p in 0..k {
            // SAFETY: p·m + i0 + 8·MV ≤ a.len() and p·rsb + (q0 + j)·csb < b.len() for all
            // p < k, j < NR, by the asserts above.
            unsafe {
                let col = ap.add(p * m + i0);
                let mut av = [_mm512_setzero_pd(); MV];
                for (v, x) in av.iter_mut().enumerate() {
                    *x = _mm512_loadu_pd(col.add(8 * v));
                }
                for (j, accj) in acc.iter_mut().enumerate() {
                    let bj = _mm512_set1_pd(*bp.add(p * rsb + (q0 + j) * csb));
                    for v in 0..MV {
                        accj[v] = _mm512_fmadd_pd(av[v], bj, accj[v]);
                    }
                }
            }
        }
        for (j, accj) in acc.iter().enumerate() {
            for (v, x) in accj.iter().enumerate() {
                put(c, (q0 + j) * m + i0 + 8 * v, *x, alpha, beta);
            }
        }
    }

    /// Rows from `r0` in tiles of MV·8; returns the first row not covered.
    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    fn rows<const MV: usize, const NR: usize>(
        r0: usize,
        q0: usize,
        m: usize,
        k: usize,
        a: &[f64],
        b: &[f64],
        rsb: usize,
        csb: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) -> usize {
        let mut i0 = r0;
        while i0 + 8 * MV <= m {
            tile::<MV, NR>(i0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            i0 += 8 * MV;
        }
        i0
    }

    /// The last `m − i0` (< 8) rows of columns `[q0, q0 + NR)`, with masked loads/stores.
    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    fn masked_tile<const NR: usize>(
        i0: usize,
        q0: usize,
        m: usize,
        k: usize,
        a: &[f64],
        b: &[f64],
        rsb: usize,
        csb: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        let rem = m - i0;
        assert!(rem > 0 && rem < 8);
        assert!(k >= 1 && (k - 1) * m + m <= a.len());
        assert!((k - 1) * rsb + (q0 + NR - 1) * csb < b.len());
        assert!((q0 + NR - 1) * m + m <= c.len());
        let mask: __mmask8 = ((1u16 << rem) - 1) as __mmask8;
        let mut acc = [_mm512_setzero_pd(); NR];
        let (ap, bp) = (a.as_ptr(), b.as_ptr());
        for p in 0..k {
            // SAFETY: the masked load touches only rows i0..m of column p, inside `a`
            // (asserted above); the B index is inside `b` likewise.
            unsafe {
                let av = _mm512_maskz_loadu_pd(mask, ap.add(p * m + i0));
                for (j, x) in acc.iter_mut().enumerate() {
                    let bj = _mm512_set1_pd(*bp.add(p * rsb + (q0 + j) * csb));
                    *x = _mm512_fmadd_pd(av, bj, *x);
                }
            }
        }
        let va = _mm512_set1_pd(alpha);
        for (j, x) in acc.iter().enumerate() {
            // SAFETY: rows i0..m of column q0 + j lie inside `c` (asserted above).
            unsafe {
                let dst = c.as_mut_ptr().add((q0 + j) * m + i0);
                let v = if beta == 0.0 {
                    _mm512_mul_pd(*x, va)
                } else {
                    _mm512_add_pd(
                        _mm512_mul_pd(*x, va),
                        _mm512_mul_pd(_mm512_maskz_loadu_pd(mask, dst), _mm512_set1_pd(beta)),
                    )
                };
                _mm512_mask_storeu_pd(dst, mask, v);
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn axpy(
        m: usize,
        k: usize,
        n: usize,
        a: &[f64],
        b: &[f64],
        rsb: usize,
        csb: usize,
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        let mut q0 = 0;
        while q0 + 8 <= n {
            let r = rows::<3, 8>(0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            let r = rows::<1, 8>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            if r < m {
                masked_tile::<8>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            }
            q0 += 8;
        }
        while q0 + 4 <= n {
            let r = rows::<2, 4>(0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            let r = rows::<1, 4>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            if r < m {
                masked_tile::<4>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            }
            q0 += 4;
        }
        while q0 + 2 <= n {
            let r = rows::<4, 2>(0, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            let r = rows::<1, 2>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            if r < m {
                masked_tile::<2>(r, q0, m, k, a, b, rsb, csb, alpha, beta, c);
            }
            q0 += 2;
        }
        for q in q0..n {
            let r = rows::<8, 1>(0, q, m, k, a, b, rsb, csb, alpha, beta, c);
            let r = rows::<1, 1>(r, q, m, k, a, b, rsb, csb, alpha, beta, c);
            if r < m {
                masked_tile::<1>(r, q, m, k, a, b, rsb, csb, alpha, beta, c);
            }
        }
    }

    /// Tile of P × Q dot products of columns (A: len × k, B: len × n, both contiguous).
    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    fn dot_tile<const P: usize, const Q: usize>(
        p0: usize,
        q0: usize,
        len: usize,
        k: usize,
        a: &[f64],
        b: &[f64],
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        let lfull = len / 8 * 8;
        assert!((p0 + P) * len <= a.len() && (q0 + Q) * len <= b.len());
        let mut acc = [[_mm512_setzero_pd(); Q]; P];
        let (ap, bp) = (a.as_ptr(), b.as_ptr());
        let mut i = 0;
        while i < lfull {
            // SAFETY: (p0 + pp)·len + i + 8 ≤ (p0 + P)·len ≤ a.len() since i + 8 ≤ len;
            // likewise for b.
            unsafe {
                let mut bv = [_mm512_setzero_pd(); Q];
                for (qq, x) in bv.iter_mut().enumerate() {
                    *x = _mm512_loadu_pd(bp.add((q0 + qq) * len + i));
                }
                for (pp, accp) in acc.iter_mut().enumerate() {
                    let av = _mm512_loadu_pd(ap.add((p0 + pp) * len + i));
                    for qq in 0..Q {
                        accp[qq] = _mm512_fmadd_pd(av, bv[qq], accp[qq]);
                    }
                }
            }
            i += 8;
        }
        for (pp, accp) in acc.iter().enumerate() {
            for (qq, x) in accp.iter().enumerate() {
                let mut s = _mm512_reduce_add_pd(*x);
                for l in lfull..len {
                    s = a[(p0 + pp) * len + l].mul_add(b[(q0 + qq) * len + l], s);
                }
                store(&mut c[(q0 + qq) * k + p0 + pp], alpha, beta, s);
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    fn dot_cols<const P: usize, const Q: usize>(
        q0: usize,
        len: usize,
        k: usize,
        a: &[f64],
        b: &[f64],
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        let mut p0 = 0;
        while p0 + P <= k {
            dot_tile::<P, Q>(p0, q0, len, k, a, b, alpha, beta, c);
            p0 += P;
        }
        while p0 < k {
            dot_tile::<1, Q>(p0, q0, len, k, a, b, alpha, beta, c);
            p0 += 1;
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma,avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn dot(
        len: usize,
        k: usize,
        n: usize,
        a: &[f64],
        b: &[f64],
        alpha: f64,
        beta: f64,
        c: &mut [f64],
    ) {
        let mut q0 = 0;
        while q0 + 4 <= n {
            dot_cols::<2, 4>(q0, len, k, a, b, alpha, beta, c);
            q0 += 4;
        }
        while q0 + 2 <= n {
            dot_cols::<4, 2>(q0, len, k, a, b, alpha, beta, c);
            q0 += 2;
        }
        if q0 < n {
            dot_cols::<8, 1>(q0, len, k, a, b, alpha, beta, c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_transpose_combinations_match_nalgebra() {
        let a = DMatrix::from_fn(7, 5, |i, j| (i as f64 * 0.3 - j as f64 * 0.7).sin());
        let b = DMatrix::from_fn(5, 4, |i, j| (i as f64 * 1.3 + j as f64 * 0.2).cos());
        let at = a.transpose();
        let bt = b.transpose();
        let want = &a * &b;
        for (x, tx, y, ty) in [
            (&a, Op::N, &b, Op::N),
            (&at, Op::T, &b, Op::N),
            (&a, Op::N, &bt, Op::T),
            (&at, Op::T, &bt, Op::T),
        ] {
            let got = matmul(x, tx, y, ty);
            assert!((got - &want).abs().max() < 1e-14);
        }
        // Shapes that hit every tile and remainder path, against nalgebra.
        for &(m, k, n) in &[
            (1, 1, 1),
            (5, 200, 10),
            (200, 8, 10),
            (200, 200, 1),
            (37, 19, 13),
            (16, 3, 4),
            (33, 65, 9),
        ] {
            let a = DMatrix::from_fn(m, k, |i, j| ((i * 7 + j * 3) as f64 * 0.37).sin());
            let b = DMatrix::from_fn(k, n, |i, j| ((i * 5 + j * 11) as f64 * 0.21).cos());
            let want = &a * &b;
            let at = a.transpose();
            let bt = b.transpose();
            for (x, tx, y, ty) in [
                (&a, Op::N, &b, Op::N),
                (&at, Op::T, &b, Op::N),
                (&a, Op::N, &bt, Op::T),
                (&at, Op::T, &bt, Op::T),
            ] {
                let mut c = DMatrix::from_element(m, n, 0.5);
                gemm(1.5, x, tx, y, ty, 2.0, &mut c);
                let w2 = &want * 1.5 + DMatrix::from_element(m, n, 1.0);
                let err = (c - w2).abs().max();
                assert!(err < 1e-12 * (k as f64), "{m}x{k}x{n} {tx:?}{ty:?}: {err}");
            }
        }
        let mut c = DMatrix::from_element(7, 4, 1.0);
        gemm(2.0, &a, Op::N, &b, Op::N, 0.5, &mut c);
        let want2 = want * 2.0 + DMatrix::from_element(7, 4, 0.5);
        assert!((c - want2).abs().max() < 1e-14);
    }
    /// The oracle of the tiled kernels: each element is the sequential FMA chain over
    /// the inner index, whatever tile it falls in (so results are bit-identical across
    /// tilings and to the reference).
    #[test]
    fn every_tile_and_remainder_computes_the_sequential_fma_chain() {
        for &(m, k, n) in &[
            (1, 1, 1),
            (3, 64, 11),
            (5, 200, 32),
            (7, 9, 17),
            (8, 5, 4),
            (13, 31, 3),
            (12, 3, 10),
            (19, 7, 13),
            (64, 64, 37),
            (71, 6, 2),
            (200, 200, 1),
        ] {
            let a = DMatrix::from_fn(m, k, |i, j| ((i * 7 + j * 3) as f64 * 0.37).sin());
            let b = DMatrix::from_fn(k, n, |i, j| ((i * 5 + j * 11) as f64 * 0.21).cos());
            let bt = b.transpose();
            for (y, ty) in [(&b, Op::N), (&bt, Op::T)] {
                for (alpha, beta) in [(1.0, 0.0), (1.5, 2.0)] {
                    let c0 = DMatrix::from_fn(m, n, |i, j| (i as f64 - j as f64) * 0.1);
                    let mut c = c0.clone();
                    gemm(alpha, &a, Op::N, y, ty, beta, &mut c);
                    for i in 0..m {
                        for q in 0..n {
                            let mut acc = 0.0f64;
                            for p in 0..k {
                                acc = a[(i, p)].mul_add(b[(p, q)], acc);
                            }
                            let want = if beta == 0.0 {
                                alpha * acc
                            } else {
                                alpha * acc + beta * c0[(i, q)]
                            };
                            if simd::level() != simd::Level::Base {
                                assert_eq!(
                                    c[(i, q)].to_bits(),
                                    want.to_bits(),
                                    "{m}x{k}x{n} {ty:?} at ({i}, {q})"
                                );
                            } else {
                                assert!((c[(i, q)] - want).abs() < 1e-12 * k as f64);
                            }
                        }
                    }
                }
            }
        }
    }
    #[test]
    fn packed_products_equal_the_plain_ones_bit_for_bit() {
        for &(m, k, n) in &[
            (1, 1, 1),
            (3, 64, 11),
            (5, 200, 16),
            (8, 7, 6),
            (13, 31, 3),
            (19, 7, 13),
            (64, 64, 37),
            (200, 200, 16),
            (200, 5, 2050),
        ] {
            let a = DMatrix::from_fn(m, k, |i, j| ((i * 7 + j * 3) as f64 * 0.37).sin());
            let b = DMatrix::from_fn(k, n, |i, j| ((i * 5 + j * 11) as f64 * 0.21).cos());
            let packed = PackedMatrix::new(a.clone());
            assert_eq!(packed.matrix(), &a);
            for (alpha, beta) in [(1.0, 0.0), (1.0, 1.0), (-0.5, 2.0)] {
                let c0 = DMatrix::from_fn(m, n, |i, j| (i as f64 - j as f64) * 0.1);
                let (mut want, mut got) = (c0.clone(), c0.clone());
                gemm(alpha, &a, Op::N, &b, Op::N, beta, &mut want);
                gemm_packed(alpha, &packed, &b, beta, &mut got);
                let same = want
                    .iter()
                    .zip(got.iter())
                    .all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same, "{m}x{k}x{n} alpha {alpha} beta {beta}");
            }
            assert_eq!(matmul_packed(&packed, &b), matmul(&a, Op::N, &b, Op::N));
        }
    }

    /// The f32 products' oracle: each element is the sequential f32 FMA chain of the
    /// operands rounded to f32, widened, then scaled; and within the f32 error bound of
    /// the f64 product.
    #[test]
    fn f32_products_compute_the_f32_fma_chain_of_the_rounded_operands() {
        for &(m, k, n) in &[
            (16, 1, 1),
            (17, 9, 5),
            (40, 64, 13),
            (200, 200, 16),
            (64, 5, 2050),
        ] {
            let a = DMatrix::from_fn(m, k, |i, j| ((i * 7 + j * 3) as f64 * 0.37).sin());
            let b = DMatrix::from_fn(k, n, |i, j| ((i * 5 + j * 11) as f64 * 0.21).cos());
            let packed = PackedMatrix::with_precision(a.clone(), Precision::F32);
            if simd::level() == simd::Level::Base {
                assert_eq!(packed.precision(), Precision::F64);
                continue;
            }
            assert_eq!(packed.precision(), Precision::F32);
            for (alpha, beta) in [(1.0, 0.0), (-0.5, 2.0)] {
                let c0 = DMatrix::from_fn(m, n, |i, j| (i as f64 - j as f64) * 0.1);
                let mut c = c0.clone();
                gemm_packed(alpha, &packed, &b, beta, &mut c);
                let exact = &a * &b * alpha + &c0 * beta;
                for i in 0..m {
                    for q in 0..n {
                        let mut acc = 0.0f32;
                        let mut scale = 0.0;
                        for p in 0..k {
                            acc = (a[(i, p)] as f32).mul_add(b[(p, q)] as f32, acc);
                            scale += (a[(i, p)] * b[(p, q)]).abs();
                        }
                        let mut want = c0[(i, q)];
                        store(&mut want, alpha, beta, f64::from(acc));
                        let at = format!("{m}x{k}x{n} alpha {alpha} at ({i}, {q})");
                        assert_eq!(c[(i, q)].to_bits(), want.to_bits(), "{at}");
                        let bound = 1.2e-7 * (k as f64 + 2.0) * scale * alpha.abs();
                        assert!((c[(i, q)] - exact[(i, q)]).abs() <= bound, "{at}");
                    }
                }
            }
        }
        // Too short for 16-row panels: f64, the same bits as the plain product.
        let a = DMatrix::from_fn(15, 8, |i, j| (i + 2 * j) as f64 * 0.1);
        let packed = PackedMatrix::with_precision(a.clone(), Precision::F32);
        assert_eq!(packed.precision(), Precision::F64);
        let b = DMatrix::from_fn(8, 3, |i, j| (i * j) as f64 * 0.3);
        assert_eq!(matmul_packed(&packed, &b), matmul(&a, Op::N, &b, Op::N));
    }
}

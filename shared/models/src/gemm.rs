//! Dense products through `matrixmultiply::dgemm` with explicit strides, so transposed
//! operands cost nothing: nalgebra's `tr_mul`/`gemm_tr` take a slow path for the
//! weight-gradient shapes (~5× slower than its plain product on this machine).

#![allow(unsafe_code)]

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

/// C ← α·op(A)·op(B) + β·C. Shapes are the caller's invariant (checked, panics on a
/// programming error; never on data).
pub fn gemm(alpha: f64, a: &DMatrix<f64>, ta: Op, b: &DMatrix<f64>, tb: Op, beta: f64, c: &mut DMatrix<f64>) {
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

/// op(A)·op(B) into a new matrix.
pub fn matmul(a: &DMatrix<f64>, ta: Op, b: &DMatrix<f64>, tb: Op) -> DMatrix<f64> {
    let m = view(a, ta).0;
    let n = view(b, tb).1;
    let mut c = DMatrix::zeros(m, n);
    gemm(1.0, a, ta, b, tb, 0.0, &mut c);
    c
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
        let mut c = DMatrix::from_element(7, 4, 1.0);
        gemm(2.0, &a, Op::N, &b, Op::N, 0.5, &mut c);
        let want2 = want * 2.0 + DMatrix::from_element(7, 4, 0.5);
        assert!((c - want2).abs().max() < 1e-14);
    }
}

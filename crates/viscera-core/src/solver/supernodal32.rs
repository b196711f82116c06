//! Single-precision triangular solves with a single-precision supernodal factor from faer.
//!
//! In the Newton loop the factor does not stay in cache between solves (the assembly runs in
//! between), so a solve streams the whole factor from memory twice: storing and applying it in
//! f32 halves that traffic. faer only offers its own (slower) f32 kernels for one right-hand
//! side, hence these loops, dispatched at run time to AVX-512 / AVX2+FMA builds of the same
//! code where the CPU has them.

use faer::sparse::linalg::cholesky::{SymbolicCholesky, SymbolicCholeskyRaw};

/// The supernodal structure of faer's factor, copied once.
///
/// faer stores supernode s as a column-major (ncols + |pattern|) x ncols block at
/// `val_ptr[s]`: the dense lower-triangular diagonal block on top, the rows `pattern` below.
#[derive(Debug)]
pub(crate) struct SupernodalF32 {
    begin: Vec<usize>,
    end: Vec<usize>,
    pattern_ptr: Vec<usize>,
    pattern: Vec<usize>,
    val_ptr: Vec<usize>,
    /// Fill-reducing permutation: permuted[i] = original[fwd[i]].
    fwd: Vec<usize>,
    max_pattern: usize,
}

impl SupernodalF32 {
    pub(crate) fn new(symbolic: &SymbolicCholesky<usize>) -> Option<Self> {
        let SymbolicCholeskyRaw::Supernodal(sn) = symbolic.raw() else {
            return None;
        };
        let ns = sn.n_supernodes();
        let mut pattern_ptr = Vec::with_capacity(ns + 1);
        let mut pattern = Vec::new();
        pattern_ptr.push(0);
        let mut max_pattern = 0;
        for s in 0..ns {
            let p = sn.supernode(s).pattern();
            max_pattern = max_pattern.max(p.len());
            pattern.extend_from_slice(p);
            pattern_ptr.push(pattern.len());
        }
        let n = symbolic.nrows();
        let fwd = match symbolic.perm() {
            Some(p) => p.arrays().0.to_vec(),
            None => (0..n).collect(),
        };
        Some(Self {
            begin: sn.supernode_begin().to_vec(),
            end: sn.supernode_end().to_vec(),
            pattern_ptr,
            pattern,
            val_ptr: sn.col_ptr_for_val().to_vec(),
            fwd,
            max_pattern,
        })
    }

    /// z = (L L^T)^{-1} r in single precision (r scaled to unit size first, so that no residual
    /// underflows), with `x` (n) and `tmp` as workspace.
    pub(crate) fn solve(&self, l: &[f32], r: &[f64], z: &mut [f64], x: &mut Vec<f32>, tmp: &mut Vec<f32>) {
        let n = r.len();
        x.resize(n, 0.0);
        tmp.resize(self.max_pattern, 0.0);
        let scale = r.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        if !(scale > 0.0 && scale.is_finite()) {
            z.copy_from_slice(r);
            return;
        }
        let inv = 1.0 / scale;
        for (xi, &f) in x.iter_mut().zip(&self.fwd) {
            *xi = (r[f] * inv) as f32;
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports the features the function is compiled for.
                unsafe { self.sweeps_avx512(l, x, tmp) };
            } else if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                unsafe { self.sweeps_avx2(l, x, tmp) };
            } else {
                self.sweeps::<false>(l, x, tmp);
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        self.sweeps::<false>(l, x, tmp);
        for (xi, &f) in x.iter().zip(&self.fwd) {
            z[f] = f64::from(*xi) * scale;
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn sweeps_avx512(&self, l: &[f32], x: &mut [f32], tmp: &mut [f32]) {
        self.sweeps::<true>(l, x, tmp);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn sweeps_avx2(&self, l: &[f32], x: &mut [f32], tmp: &mut [f32]) {
        self.sweeps::<true>(l, x, tmp);
    }

    /// Forward (L y = b) then backward (L^T x = y) substitution in the permuted numbering.
    /// `FMA`: fused multiply-adds in hardware. The off-diagonal blocks go four columns at a
    /// time, so one pass over `tmp` serves four columns of L.
    #[inline(always)]
    fn sweeps<const FMA: bool>(&self, l: &[f32], x: &mut [f32], tmp: &mut [f32]) {
        let ns = self.begin.len();
        for s in 0..ns {
            let (s0, s1) = (self.begin[s], self.end[s]);
            let c = s1 - s0;
            let pat = &self.pattern[self.pattern_ptr[s]..self.pattern_ptr[s + 1]];
            let m = pat.len();
            let nr = c + m;
            let ls = &l[self.val_ptr[s]..self.val_ptr[s] + nr * c];
            let xt = &mut x[s0..s1];
            for j in 0..c {
                let col = &ls[j * nr..j * nr + c];
                let xj = xt[j] / col[j];
                xt[j] = xj;
                for (xi, lij) in xt[j + 1..].iter_mut().zip(&col[j + 1..]) {
                    *xi = fmadd::<FMA>(-*lij, xj, *xi);
                }
            }
            if m == 0 {
                continue;
            }
            let tmp = &mut tmp[..m];
            tmp.iter_mut().for_each(|t| *t = 0.0);
            let mut j = 0;
            while j + 4 <= c {
                let c0 = &ls[j * nr + c..(j + 1) * nr];
                let c1 = &ls[(j + 1) * nr + c..(j + 2) * nr];
                let c2 = &ls[(j + 2) * nr + c..(j + 3) * nr];
                let c3 = &ls[(j + 3) * nr + c..(j + 4) * nr];
                let (x0, x1, x2, x3) = (xt[j], xt[j + 1], xt[j + 2], xt[j + 3]);
                for ((((t, a0), a1), a2), a3) in tmp.iter_mut().zip(c0).zip(c1).zip(c2).zip(c3) {
                    let v = fmadd::<FMA>(*a0, x0, *t);
                    let v = fmadd::<FMA>(*a1, x1, v);
                    let v = fmadd::<FMA>(*a2, x2, v);
                    *t = fmadd::<FMA>(*a3, x3, v);
                }
                j += 4;
            }
            while j < c {
                let c0 = &ls[j * nr + c..(j + 1) * nr];
                let x0 = xt[j];
                for (t, a0) in tmp.iter_mut().zip(c0) {
                    *t = fmadd::<FMA>(*a0, x0, *t);
                }
                j += 1;
            }
            for (&i, t) in pat.iter().zip(tmp.iter()) {
                x[i] -= *t;
            }
        }
        for s in (0..ns).rev() {
            let (s0, s1) = (self.begin[s], self.end[s]);
            let c = s1 - s0;
            let pat = &self.pattern[self.pattern_ptr[s]..self.pattern_ptr[s + 1]];
            let m = pat.len();
            let nr = c + m;
            let ls = &l[self.val_ptr[s]..self.val_ptr[s] + nr * c];
            if m > 0 {
                let tmp = &mut tmp[..m];
                for (t, &i) in tmp.iter_mut().zip(pat) {
                    *t = x[i];
                }
                let xt = &mut x[s0..s1];
                let mut j = 0;
                while j + 4 <= c {
                    let d = dot4::<FMA>(
                        [
                            &ls[j * nr + c..(j + 1) * nr],
                            &ls[(j + 1) * nr + c..(j + 2) * nr],
                            &ls[(j + 2) * nr + c..(j + 3) * nr],
                            &ls[(j + 3) * nr + c..(j + 4) * nr],
                        ],
                        tmp,
                    );
                    for k in 0..4 {
                        xt[j + k] -= d[k];
                    }
                    j += 4;
                }
                while j < c {
                    xt[j] -= dot16::<FMA>(&ls[j * nr + c..(j + 1) * nr], tmp);
                    j += 1;
                }
            }
            let xt = &mut x[s0..s1];
            for j in (0..c).rev() {
                let col = &ls[j * nr..j * nr + c];
                let acc = dot16::<FMA>(&col[j + 1..], &xt[j + 1..]);
                xt[j] = (xt[j] - acc) / col[j];
            }
        }
    }
}

/// a b + c, fused when the hardware has it (a software fma would be far slower).
#[inline(always)]
fn fmadd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Four dot products of columns with one vector, sharing its loads (sixteen partial sums
/// each, one vector register per column).
#[inline(always)]
fn dot4<const FMA: bool>(cols: [&[f32]; 4], b: &[f32]) -> [f32; 4] {
    let n = b.len();
    let [c0, c1, c2, c3] = cols.map(|c| &c[..n]);
    let (mut a0, mut a1, mut a2, mut a3) = ([0.0f32; 16], [0.0f32; 16], [0.0f32; 16], [0.0f32; 16]);
    let chunks = n / 16;
    for k in 0..chunks {
        let r = 16 * k..16 * k + 16;
        let (bk, k0, k1, k2, k3) = (&b[r.clone()], &c0[r.clone()], &c1[r.clone()], &c2[r.clone()], &c3[r]);
        for i in 0..16 {
            a0[i] = fmadd::<FMA>(k0[i], bk[i], a0[i]);
            a1[i] = fmadd::<FMA>(k1[i], bk[i], a1[i]);
            a2[i] = fmadd::<FMA>(k2[i], bk[i], a2[i]);
            a3[i] = fmadd::<FMA>(k3[i], bk[i], a3[i]);
        }
    }
    let mut out = [hsum16(&a0), hsum16(&a1), hsum16(&a2), hsum16(&a3)];
    for i in 16 * chunks..n {
        out[0] = fmadd::<FMA>(c0[i], b[i], out[0]);
        out[1] = fmadd::<FMA>(c1[i], b[i], out[1]);
        out[2] = fmadd::<FMA>(c2[i], b[i], out[2]);
        out[3] = fmadd::<FMA>(c3[i], b[i], out[3]);
    }
    out
}

#[inline(always)]
fn hsum16(a: &[f32; 16]) -> f32 {
    let mut h = [0.0f32; 8];
    for i in 0..8 {
        h[i] = a[i] + a[i + 8];
    }
    ((h[0] + h[4]) + (h[1] + h[5])) + ((h[2] + h[6]) + (h[3] + h[7]))
}

/// Dot product with sixteen partial sums (vectorisable without reassociation licence).
#[inline(always)]
fn dot16<const FMA: bool>(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 16];
    let mut ac = a.chunks_exact(16);
    let mut bc = b.chunks_exact(16);
    for (ak, bk) in (&mut ac).zip(&mut bc) {
        for i in 0..16 {
            acc[i] = fmadd::<FMA>(ak[i], bk[i], acc[i]);
        }
    }
    let mut s = 0.0;
    for (x, y) in ac.remainder().iter().zip(bc.remainder()) {
        s = fmadd::<FMA>(*x, *y, s);
    }
    hsum16(&acc) + s
}

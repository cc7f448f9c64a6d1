//! Observation rows stored by their non-zero inputs, and the first layer of φ_o over them.
//!
//! An observation is one-hot grid channels: of the `frames × obs_dim` inputs of a row
//! (825 for 3 frames of a 5 × 5 × 11 view) a few dozen are set. [`SparseRows`] keeps only
//! their positions (and their values where one is not 1), a dozen times less than the
//! dense `f32` rows: the rollout, the churn probe set and the minibatches of the PPO
//! update read them. [`gather_sum`] and [`scatter_grad`] are the first layer's forward
//! pass (a sum of the weight rows of the non-zero inputs, as in [`crate::fastnet`]) and
//! its weight gradient (each row's output gradient added to the weight rows of its
//! inputs): a dozen times fewer multiply-adds than the dense matmuls. libtorch's own
//! sparse routes (`embedding_bag`, `index_select` + `index_add`, sparse COO or CSR
//! matmuls) are exact too, but on one CPU thread at these sizes they are slower than the
//! dense matmul (sorting the indices, or one dispatched add per index), and several times
//! slower than these loops.

use crate::fastnet::nonzeros;
use crate::{Error, Result};

/// Rows of `cols` inputs, by their non-zero entries: row `r` is the entries
/// `starts[r]..starts[r + 1]` of `idx` (the positions, ascending) and of `vals` (the
/// values; `vals` stays empty while every stored value is exactly 1, the one-hot case).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SparseRows {
    cols: usize,
    starts: Vec<usize>,
    idx: Vec<u32>,
    vals: Vec<f32>,
}

impl SparseRows {
    /// No rows of `cols` inputs yet (an error if a position would not fit a `u32`).
    pub fn new(cols: usize) -> Result<Self> {
        if u32::try_from(cols).is_err() {
            return Err(Error::Config(format!(
                "{cols} inputs per row: the sparse rows index at most 2^32"
            )));
        }
        Ok(Self {
            cols,
            starts: vec![0],
            idx: Vec::new(),
            vals: Vec::new(),
        })
    }

    /// The rows of `dense` (row-major, `cols` per row; a length that is not a multiple of
    /// `cols` is an error).
    pub fn from_dense(dense: &[f32], cols: usize) -> Result<Self> {
        let mut s = Self::new(cols)?;
        if cols == 0 && !dense.is_empty() || cols > 0 && !dense.len().is_multiple_of(cols) {
            return Err(Error::Config(format!(
                "{} values are not whole rows of {cols}",
                dense.len()
            )));
        }
        s.push_dense(dense);
        Ok(s)
    }

    /// Inputs per row.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.starts.len().saturating_sub(1)
    }

    /// Number of stored (non-zero) entries.
    pub fn nnz(&self) -> usize {
        self.idx.len()
    }

    /// Whether every stored value is 1 (no values are kept then).
    pub fn is_binary(&self) -> bool {
        self.vals.is_empty()
    }

    /// Appends the rows of `dense` (row-major, `cols` per row; a trailing part row is
    /// ignored). Entries that are not 0 are kept, NaN included, as the dense layer would
    /// see them; -0.0 is zero.
    pub fn push_dense(&mut self, dense: &[f32]) {
        if self.cols == 0 {
            return;
        }
        for row in dense.chunks_exact(self.cols) {
            let base = self.idx.len();
            self.idx.resize(base + self.cols, 0);
            let n = nonzeros(row, &mut self.idx[base..]);
            self.idx.truncate(base + n);
            for k in base..base + n {
                let v = row[self.idx[k] as usize];
                if v != 1.0 || !self.vals.is_empty() {
                    // From the first value that is not 1 on, every entry keeps its value
                    // (the earlier ones were all 1; a no-op resize after that).
                    self.vals.resize(k, 1.0);
                    self.vals.push(v);
                }
            }
            self.starts.push(self.idx.len());
        }
    }

    /// Drops every row (keeps the capacity).
    pub fn clear(&mut self) {
        self.starts.truncate(1);
        self.idx.clear();
        self.vals.clear();
    }

    /// Row `r`'s positions and, unless they are all 1, its values; `None` past the end.
    pub fn row(&self, r: usize) -> Option<(&[u32], Option<&[f32]>)> {
        let (&a, &b) = (self.starts.get(r)?, self.starts.get(r + 1)?);
        let vals = (!self.vals.is_empty()).then(|| &self.vals[a..b]);
        Some((&self.idx[a..b], vals))
    }

    /// The value of entry `k` of the stored entries.
    #[inline(always)]
    fn value(&self, k: usize) -> f32 {
        if self.vals.is_empty() {
            1.0
        } else {
            self.vals[k]
        }
    }

    /// The first `k` rows (all of them if there are fewer).
    pub fn head(&self, k: usize) -> Self {
        let k = k.min(self.rows());
        let end = self.starts[k];
        Self {
            cols: self.cols,
            starts: self.starts[..=k].to_vec(),
            idx: self.idx[..end].to_vec(),
            vals: if self.vals.is_empty() {
                Vec::new()
            } else {
                self.vals[..end].to_vec()
            },
        }
    }

    /// The rows as dense `rows × cols` values.
    pub fn to_dense(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.rows() * self.cols];
        for r in 0..self.rows() {
            for k in self.starts[r]..self.starts[r + 1] {
                out[r * self.cols + self.idx[k] as usize] = self.value(k);
            }
        }
        out
    }

    /// Checks that every entry of `select` names a row; returns them as indices.
    pub fn check_rows(&self, select: &[i64]) -> Result<Vec<usize>> {
        let n = self.rows();
        select
            .iter()
            .map(|&r| {
                usize::try_from(r)
                    .ok()
                    .filter(|&r| r < n)
                    .ok_or_else(|| Error::Config(format!("row {r} of {n} sparse rows")))
            })
            .collect()
    }

    /// The selected rows as the inputs of libtorch's `embedding_bag` (sum mode, offsets
    /// without the last one): positions, the offset of each row's first position, and the
    /// per-position values unless they are all 1.
    pub fn bags(&self, select: &[usize]) -> (Vec<i64>, Vec<i64>, Option<Vec<f32>>) {
        let total: usize = select
            .iter()
            .map(|&r| self.starts[r + 1] - self.starts[r])
            .sum();
        let mut idx = Vec::with_capacity(total);
        let mut offsets = Vec::with_capacity(select.len());
        let mut vals = (!self.vals.is_empty()).then(|| Vec::with_capacity(total));
        for &r in select {
            offsets.push(idx.len() as i64);
            let (a, b) = (self.starts[r], self.starts[r + 1]);
            idx.extend(self.idx[a..b].iter().map(|&i| i as i64));
            if let Some(v) = vals.as_mut() {
                v.extend_from_slice(&self.vals[a..b]);
            }
        }
        (idx, offsets, vals)
    }
}

/// The first layer's product over the rows `select` of `x` (without the bias):
/// `out[j] = Σ v · wt[i]` over row `select[j]`'s entries (position `i`, value `v`), with
/// `wt` the weights input-major (`cols × h`: the transpose of `nn::Linear`'s `[h, cols]`)
/// and `out` `select.len() × h`. Rows must be in range ([`SparseRows::check_rows`]).
pub fn gather_sum(x: &SparseRows, select: &[usize], wt: &[f32], h: usize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::fastnet::has_avx2() {
        // SAFETY: the CPU has AVX2 (`has_avx2`).
        return unsafe { gather_sum_avx2(x, select, wt, h, out) };
    }
    gather_sum_rows(x, select, wt, h, out)
}

/// [`gather_sum`] compiled for AVX2: the same operations in the same order (no fused
/// multiply-add), so the same bits, 8 floats an instruction.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn gather_sum_avx2(x: &SparseRows, select: &[usize], wt: &[f32], h: usize, out: &mut [f32]) {
    gather_sum_rows(x, select, wt, h, out)
}

#[inline(always)]
fn gather_sum_rows(x: &SparseRows, select: &[usize], wt: &[f32], h: usize, out: &mut [f32]) {
    debug_assert_eq!(wt.len(), x.cols * h);
    debug_assert_eq!(out.len(), select.len() * h);
    match h {
        32 => gather_fixed::<32>(x, select, wt, out),
        64 => gather_fixed::<64>(x, select, wt, out),
        _ => {
            for (o, &r) in out.chunks_exact_mut(h).zip(select) {
                o.fill(0.0);
                for k in x.starts[r]..x.starts[r + 1] {
                    let (i, v) = (x.idx[k] as usize, x.value(k));
                    for (a, &w) in o.iter_mut().zip(&wt[i * h..(i + 1) * h]) {
                        *a += v * w;
                    }
                }
            }
        }
    }
}

/// [`gather_sum`] for `h == N`: the accumulator stays in registers.
#[inline(always)]
fn gather_fixed<const N: usize>(x: &SparseRows, select: &[usize], wt: &[f32], out: &mut [f32]) {
    let (wt, _) = wt.as_chunks::<N>();
    let (out, _) = out.as_chunks_mut::<N>();
    for (o, &r) in out.iter_mut().zip(select) {
        let mut acc = [0.0f32; N];
        for k in x.starts[r]..x.starts[r + 1] {
            let (w, v) = (&wt[x.idx[k] as usize], x.value(k));
            for j in 0..N {
                acc[j] += v * w[j];
            }
        }
        *o = acc;
    }
}

/// The first layer's weight gradient: adds `v · g[j]` to `dwt[i]` for every entry
/// (position `i`, value `v`) of row `select[j]`, with `g` the gradient of the layer's
/// output (`select.len() × h`) and `dwt` input-major (`cols × h`, as `wt` in
/// [`gather_sum`]). Rows must be in range ([`SparseRows::check_rows`]).
pub fn scatter_grad(x: &SparseRows, select: &[usize], g: &[f32], h: usize, dwt: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::fastnet::has_avx2() {
        // SAFETY: the CPU has AVX2 (`has_avx2`).
        return unsafe { scatter_grad_avx2(x, select, g, h, dwt) };
    }
    scatter_grad_rows(x, select, g, h, dwt)
}

/// [`scatter_grad`] compiled for AVX2, with the same bits (as [`gather_sum_avx2`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn scatter_grad_avx2(x: &SparseRows, select: &[usize], g: &[f32], h: usize, dwt: &mut [f32]) {
    scatter_grad_rows(x, select, g, h, dwt)
}

#[inline(always)]
fn scatter_grad_rows(x: &SparseRows, select: &[usize], g: &[f32], h: usize, dwt: &mut [f32]) {
    debug_assert_eq!(dwt.len(), x.cols * h);
    debug_assert_eq!(g.len(), select.len() * h);
    match h {
        32 => scatter_fixed::<32>(x, select, g, dwt),
        64 => scatter_fixed::<64>(x, select, g, dwt),
        _ => {
            for (gr, &r) in g.chunks_exact(h).zip(select) {
                for k in x.starts[r]..x.starts[r + 1] {
                    let (i, v) = (x.idx[k] as usize, x.value(k));
                    for (d, &gj) in dwt[i * h..(i + 1) * h].iter_mut().zip(gr) {
                        *d += v * gj;
                    }
                }
            }
        }
    }
}

/// [`scatter_grad`] for `h == N`.
#[inline(always)]
fn scatter_fixed<const N: usize>(x: &SparseRows, select: &[usize], g: &[f32], dwt: &mut [f32]) {
    let (g, _) = g.as_chunks::<N>();
    let (dwt, _) = dwt.as_chunks_mut::<N>();
    for (gr, &r) in g.iter().zip(select) {
        for k in x.starts[r]..x.starts[r + 1] {
            let (d, v) = (&mut dwt[x.idx[k] as usize], x.value(k));
            for j in 0..N {
                d[j] += v * gr[j];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_avx2_and_portable_builds_give_the_same_bits() {
        // Rows of a dozen entries out of 50, some valued (not one-hot), over h = 32 and 7.
        let cols = 50;
        let mut dense = vec![0.0f32; 9 * cols];
        for (i, x) in dense.iter_mut().enumerate() {
            if (i * 7919) % 4 == 0 {
                *x = ((i % 5) as f32 - 1.5) * 0.37;
            }
        }
        let x = SparseRows::from_dense(&dense, cols).unwrap();
        let select = [0usize, 3, 8, 3];
        for h in [32usize, 7] {
            let wt: Vec<f32> = (0..cols * h)
                .map(|i| ((i * 31 % 97) as f32 - 48.0) / 41.0)
                .collect();
            let (mut a, mut b) = (vec![0.0; select.len() * h], vec![0.0; select.len() * h]);
            gather_sum(&x, &select, &wt, h, &mut a);
            gather_sum_rows(&x, &select, &wt, h, &mut b);
            assert_eq!(
                a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            let (mut da, mut db) = (vec![0.0; cols * h], vec![0.0; cols * h]);
            scatter_grad(&x, &select, &a, h, &mut da);
            scatter_grad_rows(&x, &select, &a, h, &mut db);
            assert_eq!(
                da.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                db.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            assert!(da.iter().any(|&v| v != 0.0));
        }
    }

    #[test]
    fn rows_round_trip_and_keep_values_only_when_needed() {
        let cols = 5;
        let dense = [
            0.0, 1.0, 0.0, 0.0, 1.0, // two ones
            0.0, 0.0, 0.0, 0.0, 0.0, // empty
            1.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let s = SparseRows::from_dense(&dense, cols).unwrap();
        assert_eq!((s.rows(), s.nnz(), s.is_binary()), (3, 3, true));
        assert_eq!(s.row(0), Some((&[1u32, 4][..], None)));
        assert_eq!(s.row(1), Some((&[][..], None)));
        assert_eq!(s.row(3), None);
        assert_eq!(s.to_dense(), dense);
        // A value that is not 1 makes every entry keep its value, the earlier ones too.
        let mut s2 = s.clone();
        s2.push_dense(&[0.0, 2.0, 0.0, -0.0, 1.0]);
        assert!(!s2.is_binary());
        assert_eq!(s2.row(0), Some((&[1u32, 4][..], Some(&[1.0f32, 1.0][..]))));
        assert_eq!(s2.row(3), Some((&[1u32, 4][..], Some(&[2.0f32, 1.0][..]))));
        assert_eq!(&s2.to_dense()[15..], &[0.0, 2.0, 0.0, 0.0, 1.0]);
        assert_eq!(s2.head(2).to_dense(), &dense[..10]);
        assert_eq!(s2.head(9).rows(), 4);
        let (idx, off, vals) = s2.bags(&[3, 1, 0]);
        assert_eq!((idx, off), (vec![1, 4, 1, 4], vec![0, 2, 2]));
        assert_eq!(vals, Some(vec![2.0, 1.0, 1.0, 1.0]));
        s2.clear();
        assert_eq!((s2.rows(), s2.nnz(), s2.is_binary()), (0, 0, true));
        // The very first entry is the first that is not 1.
        let first = [0.0, 4.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 5.0];
        let s3 = SparseRows::from_dense(&first, cols).unwrap();
        assert_eq!(s3.to_dense(), first);
        assert_eq!(s3.row(0), Some((&[1u32, 2][..], Some(&[4.0f32, 1.0][..]))));
        assert!(SparseRows::from_dense(&dense[..7], cols).is_err());
        assert!(s.check_rows(&[0, 2]).is_ok());
        assert!(s.check_rows(&[3]).is_err() && s.check_rows(&[-1]).is_err());
    }

    /// The kernels against the dense products they replace, at the fixed widths and the
    /// general one, with values that are not all 1.
    #[test]
    fn gather_and_scatter_equal_the_dense_products() {
        for h in [32usize, 64, 7] {
            let cols = 40;
            let rows = 6;
            let mut dense = vec![0.0f32; rows * cols];
            for (j, v) in dense.iter_mut().enumerate() {
                if (j * 7) % 11 == 3 {
                    *v = if j % 5 == 0 { 3.0 } else { 1.0 };
                }
            }
            // Row 2 is empty.
            dense[2 * cols..3 * cols].fill(0.0);
            let x = SparseRows::from_dense(&dense, cols).unwrap();
            let wt: Vec<f32> = (0..cols * h)
                .map(|i| ((i * 13) % 17) as f32 - 8.0)
                .collect();
            let select = [4usize, 2, 0, 4];
            let mut out = vec![1.0; select.len() * h];
            gather_sum(&x, &select, &wt, h, &mut out);
            let g: Vec<f32> = (0..select.len() * h)
                .map(|i| (i % 5) as f32 - 2.0)
                .collect();
            let mut dwt = vec![0.0; cols * h];
            scatter_grad(&x, &select, &g, h, &mut dwt);
            for (j, &r) in select.iter().enumerate() {
                for o in 0..h {
                    let want: f32 = (0..cols).map(|i| dense[r * cols + i] * wt[i * h + o]).sum();
                    assert_eq!(out[j * h + o], want, "h {h} row {r} out {o}");
                }
            }
            for i in 0..cols {
                for o in 0..h {
                    let want: f32 = select
                        .iter()
                        .enumerate()
                        .map(|(j, &r)| dense[r * cols + i] * g[j * h + o])
                        .sum();
                    assert_eq!(dwt[i * h + o], want, "h {h} input {i} out {o}");
                }
            }
        }
    }
}

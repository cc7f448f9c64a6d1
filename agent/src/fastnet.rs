//! A plain-`f32` copy of the [`crate::net::Policy`] for acting.
//!
//! At B ≤ 64 copies one forward pass of the policy is a dozen libtorch ops on tiny
//! tensors, and the dispatcher, allocation and tensor creation around them cost far more
//! than the arithmetic (docs/PERFORMANCE.md). Acting needs no gradients, so the learner
//! keeps this copy of the weights, refreshed from the `VarStore` after every update and
//! restore, and acts with it: a few hundred multiply-adds per input, no allocation.
//!
//! The observation and the discrete message input are mostly zeros (one-hot grid
//! channels, one-hot indices), so each dense layer runs as a sum of the weight rows of the
//! non-zero inputs, with the weights stored input-major. The results equal libtorch's up to
//! the order of float additions (≈1e-6 relative; checked in the tests below), so the
//! log-probabilities stored in the rollout agree with the ones the PPO update recomputes.
//! They do not depend on the CPU: the AVX2 build and the portable one give the same bits
//! (no fused multiply-add, no reassociation, tanh by our own polynomial, `exp` in f64).

use std::collections::HashMap;

use tch::Tensor;

use crate::net::{NetShape, SetShape};
use crate::sparse::SparseRows;
use crate::{Error, Result};

/// tanh by the rational approximation of Eigen (`ptanh_float`): a few ULP from the exact
/// value, and unlike libm's `tanhf` a handful of multiplies that the compiler vectorises
/// over a layer's outputs (libm's was 28% of an acting agent's CPU at B = 64).
#[inline(always)]
pub fn tanh_approx(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2 * A13 + A11;
    p = x2 * p + A9;
    p = x2 * p + A7;
    p = x2 * p + A5;
    p = x2 * p + A3;
    p = x2 * p + A1;
    p *= x;
    let mut q = x2 * B6 + B4;
    q = x2 * q + B2;
    q = x2 * q + B0;
    p / q
}

/// `a + x · w`: a multiply and an add, two roundings, in both builds. A fused
/// multiply-add would save an instruction in the AVX2 build but round once, so the two
/// builds (and machines with and without FMA) would give other bits.
#[inline(always)]
fn madd(a: f32, x: f32, w: f32) -> f32 {
    a + x * w
}

/// Bit `j` of the result is set iff `ch[j] != 0.0` (so also for NaN), for 16 entries.
/// On x86_64: four SSE compares, their all-ones or all-zeros lanes packed down to bytes
/// (signed saturation keeps -1 and 0) and one `pmovmskb`, 8 instructions in all. SSE2 is
/// in the baseline of every x86_64 CPU, so both builds of the passes use it; LLVM finds
/// nothing like it for the portable loop, about three instructions per entry.
#[inline(always)]
fn mask16(ch: &[f32; 16]) -> u32 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            _mm_castps_si128, _mm_cmpneq_ps, _mm_loadu_ps, _mm_movemask_epi8, _mm_packs_epi16,
            _mm_packs_epi32, _mm_setzero_ps,
        };
        let p = ch.as_ptr();
        // SAFETY: SSE2 is part of the x86_64 baseline; the four unaligned loads read
        // ch[0..4], ch[4..8], ch[8..12] and ch[12..16], all inside the array.
        unsafe {
            let z = _mm_setzero_ps();
            let ne = |k: usize| _mm_castps_si128(_mm_cmpneq_ps(_mm_loadu_ps(p.add(k)), z));
            let lo = _mm_packs_epi32(ne(0), ne(4));
            let hi = _mm_packs_epi32(ne(8), ne(12));
            _mm_movemask_epi8(_mm_packs_epi16(lo, hi)) as u32
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut m = 0u32;
        for (j, &v) in ch.iter().enumerate() {
            m |= ((v != 0.0) as u32) << j;
        }
        m
    }
}

/// Writes the positions of the non-zero entries of `x` to the front of `nz` and returns
/// how many there are. Sixteen entries at a time become a bit mask ([`mask16`]: a vector
/// compare, no branch per entry, which would mispredict on one-hot data); only the set
/// bits are visited.
#[inline(always)]
pub(crate) fn nonzeros(x: &[f32], nz: &mut [u32]) -> usize {
    const W: usize = 16;
    let mut n = 0;
    let (chunks, tail) = x.as_chunks::<W>();
    for (ci, ch) in chunks.iter().enumerate() {
        let mut m = mask16(ch);
        while m != 0 {
            nz[n] = (ci * W) as u32 + m.trailing_zeros();
            n += 1;
            m &= m - 1;
        }
    }
    let base = x.len() - tail.len();
    for (j, &v) in tail.iter().enumerate() {
        nz[n] = (base + j) as u32;
        n += (v != 0.0) as usize;
    }
    n
}

/// ScaleNorm of one row: r · z / ‖z‖ (‖z‖ at least 1e-6, as in [`crate::net::scale_norm`]).
#[inline(always)]
fn scale_row(z: &mut [f32], r: f32) {
    let norm = z.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
    z.iter_mut().for_each(|v| *v = *v / norm * r);
}

/// One linear layer, weights input-major (`wt[i * out + o]`).
#[derive(Clone, Debug, Default)]
struct Dense {
    wt: Vec<f32>,
    bias: Vec<f32>,
    n_in: usize,
    n_out: usize,
}

impl Dense {
    /// Copies `name.weight` ([out, in]) and `name.bias` ([out]) out of the variables.
    fn from_vars(
        vars: &HashMap<String, Tensor>,
        name: &str,
        n_in: usize,
        n_out: usize,
    ) -> Result<Self> {
        let get = |suffix: &str| -> Result<Vec<f32>> {
            let key = format!("{name}.{suffix}");
            let t = vars
                .get(&key)
                .ok_or_else(|| Error::Config(format!("policy has no parameter {key}")))?;
            Ok(Vec::<f32>::try_from(t.detach().flatten(0, -1))?)
        };
        let w = get("weight")?;
        let bias = get("bias")?;
        if w.len() != n_in * n_out || bias.len() != n_out {
            return Err(Error::Config(format!(
                "{name}: {} weights and {} biases, expected {n_out}×{n_in}",
                w.len(),
                bias.len()
            )));
        }
        let mut wt = vec![0.0; n_in * n_out];
        for o in 0..n_out {
            for i in 0..n_in {
                wt[i * n_out + o] = w[o * n_in + i];
            }
        }
        Ok(Self {
            wt,
            bias,
            n_in,
            n_out,
        })
    }

    /// `out = W x + b` for one row. `nz` is scratch of at least `n_in` entries: the
    /// non-zero inputs are listed first ([`nonzeros`]), then only their weight rows are
    /// added.
    #[inline(always)]
    fn forward(&self, x: &[f32], nz: &mut [u32], out: &mut [f32]) {
        debug_assert_eq!(x.len(), self.n_in);
        debug_assert_eq!(out.len(), self.n_out);
        let n = nonzeros(x, nz);
        self.sum_rows(&nz[..n], |_, i| x[i], out);
    }

    /// `out = W x + b` for one row given by its non-zero inputs: positions `rows` and
    /// their values `vals` (all 1 when `None`). The same sums as [`Dense::forward`] of the
    /// dense row, in the same order.
    #[inline(always)]
    fn forward_sparse(&self, rows: &[u32], vals: Option<&[f32]>, out: &mut [f32]) {
        debug_assert_eq!(out.len(), self.n_out);
        match vals {
            Some(v) => self.sum_rows(rows, |k, _| v[k], out),
            None => self.sum_rows(rows, |_, _| 1.0, out),
        }
    }

    /// `out = b + Σ x_i · W[i]` over the inputs `rows`, `value(k, i)` giving the value of
    /// the `k`-th of them, input `i`.
    #[inline(always)]
    fn sum_rows(&self, rows: &[u32], value: impl Fn(usize, usize) -> f32, out: &mut [f32]) {
        // The usual widths get a fixed-size accumulator, which stays in registers instead
        // of being loaded and stored for every input row (2–3× on this loop).
        match self.n_out {
            32 => self.rows_fixed::<32>(rows, value, out),
            64 => self.rows_fixed::<64>(rows, value, out),
            _ => {
                out.copy_from_slice(&self.bias);
                for (k, &i) in rows.iter().enumerate() {
                    let i = i as usize;
                    let xi = value(k, i);
                    let w = &self.wt[i * self.n_out..(i + 1) * self.n_out];
                    for (o, &wo) in out.iter_mut().zip(w) {
                        *o = madd(*o, xi, wo);
                    }
                }
            }
        }
    }

    /// [`Dense::sum_rows`] for `n_out == N`. The weights as rows of `N`: one bounds
    /// check per input row, none per weight.
    #[inline(always)]
    fn rows_fixed<const N: usize>(
        &self,
        rows: &[u32],
        value: impl Fn(usize, usize) -> f32,
        out: &mut [f32],
    ) {
        let mut acc = [0.0f32; N];
        acc.copy_from_slice(&self.bias[..N]);
        let (wt, _) = self.wt.as_chunks::<N>();
        for (k, &i) in rows.iter().enumerate() {
            let i = i as usize;
            let xi = value(k, i);
            let w = &wt[i];
            for o in 0..N {
                acc[o] = madd(acc[o], xi, w[o]);
            }
        }
        out[..N].copy_from_slice(&acc);
    }
}

/// A small output layer on a dense input (the actor and critic heads: every input is
/// non-zero, few outputs), weights output-major: one dot product per output.
#[derive(Clone, Debug, Default)]
struct Head {
    w: Vec<f32>,
    bias: Vec<f32>,
    n_in: usize,
}

impl Head {
    fn from_dense(d: &Dense) -> Self {
        let mut w = vec![0.0; d.n_in * d.n_out];
        for i in 0..d.n_in {
            for o in 0..d.n_out {
                w[o * d.n_in + i] = d.wt[i * d.n_out + o];
            }
        }
        Self {
            w,
            bias: d.bias.clone(),
            n_in: d.n_in,
        }
    }

    /// `out = W x + b`.
    #[inline(always)]
    fn forward(&self, x: &[f32], out: &mut [f32]) {
        debug_assert_eq!(x.len(), self.n_in);
        for ((o, row), &b) in out
            .iter_mut()
            .zip(self.w.chunks_exact(self.n_in))
            .zip(&self.bias)
        {
            *o = b + dot(row, x);
        }
    }
}

/// Dot product in eight independent lanes (so the compiler vectorises it without
/// reassociating floats itself).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 8;
    let mut acc = [0.0f32; L];
    let ((ca, ra), (cb, rb)) = (a.as_chunks::<L>(), b.as_chunks::<L>());
    for (x, y) in ca.iter().zip(cb) {
        for j in 0..L {
            acc[j] = madd(acc[j], x[j], y[j]);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s = madd(s, *x, *y);
    }
    s
}

/// Two tanh layers: the observation or message encoder.
#[derive(Clone, Debug, Default)]
struct Mlp {
    l1: Dense,
    l2: Dense,
}

impl Mlp {
    fn from_vars(
        vars: &HashMap<String, Tensor>,
        name: &str,
        n_in: usize,
        h: usize,
    ) -> Result<Self> {
        Ok(Self {
            l1: Dense::from_vars(vars, &format!("{name}.l1"), n_in, h)?,
            l2: Dense::from_vars(vars, &format!("{name}.l2"), h, h)?,
        })
    }

    /// `out = tanh(W2 tanh(W1 x + b1) + b2)`; `tmp` holds the first layer's output, `nz`
    /// is [`Dense::forward`]'s scratch.
    #[inline(always)]
    fn forward(&self, x: &[f32], nz: &mut [u32], tmp: &mut [f32], out: &mut [f32]) {
        self.l1.forward(x, nz, tmp);
        self.finish(nz, tmp, out);
    }

    /// [`Mlp::forward`] of a row given by its non-zero inputs (see [`Dense::forward_sparse`]).
    #[inline(always)]
    fn forward_sparse(
        &self,
        rows: &[u32],
        vals: Option<&[f32]>,
        nz: &mut [u32],
        tmp: &mut [f32],
        out: &mut [f32],
    ) {
        self.l1.forward_sparse(rows, vals, tmp);
        self.finish(nz, tmp, out);
    }

    /// The rest of the encoder after the first layer's sum in `tmp`.
    #[inline(always)]
    fn finish(&self, nz: &mut [u32], tmp: &mut [f32], out: &mut [f32]) {
        tmp.iter_mut().for_each(|v| *v = tanh_approx(*v));
        self.l2.forward(tmp, nz, out);
        out.iter_mut().for_each(|v| *v = tanh_approx(*v));
    }
}

/// The message encoder φ_m, as [`crate::net::Policy`]'s.
#[derive(Clone, Debug)]
enum MsgEnc {
    Concat(Mlp),
    Set {
        embed: Dense,
        mlp: Mlp,
        set: SetShape,
        /// Scratch: one sender's embedding and the pooled input (hidden + 1).
        e: Vec<f32>,
        pooled: Vec<f32>,
    },
}

impl MsgEnc {
    #[inline(always)]
    fn forward(&mut self, msg: &[f32], nz: &mut [u32], tmp: &mut [f32], out: &mut [f32]) {
        match self {
            MsgEnc::Concat(mlp) => mlp.forward(msg, nz, tmp, out),
            MsgEnc::Set {
                embed,
                mlp,
                set,
                e,
                pooled,
            } => {
                let (slot, group) = (set.slot as usize, set.group as usize);
                let h = e.len();
                pooled.iter_mut().for_each(|v| *v = 0.0);
                let mut heard = 0usize;
                for x in msg.chunks_exact(slot) {
                    if x.chunks_exact(group).all(|g| g[group - 1] > 0.5) {
                        continue;
                    }
                    embed.forward(x, nz, e);
                    for (p, &v) in pooled.iter_mut().zip(e.iter()) {
                        *p += tanh_approx(v);
                    }
                    heard += 1;
                }
                let n = heard.max(1) as f32;
                pooled[..h].iter_mut().for_each(|v| *v /= n);
                pooled[h] = (1.0 + heard as f64).ln() as f32;
                mlp.forward(pooled, nz, tmp, out);
            }
        }
    }
}

/// The acting copy of a policy. See the module documentation.
#[derive(Clone, Debug)]
pub struct ActNet {
    shape: NetShape,
    obs_enc: Mlp,
    msg_enc: Option<MsgEnc>,
    actor: Head,
    critic: Head,
    radius: Option<f32>,
    // Scratch for one row.
    nz: Vec<u32>,
    tmp: Vec<f32>,
    joint: Vec<f32>,
    logits: Vec<f32>,
    value: Vec<f32>,
    /// Run the passes compiled for AVX2 (8 floats per instruction instead of SSE2's 4):
    /// set when the CPU has it. Both builds compile the same code and keep the order and
    /// the rounding of every operation (no float is reassociated or fused), so they give
    /// the same bits (tested); `CLUSTERCOMM_SIMD=off` forces the portable one.
    wide: bool,
}

/// Whether this CPU runs the AVX2 build of the passes (it has AVX2, and
/// `CLUSTERCOMM_SIMD` is not `off`).
pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && crate::numerics::simd_allowed()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl ActNet {
    /// Copies the weights of a policy of `shape` out of its variables (as named by
    /// [`crate::net::Policy::new`]).
    pub fn from_vars(vars: &HashMap<String, Tensor>, shape: NetShape) -> Result<Self> {
        let h = shape.hidden as usize;
        let a = shape.actions as usize;
        let obs_enc = Mlp::from_vars(vars, "obs_enc", shape.obs_in as usize, h)?;
        let msg_enc = (shape.msg_in > 0)
            .then(|| -> Result<MsgEnc> {
                Ok(match shape.set {
                    None => {
                        MsgEnc::Concat(Mlp::from_vars(vars, "msg_enc", shape.msg_in as usize, h)?)
                    }
                    Some(set) => MsgEnc::Set {
                        embed: Dense::from_vars(vars, "msg_enc.embed", set.slot as usize, h)?,
                        mlp: Mlp::from_vars(vars, "msg_enc", h + 1, h)?,
                        set,
                        e: vec![0.0; h],
                        pooled: vec![0.0; h + 1],
                    },
                })
            })
            .transpose()?;
        let joint = if msg_enc.is_some() { 2 * h } else { h };
        let actor = Head::from_dense(&Dense::from_vars(vars, "actor", joint, a)?);
        let critic = Head::from_dense(&Dense::from_vars(vars, "critic", joint, 1)?);
        let radius = if shape.spherical {
            let r = vars
                .get("scale_norm.r")
                .ok_or_else(|| Error::Config("policy has no parameter scale_norm.r".into()))?;
            Some(r.detach().double_value(&[0]) as f32)
        } else {
            None
        };
        Ok(Self {
            shape,
            obs_enc,
            msg_enc,
            actor,
            critic,
            radius,
            nz: vec![0; (shape.obs_in.max(shape.msg_in) as usize).max(joint + 1)],
            tmp: vec![0.0; h],
            joint: vec![0.0; joint],
            logits: vec![0.0; a],
            value: vec![0.0; 1],
            wide: has_avx2(),
        })
    }

    /// Whether the passes run in their AVX2 build (the CPU has it and it is allowed).
    pub fn wide(&self) -> bool {
        self.wide
    }

    /// Allows (the default, where the CPU has it) or forbids the AVX2 build of the
    /// passes; for benchmarks and tests. It cannot be switched on where the CPU lacks it.
    pub fn set_wide(&mut self, allowed: bool) {
        self.wide = allowed && has_avx2();
    }

    /// The shape it was built for.
    pub fn shape(&self) -> NetShape {
        self.shape
    }

    /// φ_o alone (after ScaleNorm in the spherical mode) over `rows` rows of `obs`
    /// (rows × obs_in) into `z` (rows × hidden): the representations a codebook refit
    /// clusters.
    pub fn encode(&mut self, obs: &[f32], rows: usize, z: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.wide {
            // SAFETY: `wide` is only ever true where the CPU has AVX2 (`has_avx2`).
            return unsafe { self.encode_wide(obs, rows, z) };
        }
        self.encode_rows(obs, rows, z)
    }

    /// [`ActNet::encode`] of rows stored by their non-zero inputs (`obs.cols()` must be
    /// the network's obs_in), into `z` (`obs.rows()` × hidden): the same sums as
    /// [`ActNet::encode`] of the dense rows, so the same representations.
    pub fn encode_sparse(&mut self, obs: &SparseRows, z: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.wide {
            // SAFETY: `wide` is only ever true where the CPU has AVX2 (`has_avx2`).
            return unsafe { self.encode_sparse_wide(obs, z) };
        }
        self.encode_sparse_rows(obs, z)
    }

    /// [`ActNet::encode_sparse`] compiled for AVX2, like [`ActNet::encode_wide`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn encode_sparse_wide(&mut self, obs: &SparseRows, z: &mut [f32]) {
        self.encode_sparse_rows(obs, z)
    }

    #[inline(always)]
    fn encode_sparse_rows(&mut self, obs: &SparseRows, z: &mut [f32]) {
        let h = self.shape.hidden as usize;
        debug_assert_eq!(obs.cols(), self.shape.obs_in as usize);
        debug_assert_eq!(z.len(), obs.rows() * h);
        for (c, zc) in z.chunks_exact_mut(h).enumerate() {
            let Some((rows, vals)) = obs.row(c) else {
                break;
            };
            self.obs_enc
                .forward_sparse(rows, vals, &mut self.nz, &mut self.tmp, zc);
            if let Some(r) = self.radius {
                scale_row(zc, r);
            }
        }
    }

    /// [`ActNet::encode`] compiled for AVX2 (its callees are all
    /// `#[inline(always)]`), with fused multiply-adds.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn encode_wide(&mut self, obs: &[f32], rows: usize, z: &mut [f32]) {
        self.encode_rows(obs, rows, z)
    }

    #[inline(always)]
    fn encode_rows(&mut self, obs: &[f32], rows: usize, z: &mut [f32]) {
        let h = self.shape.hidden as usize;
        let oi = self.shape.obs_in as usize;
        debug_assert_eq!(obs.len(), rows * oi);
        for c in 0..rows {
            let zc = &mut z[c * h..(c + 1) * h];
            self.obs_enc
                .forward(&obs[c * oi..(c + 1) * oi], &mut self.nz, &mut self.tmp, zc);
            if let Some(r) = self.radius {
                scale_row(zc, r);
            }
        }
    }

    /// Forward pass over `copies` rows: `obs` (copies × obs_in), `msg` (copies × msg_in, or
    /// empty without a message encoder). Writes the representation φ_o (copies × hidden,
    /// after ScaleNorm in the spherical mode), the action probabilities (copies × |A|) and
    /// the values (copies).
    pub fn forward(
        &mut self,
        obs: &[f32],
        msg: &[f32],
        copies: usize,
        z: &mut [f32],
        probs: &mut [f32],
        values: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.wide {
            // SAFETY: `wide` is only ever true where the CPU has AVX2 (`has_avx2`).
            return unsafe { self.forward_wide(obs, msg, copies, z, probs, values) };
        }
        self.forward_rows(obs, msg, copies, z, probs, values)
    }

    /// [`ActNet::forward`] compiled for AVX2, like [`ActNet::encode_wide`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn forward_wide(
        &mut self,
        obs: &[f32],
        msg: &[f32],
        copies: usize,
        z: &mut [f32],
        probs: &mut [f32],
        values: &mut [f32],
    ) {
        self.forward_rows(obs, msg, copies, z, probs, values)
    }

    #[inline(always)]
    fn forward_rows(
        &mut self,
        obs: &[f32],
        msg: &[f32],
        copies: usize,
        z: &mut [f32],
        probs: &mut [f32],
        values: &mut [f32],
    ) {
        let h = self.shape.hidden as usize;
        let a = self.shape.actions as usize;
        let oi = self.shape.obs_in as usize;
        let mi = self.shape.msg_in as usize;
        debug_assert_eq!(obs.len(), copies * oi);
        debug_assert_eq!(msg.len(), copies * mi);
        self.encode_rows(obs, copies, z);
        for c in 0..copies {
            self.joint[..h].copy_from_slice(&z[c * h..(c + 1) * h]);
            if let Some(enc) = &mut self.msg_enc {
                let (_, m_out) = self.joint.split_at_mut(h);
                enc.forward(
                    &msg[c * mi..(c + 1) * mi],
                    &mut self.nz,
                    &mut self.tmp,
                    m_out,
                );
            }
            self.actor.forward(&self.joint, &mut self.logits);
            self.critic.forward(&self.joint, &mut self.value);
            values[c] = self.value[0];
            let max = self
                .logits
                .iter()
                .copied()
                .fold(f32::NEG_INFINITY, f32::max);
            let pc = &mut probs[c * a..(c + 1) * a];
            let mut sum = 0.0;
            for (p, &l) in pc.iter_mut().zip(&self.logits) {
                // In f64: libm's `expf` has other code paths on other CPUs and libm
                // versions; the f32 rounding of the double `exp` is the same everywhere.
                *p = ((l - max) as f64).exp() as f32;
                sum += *p;
            }
            pc.iter_mut().for_each(|p| *p /= sum);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::{with_torch_rng, Policy};
    use tch::{nn, Device, Kind};

    /// Random sparse inputs like the real ones: small integers, mostly zero.
    fn sparse(n: usize) -> Tensor {
        let keep = Tensor::rand([n as i64], (Kind::Float, Device::Cpu)).lt(0.15);
        let vals = Tensor::randint(4, [n as i64], (Kind::Float, Device::Cpu));
        vals * keep.to_kind(Kind::Float)
    }

    fn check(shape: NetShape, dense_msg: bool) {
        let b = 7usize;
        let vs = nn::VarStore::new(Device::Cpu);
        let (policy, obs, msg) = with_torch_rng(3, || {
            let policy = Policy::new(&vs.root(), shape);
            // Non-zero biases, so a bias mix-up cannot hide.
            tch::no_grad(|| {
                for (_, mut v) in vs.variables() {
                    let noise = Tensor::randn(v.size(), (Kind::Float, Device::Cpu)) * 0.1;
                    let _ = v.g_add_(&noise);
                }
            });
            let obs = sparse(b * shape.obs_in as usize).view([b as i64, shape.obs_in]);
            let msg = if dense_msg {
                Tensor::randn([b as i64, shape.msg_in], (Kind::Float, Device::Cpu))
            } else {
                sparse(b * shape.msg_in as usize).view([b as i64, shape.msg_in])
            };
            (policy, obs, msg)
        });
        let (z_t, p_t, v_t) = tch::no_grad(|| {
            let z = policy.encode_obs(&obs);
            let m = (shape.msg_in > 0).then(|| msg.shallow_clone());
            let (logits, v) = policy.heads(&z, m.as_ref());
            (z, logits.softmax(-1, Kind::Float), v)
        });
        let want_z: Vec<f32> = Vec::try_from(z_t.flatten(0, 1)).unwrap();
        let want_p: Vec<f32> = Vec::try_from(p_t.flatten(0, 1)).unwrap();
        let want_v: Vec<f32> = Vec::try_from(v_t).unwrap();

        let mut net = ActNet::from_vars(&vs.variables(), shape).unwrap();
        let obs_v: Vec<f32> = Vec::try_from(obs.flatten(0, 1)).unwrap();
        let msg_v: Vec<f32> = if shape.msg_in > 0 {
            Vec::try_from(msg.flatten(0, 1)).unwrap()
        } else {
            Vec::new()
        };
        let h = shape.hidden as usize;
        let a = shape.actions as usize;
        let (mut z, mut p, mut v) = (vec![0.0; b * h], vec![0.0; b * a], vec![0.0; b]);
        net.forward(&obs_v, &msg_v, b, &mut z, &mut p, &mut v);
        let close = |x: &[f32], y: &[f32], what: &str| {
            assert_eq!(x.len(), y.len());
            for (i, (a, b)) in x.iter().zip(y).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                    "{what}[{i}]: fast {a} vs libtorch {b}"
                );
            }
        };
        close(&z, &want_z, "z");
        let mut z_only = vec![0.0; b * h];
        net.encode(&obs_v, b, &mut z_only);
        assert_eq!(z_only, z, "encode and forward give the same representation");
        let rows = SparseRows::from_dense(&obs_v, shape.obs_in as usize).unwrap();
        let mut z_sparse = vec![0.0; b * h];
        net.encode_sparse(&rows, &mut z_sparse);
        assert_eq!(
            z_sparse, z,
            "encode_sparse and encode give the same representation"
        );
        // The AVX2 and the SSE2 builds give the same bits (where this CPU has AVX2; else
        // both calls take the same path).
        let wide = net.wide();
        net.set_wide(false);
        let (mut z2, mut p2, mut v2) = (vec![0.0; b * h], vec![0.0; b * a], vec![0.0; b]);
        net.forward(&obs_v, &msg_v, b, &mut z2, &mut p2, &mut v2);
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&z2), bits(&z), "narrow vs wide z");
        assert_eq!(bits(&p2), bits(&p), "narrow vs wide probs");
        assert_eq!(bits(&v2), bits(&v), "narrow vs wide values");
        net.set_wide(true);
        assert_eq!(net.wide(), wide, "set_wide(true) restores what the CPU has");
        close(&p, &want_p, "probs");
        close(&v, &want_v, "values");
        // Not trivially equal: the rows differ.
        assert!(z[..h] != z[h..2 * h]);
    }

    #[test]
    fn equals_libtorch_with_the_set_encoder() {
        // Three senders of two indices over K = 4 (one-hot groups of 5), and two senders of
        // 6-float vectors plus their flag.
        for (set, senders, dense) in [
            (SetShape { slot: 10, group: 5 }, 3, false),
            (SetShape { slot: 7, group: 7 }, 2, true),
        ] {
            check(
                NetShape {
                    obs_in: 40,
                    msg_in: senders * set.slot,
                    hidden: 16,
                    actions: 5,
                    spherical: false,
                    set: Some(set),
                },
                dense,
            );
        }
    }

    #[test]
    fn equals_libtorch_without_messages() {
        check(
            NetShape {
                obs_in: 825,
                msg_in: 0,
                hidden: 32,
                actions: 5,
                spherical: false,
                set: None,
            },
            false,
        );
    }

    #[test]
    fn equals_libtorch_with_discrete_messages() {
        check(
            NetShape {
                obs_in: 90,
                msg_in: 27,
                hidden: 32,
                actions: 6,
                spherical: false,
                set: None,
            },
            false,
        );
    }

    #[test]
    fn equals_libtorch_spherical_and_vector_messages() {
        check(
            NetShape {
                obs_in: 60,
                msg_in: 33,
                hidden: 16,
                actions: 4,
                spherical: true,
                set: None,
            },
            true,
        );
    }

    #[test]
    fn equals_libtorch_at_hidden_64() {
        // The other fixed-width accumulator (32 is the default; 16 and 8 take the
        // general loop).
        check(
            NetShape {
                obs_in: 200,
                msg_in: 18,
                hidden: 64,
                actions: 5,
                spherical: false,
                set: None,
            },
            false,
        );
    }

    #[test]
    fn nonzeros_lists_every_non_zero_in_order() {
        for len in [0usize, 1, 15, 16, 17, 33, 825] {
            let x: Vec<f32> = (0..len)
                .map(|i| {
                    if i % 7 == 3 || i % 16 == 15 {
                        (i % 5) as f32 - 2.0
                    } else {
                        0.0
                    }
                })
                .collect();
            let want: Vec<u32> = (0..len as u32).filter(|&i| x[i as usize] != 0.0).collect();
            let mut nz = vec![0u32; len];
            let n = nonzeros(&x, &mut nz);
            assert_eq!(&nz[..n], &want[..], "len {len}");
        }
        // -0.0 is zero; NaN, infinity and subnormals are not: in the tail and in the
        // vector compares of the 16-entry chunks alike.
        let mut nz = vec![0u32; 3];
        assert_eq!(nonzeros(&[-0.0, f32::NAN, 0.0], &mut nz), 1);
        assert_eq!(nz[0], 1);
        let mut x = vec![0.0f32; 32];
        x[2] = -0.0;
        x[5] = f32::NAN;
        x[12] = 1e-40;
        x[20] = f32::NEG_INFINITY;
        x[31] = 1.0;
        let mut nz = vec![0u32; 32];
        let n = nonzeros(&x, &mut nz);
        assert_eq!(&nz[..n], &[5, 12, 20, 31]);
    }

    #[test]
    fn tanh_approx_is_within_a_few_ulp() {
        let mut worst = 0f32;
        let mut x = -12.0f32;
        while x < 12.0 {
            let (a, b) = (tanh_approx(x), x.tanh());
            worst = worst.max((a - b).abs() / b.abs().max(1e-30));
            x += 1e-3;
        }
        for x in [0.0f32, 1e-8, -1e-8, 1e-4, f32::MAX, f32::MIN] {
            let (a, b) = (tanh_approx(x), x.tanh());
            assert!(
                (a - b).abs() <= 1e-6 * b.abs().max(1e-30) + 1e-12,
                "{x}: {a} vs {b}"
            );
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
    }

    #[test]
    fn a_missing_parameter_is_an_error() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = NetShape {
            obs_in: 4,
            msg_in: 0,
            hidden: 8,
            actions: 3,
            spherical: false,
            set: None,
        };
        let _ = with_torch_rng(0, || Policy::new(&vs.root(), shape));
        let with_msg = NetShape { msg_in: 5, ..shape };
        let err = ActNet::from_vars(&vs.variables(), with_msg).unwrap_err();
        assert!(err.to_string().contains("msg_enc.l1.weight"), "{err}");
    }
}

//! The policy's forward and backward pass on the host, for the PPO update on the CPU.
//!
//! The network is small (a 32-wide hidden layer, a handful of actions) and a minibatch's
//! libtorch graph is two dozen operators whose dispatch costs as much as their arithmetic;
//! its GEMMs are MKL's, whose pinned `COMPATIBLE` branch is slow. Here every layer is a
//! loop of our own over the minibatch's rows, in a fixed order of operations with no
//! fused multiply-add and no reassociation (the AVX2 build gives the portable build's
//! bits), so the update's floats are the same on every CPU without MKL.
//!
//! It covers the paper's network: φ_o (a sparse first layer, then a dense one, tanh, and
//! ScaleNorm in the spherical mode), the concatenating message encoder, and the heads.
//! The set encoder (`--msg-encoder set`) and the update on another device keep libtorch's
//! path ([`crate::net::Policy::encode_obs_sparse`]). The gradients are held to libtorch's
//! autograd by a test, and added to the parameters' `.grad` as a backward pass would.

use tch::Tensor;

use crate::fastnet::{has_avx2, tanh_approx};
use crate::net::Policy;
use crate::sparse::{gather_sum, scatter_grad, SparseRows};
use crate::{Error, Result};

/// One dense layer's weights on the host, in both layouts (so that every product is an
/// `axpy` over contiguous rows, which vectorises without reassociating a sum).
#[derive(Debug, Default)]
struct Layer {
    /// `[out, in]`, libtorch's layout.
    w: Vec<f32>,
    /// `[in, out]`.
    wt: Vec<f32>,
    b: Vec<f32>,
    n_in: usize,
    n_out: usize,
}

impl Layer {
    fn of(ws: &Tensor, bs: Option<&Tensor>) -> Result<Self> {
        let size = ws.size();
        let (n_out, n_in) = match size.as_slice() {
            [o, i] => (*o as usize, *i as usize),
            _ => return Err(Error::Config(format!("a weight of shape {size:?}"))),
        };
        let w = Vec::<f32>::try_from(ws.detach().contiguous().flatten(0, -1))?;
        let mut wt = vec![0.0; w.len()];
        for o in 0..n_out {
            for i in 0..n_in {
                wt[i * n_out + o] = w[o * n_in + i];
            }
        }
        let b = match bs {
            Some(b) => Vec::<f32>::try_from(b.detach())?,
            None => return Err(Error::Config("a layer without bias".into())),
        };
        Ok(Self {
            w,
            wt,
            b,
            n_in,
            n_out,
        })
    }

    /// `y = b + Σ_i x[i] · Wᵀ[i]` (inputs that are exactly 0 add nothing and are skipped).
    #[inline(always)]
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        y.copy_from_slice(&self.b);
        for (i, &xi) in x.iter().enumerate() {
            if xi != 0.0 {
                axpy(y, xi, &self.wt[i * self.n_out..(i + 1) * self.n_out]);
            }
        }
    }

    /// For one row: `dW += dy ⊗ x`, `db += dy`, and `dx = Σ_o dy[o] · W[o]` where asked.
    #[inline(always)]
    fn backward(&self, x: &[f32], dy: &[f32], g: &mut LayerGrad, dx: Option<&mut [f32]>) {
        for (o, &d) in dy.iter().enumerate() {
            if d != 0.0 {
                axpy(&mut g.w[o * self.n_in..(o + 1) * self.n_in], d, x);
            }
        }
        axpy(&mut g.b, 1.0, dy);
        if let Some(dx) = dx {
            dx.fill(0.0);
            for (o, &d) in dy.iter().enumerate() {
                if d != 0.0 {
                    axpy(dx, d, &self.w[o * self.n_in..(o + 1) * self.n_in]);
                }
            }
        }
    }
}

/// `y += a · x`, element by element (a multiply and an add, two roundings).
#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

/// A dense layer's gradients, in libtorch's layout.
#[derive(Debug, Default)]
struct LayerGrad {
    w: Vec<f32>,
    b: Vec<f32>,
}

impl LayerGrad {
    fn zeros(l: &Layer) -> Self {
        Self {
            w: vec![0.0; l.w.len()],
            b: vec![0.0; l.b.len()],
        }
    }
}

/// The network's weights on the host and the activations of the last forward pass.
#[derive(Debug)]
pub struct HostNet {
    /// φ_o's first layer: `[in, hidden]` (input-major, for the sparse sums) and its bias.
    l1_wt: Vec<f32>,
    l1_b: Vec<f32>,
    l2: Layer,
    msg: Option<(Layer, Layer)>,
    actor: Layer,
    critic: Layer,
    radius: Option<f32>,
    hidden: usize,
    obs_in: usize,
    msg_in: usize,
    actions: usize,
    // The last forward pass, per row.
    rows: Vec<usize>,
    a1: Vec<f32>,
    y: Vec<f32>,
    norm: Vec<f32>,
    m1: Vec<f32>,
    joint: Vec<f32>,
}

impl HostNet {
    /// Whether `p` is a network this pass covers (on the CPU, without the set encoder).
    pub fn covers(p: &Policy) -> bool {
        p.shape.set.is_none() && p.on_cpu()
    }

    /// The weights of `p` now (call it after every optimiser step).
    pub fn of(p: &Policy) -> Result<Self> {
        let parts = p.parts();
        let l1 = Layer::of(parts.l1.0, parts.l1.1)?;
        let msg = match parts.msg {
            Some((a, b)) => Some((Layer::of(a.0, a.1)?, Layer::of(b.0, b.1)?)),
            None => None,
        };
        let radius = match parts.radius {
            Some(r) => Some(Vec::<f32>::try_from(r.detach())?[0]),
            None => None,
        };
        Ok(Self {
            l1_wt: l1.wt,
            l1_b: l1.b,
            l2: Layer::of(parts.l2.0, parts.l2.1)?,
            msg,
            actor: Layer::of(parts.actor.0, parts.actor.1)?,
            critic: Layer::of(parts.critic.0, parts.critic.1)?,
            radius,
            hidden: p.shape.hidden as usize,
            obs_in: p.shape.obs_in as usize,
            msg_in: p.shape.msg_in as usize,
            actions: p.shape.actions as usize,
            rows: Vec::new(),
            a1: Vec::new(),
            y: Vec::new(),
            norm: Vec::new(),
            m1: Vec::new(),
            joint: Vec::new(),
        })
    }

    /// Logits (`rows × actions`) and values of the rows `rows` of `obs`, with `msg` their
    /// message inputs (`rows × msg_in`, empty without a message encoder). Keeps what
    /// [`HostNet::backward`] needs.
    pub fn forward(
        &mut self,
        obs: &SparseRows,
        rows: &[usize],
        msg: &[f32],
        logits: &mut [f32],
        values: &mut [f32],
    ) -> Result<()> {
        if obs.cols() != self.obs_in || msg.len() != rows.len() * self.msg_in {
            return Err(Error::Config(format!(
                "host pass of {} inputs and {} message inputs for a network of {} and {}",
                obs.cols(),
                msg.len() / rows.len().max(1),
                self.obs_in,
                self.msg_in
            )));
        }
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: the CPU has AVX2 (`has_avx2`).
            unsafe { self.forward_avx2(obs, rows, msg, logits, values) };
            return Ok(());
        }
        self.forward_rows(obs, rows, msg, logits, values);
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn forward_avx2(
        &mut self,
        obs: &SparseRows,
        rows: &[usize],
        msg: &[f32],
        logits: &mut [f32],
        values: &mut [f32],
    ) {
        self.forward_rows(obs, rows, msg, logits, values)
    }

    #[inline(always)]
    fn forward_rows(
        &mut self,
        obs: &SparseRows,
        rows: &[usize],
        msg: &[f32],
        logits: &mut [f32],
        values: &mut [f32],
    ) {
        let (h, n, a) = (self.hidden, rows.len(), self.actions);
        let j = if self.msg.is_some() { 2 * h } else { h };
        self.rows.clear();
        self.rows.extend_from_slice(rows);
        self.a1.resize(n * h, 0.0);
        gather_sum(obs, rows, &self.l1_wt, h, &mut self.a1);
        for row in self.a1.chunks_exact_mut(h) {
            for (x, &b) in row.iter_mut().zip(&self.l1_b) {
                *x = tanh_approx(*x + b);
            }
        }
        self.y.resize(n * h, 0.0);
        self.norm.resize(n, 0.0);
        self.m1
            .resize(if self.msg.is_some() { n * h } else { 0 }, 0.0);
        self.joint.resize(n * j, 0.0);
        for r in 0..n {
            let y = &mut self.y[r * h..(r + 1) * h];
            self.l2.forward(&self.a1[r * h..(r + 1) * h], y);
            y.iter_mut().for_each(|v| *v = tanh_approx(*v));
            let joint = &mut self.joint[r * j..(r + 1) * j];
            let (z, m2) = joint.split_at_mut(h);
            match self.radius {
                Some(radius) => {
                    let nrm = y.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
                    self.norm[r] = nrm;
                    for (z, &v) in z.iter_mut().zip(y.iter()) {
                        *z = v / nrm * radius;
                    }
                }
                None => z.copy_from_slice(y),
            }
            if let Some((l1, l2)) = &self.msg {
                let m1 = &mut self.m1[r * h..(r + 1) * h];
                l1.forward(&msg[r * self.msg_in..(r + 1) * self.msg_in], m1);
                m1.iter_mut().for_each(|v| *v = tanh_approx(*v));
                l2.forward(m1, m2);
                m2.iter_mut().for_each(|v| *v = tanh_approx(*v));
            }
            self.actor.forward(joint, &mut logits[r * a..(r + 1) * a]);
            let mut v = [0.0f32];
            self.critic.forward(joint, &mut v);
            values[r] = v[0];
        }
    }

    /// Adds to `p`'s parameter gradients those of `Σ logits ∘ d_logits + Σ values ∘ d_value`
    /// for the last forward pass (over `obs` and `msg`, as given to it).
    pub fn backward(
        &self,
        p: &Policy,
        obs: &SparseRows,
        msg: &[f32],
        d_logits: &[f32],
        d_value: &[f32],
    ) -> Result<()> {
        let grads = {
            #[cfg(target_arch = "x86_64")]
            if has_avx2() {
                // SAFETY: the CPU has AVX2 (`has_avx2`).
                unsafe { self.backward_avx2(obs, msg, d_logits, d_value) }
            } else {
                self.backward_rows(obs, msg, d_logits, d_value)
            }
            #[cfg(not(target_arch = "x86_64"))]
            self.backward_rows(obs, msg, d_logits, d_value)
        };
        let parts = p.parts();
        let add = |t: Option<&Tensor>, v: &[f32]| -> Result<()> {
            match t {
                Some(t) => crate::net::add_grad(t, v),
                None => Err(Error::Config("a layer without bias".into())),
            }
        };
        crate::net::add_grad(parts.l1.0, &grads.l1.w)?;
        add(parts.l1.1, &grads.l1.b)?;
        crate::net::add_grad(parts.l2.0, &grads.l2.w)?;
        add(parts.l2.1, &grads.l2.b)?;
        if let (Some((a, b)), Some((ga, gb))) = (parts.msg, &grads.msg) {
            crate::net::add_grad(a.0, &ga.w)?;
            add(a.1, &ga.b)?;
            crate::net::add_grad(b.0, &gb.w)?;
            add(b.1, &gb.b)?;
        }
        crate::net::add_grad(parts.actor.0, &grads.actor.w)?;
        add(parts.actor.1, &grads.actor.b)?;
        crate::net::add_grad(parts.critic.0, &grads.critic.w)?;
        add(parts.critic.1, &grads.critic.b)?;
        if let Some(r) = parts.radius {
            crate::net::add_grad(r, &[grads.radius])?;
        }
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn backward_avx2(
        &self,
        obs: &SparseRows,
        msg: &[f32],
        d_logits: &[f32],
        d_value: &[f32],
    ) -> Grads {
        self.backward_rows(obs, msg, d_logits, d_value)
    }

    #[inline(always)]
    fn backward_rows(
        &self,
        obs: &SparseRows,
        msg: &[f32],
        d_logits: &[f32],
        d_value: &[f32],
    ) -> Grads {
        let (h, n, a) = (self.hidden, self.rows.len(), self.actions);
        let j = if self.msg.is_some() { 2 * h } else { h };
        let mut g = Grads {
            l1: LayerGrad {
                w: vec![0.0; self.l1_wt.len()],
                b: vec![0.0; h],
            },
            l2: LayerGrad::zeros(&self.l2),
            msg: self
                .msg
                .as_ref()
                .map(|(x, y)| (LayerGrad::zeros(x), LayerGrad::zeros(y))),
            actor: LayerGrad::zeros(&self.actor),
            critic: LayerGrad::zeros(&self.critic),
            radius: 0.0,
        };
        let mut d_pre1 = vec![0.0f32; n * h];
        let mut dj = vec![0.0f32; j];
        let mut dy = vec![0.0f32; h];
        let mut dm = vec![0.0f32; h];
        let mut dm1 = vec![0.0f32; h];
        for r in 0..n {
            let joint = &self.joint[r * j..(r + 1) * j];
            let dl = &d_logits[r * a..(r + 1) * a];
            self.actor.backward(joint, dl, &mut g.actor, Some(&mut dj));
            let dv = [d_value[r]];
            self.critic.backward(joint, &dv, &mut g.critic, None);
            axpy(&mut dj, dv[0], &self.critic.w);
            let (dz, dm2) = dj.split_at(h);
            let y = &self.y[r * h..(r + 1) * h];
            // Through ScaleNorm: z = r·y/‖y‖ (‖y‖ clamped at 1e-6, where it passes no
            // gradient to the norm).
            match self.radius {
                Some(radius) => {
                    let nrm = self.norm[r];
                    let clamped = nrm <= 1e-6;
                    let mut dot_u = 0.0f32;
                    for (&d, &v) in dz.iter().zip(y) {
                        dot_u += d * (v / nrm);
                    }
                    g.radius += dot_u;
                    for ((o, &d), &v) in dy.iter_mut().zip(dz).zip(y) {
                        let u = v / nrm;
                        *o = if clamped {
                            d * radius / nrm
                        } else {
                            (d - dot_u * u) * radius / nrm
                        };
                    }
                }
                None => dy.copy_from_slice(dz),
            }
            for (d, &v) in dy.iter_mut().zip(y) {
                *d *= 1.0 - v * v;
            }
            let a1 = &self.a1[r * h..(r + 1) * h];
            let dp = &mut d_pre1[r * h..(r + 1) * h];
            self.l2.backward(a1, &dy, &mut g.l2, Some(dp));
            for (d, &v) in dp.iter_mut().zip(a1) {
                *d *= 1.0 - v * v;
            }
            if let (Some((l1, l2)), Some((g1, g2))) = (&self.msg, &mut g.msg) {
                let m2 = &joint[h..];
                for ((o, &d), &v) in dm.iter_mut().zip(dm2).zip(m2) {
                    *o = d * (1.0 - v * v);
                }
                let m1 = &self.m1[r * h..(r + 1) * h];
                l2.backward(m1, &dm, g2, Some(&mut dm1));
                for (d, &v) in dm1.iter_mut().zip(m1) {
                    *d *= 1.0 - v * v;
                }
                l1.backward(&msg[r * self.msg_in..(r + 1) * self.msg_in], &dm1, g1, None);
            }
        }
        // φ_o's first layer: the bias (the rows' sum, in row order) and the weight by the
        // sparse scatter, input-major, then in libtorch's layout.
        for row in d_pre1.chunks_exact(h) {
            axpy(&mut g.l1.b, 1.0, row);
        }
        let mut dwt = vec![0.0f32; self.obs_in * h];
        scatter_grad(obs, &self.rows, &d_pre1, h, &mut dwt);
        for (i, row) in dwt.chunks_exact(h).enumerate() {
            for (o, &v) in row.iter().enumerate() {
                g.l1.w[o * self.obs_in + i] = v;
            }
        }
        g
    }
}

/// The gradients of one backward pass.
#[derive(Debug)]
struct Grads {
    l1: LayerGrad,
    l2: LayerGrad,
    msg: Option<(LayerGrad, LayerGrad)>,
    actor: LayerGrad,
    critic: LayerGrad,
    radius: f32,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::tests::grads;
    use crate::net::{with_torch_rng, NetShape};
    use tch::{nn, Device, Kind};

    /// The host pass against libtorch's network and autograd: the same logits and values,
    /// and every parameter's gradient of `Σ logits ∘ G + Σ values ∘ g`, to 1e-5, with and
    /// without messages and ScaleNorm, on one-hot and valued rows (some empty), rows
    /// picked twice, and the AVX2 and portable builds giving the same bits.
    #[test]
    fn the_host_pass_gives_libtorchs_outputs_and_gradients() {
        let cpu = (Kind::Float, Device::Cpu);
        for (obs_in, msg_in, hidden, actions, spherical) in [
            (825, 9, 32, 5, false),
            (825, 0, 32, 5, false),
            (120, 18, 32, 4, true),
            (60, 0, 7, 3, true),
        ] {
            let shape = NetShape {
                obs_in,
                msg_in,
                hidden,
                actions,
                spherical,
                set: None,
            };
            let what = format!("{shape:?}");
            let vs = nn::VarStore::new(Device::Cpu);
            let rows = 19usize;
            let (p, x, msg, gl, gv) = with_torch_rng(obs_in + msg_in, || {
                let p = Policy::new(&vs.root(), shape);
                tch::no_grad(|| {
                    for (_, mut v) in vs.variables() {
                        let _ = v.g_add_(&(Tensor::randn(v.size(), cpu) * 0.1));
                    }
                });
                let keep = Tensor::rand([rows as i64, obs_in], cpu).lt(0.08);
                let x = Tensor::randint(3, [rows as i64, obs_in], cpu) * keep.to_kind(Kind::Float);
                let _ = x.narrow(0, 3, 1).zero_();
                let n = rows as i64 + 2;
                let mkeep = Tensor::rand([n, msg_in], cpu).lt(0.5).to_kind(Kind::Float);
                let msg = Tensor::randn([n, msg_in], cpu) * mkeep;
                let gl = Tensor::randn([n, actions], cpu);
                let gv = Tensor::randn([n], cpu);
                (p, x, msg, gl, gv)
            });
            let xv = Vec::<f32>::try_from(x.flatten(0, -1)).unwrap();
            let sparse = SparseRows::from_dense(&xv, obs_in as usize).unwrap();
            let select: Vec<usize> = (0..rows).rev().chain([5, 0]).collect();
            let n = select.len();
            // libtorch.
            let sel = Tensor::from_slice(&select.iter().map(|&r| r as i64).collect::<Vec<_>>());
            let dense = x.index_select(0, &sel);
            let z = p.encode_obs(&dense);
            let m = (msg_in > 0).then(|| msg.shallow_clone());
            let (logits, value) = p.heads(&z, m.as_ref());
            ((&logits * &gl).sum(Kind::Float) + (&value * &gv).sum(Kind::Float)).backward();
            let want = grads(&vs);
            let want_l = Vec::<f32>::try_from(logits.detach().flatten(0, -1)).unwrap();
            let want_v = Vec::<f32>::try_from(value.detach()).unwrap();
            // The host.
            let mut host = HostNet::of(&p).unwrap();
            let msg_v = Vec::<f32>::try_from(msg.flatten(0, -1)).unwrap();
            let (mut l, mut v) = (vec![0.0; n * actions as usize], vec![0.0; n]);
            host.forward(&sparse, &select, &msg_v, &mut l, &mut v)
                .unwrap();
            let close = |a: f32, b: f32, what: &str| {
                assert!(
                    (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                    "{what}: host {a} vs libtorch {b}"
                );
            };
            for (i, (a, b)) in l.iter().zip(&want_l).enumerate() {
                close(*a, *b, &format!("{what} logits[{i}]"));
            }
            for (i, (a, b)) in v.iter().zip(&want_v).enumerate() {
                close(*a, *b, &format!("{what} values[{i}]"));
            }
            let gl_v = Vec::<f32>::try_from(gl.flatten(0, -1)).unwrap();
            let gv_v = Vec::<f32>::try_from(&gv).unwrap();
            // Twice: onto no gradient, then onto the first (as an accumulating backward).
            for k in 1..=2 {
                host.backward(&p, &sparse, &msg_v, &gl_v, &gv_v).unwrap();
                let got: Vec<(String, Vec<f32>)> = vs
                    .variables()
                    .into_iter()
                    .map(|(name, t)| (name, Vec::try_from(t.grad().flatten(0, -1)).unwrap()))
                    .collect();
                for (name, w) in &want {
                    let (_, g) = got.iter().find(|(nm, _)| nm == name).unwrap();
                    for (i, (a, b)) in g.iter().zip(w).enumerate() {
                        close(*a, k as f32 * b, &format!("{what} ×{k} {name}[{i}]"));
                    }
                    if name == "obs_enc.l1.weight" {
                        assert!(w.iter().any(|v| v.abs() > 1e-3), "{what}: not vacuous");
                    }
                }
            }
            // The portable build: the same bits.
            let (mut l2, mut v2) = (vec![0.0; l.len()], vec![0.0; n]);
            host.forward_rows(&sparse, &select, &msg_v, &mut l2, &mut v2);
            assert_eq!(
                l.iter().chain(&v).map(|x| x.to_bits()).collect::<Vec<_>>(),
                l2.iter()
                    .chain(&v2)
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>(),
                "{what}: portable vs AVX2"
            );
            let a = host.backward_rows(&sparse, &msg_v, &gl_v, &gv_v);
            #[cfg(target_arch = "x86_64")]
            if has_avx2() {
                let b = unsafe { host.backward_avx2(&sparse, &msg_v, &gl_v, &gv_v) };
                assert!(a
                    .l2
                    .w
                    .iter()
                    .zip(&b.l2.w)
                    .all(|(x, y)| x.to_bits() == y.to_bits()));
                assert!(a
                    .l1
                    .w
                    .iter()
                    .zip(&b.l1.w)
                    .all(|(x, y)| x.to_bits() == y.to_bits()));
            }
        }
    }
}

//! The policy network (the paper's architecture): observation encoder φ_o (frames → 32 → 32, tanh),
//! message encoder φ_m (received messages → 32 → 32, tanh), an actor (linear 64 → |A|)
//! and a value head beside it on the concatenation. Orthogonal init as in CleanRL
//! (√2 for hidden layers, 0.01 for the actor, 1 for the value head). Parameters are named
//! hierarchically (`obs_enc/l1`, `msg_enc/l2`, `actor`, `critic`, `scale_norm/r`).
//!
//! The PPO update feeds φ_o the observation rows by their non-zero inputs
//! ([`Policy::encode_obs_sparse`]): its first layer is then a sum of weight rows, on the
//! CPU by the kernels of [`crate::sparse`] with the weight gradient added by
//! [`Policy::backward_sparse`], elsewhere by libtorch's `embedding_bag`. The parameters
//! are the same `nn::Linear` ones either way.

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::fastnet::tanh_approx;
use crate::sparse::{gather_sum, scatter_grad, SparseRows};
use crate::{Error, Result};

/// Sizes of a [`Policy`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NetShape {
    /// Input length of the observation encoder (frames × obs_dim).
    pub obs_in: i64,
    /// Input length of the message encoder; 0 for no message encoder.
    pub msg_in: i64,
    /// Hidden width.
    pub hidden: i64,
    /// Number of actions.
    pub actions: i64,
    /// Apply ScaleNorm to the observation encoding.
    pub spherical: bool,
    /// The set message encoder (`--msg-encoder set`); `None`: the paper's concatenation.
    pub set: Option<SetShape>,
}

/// The layout of one sender's part of the message input, for the set encoder: `slot`
/// entries per sender, in `slot / group` groups whose last entry is the silence flag (a
/// one-hot over K + 1 per index; a vector plus its flag).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SetShape {
    /// Entries per sender.
    pub slot: i64,
    /// Entries per group (K + 1, or the vector length + 1); a divisor of `slot`.
    pub group: i64,
}

/// The message encoder φ_m.
#[derive(Debug)]
enum MsgEnc {
    /// The paper's: two tanh layers over the concatenated messages of the N − 1 others.
    Concat(Mlp),
    /// Any number of senders: each heard sender's slot embedded (`tanh(E x + c)`, shared
    /// by all senders), the embeddings averaged over the senders that are not silent,
    /// ln(1 + their count) appended, then two tanh layers.
    Set {
        embed: nn::Linear,
        mlp: Mlp,
        set: SetShape,
    },
}

impl MsgEnc {
    fn forward(&self, msg: &Tensor) -> Tensor {
        match self {
            MsgEnc::Concat(mlp) => mlp.forward(msg),
            MsgEnc::Set { embed, mlp, set } => mlp.forward(&set_pool(embed, *set, msg)),
        }
    }
}

/// The set encoder's pooled input `[mean of the heard senders' embeddings, ln(1 + heard)]`
/// ([n, hidden + 1]) of a message input of any number of senders ([n, senders × slot]).
/// A sender is silent when every group's flag is set; silent senders are left out.
fn set_pool(embed: &nn::Linear, set: SetShape, msg: &Tensor) -> Tensor {
    let n = msg.size()[0];
    let senders = msg.size()[1] / set.slot;
    let x = msg.view([n, senders, set.slot]);
    let flags = x
        .view([n, senders, set.slot / set.group, set.group])
        .select(-1, set.group - 1);
    let silent = flags
        .amin([-1i64].as_slice(), false)
        .gt(0.5)
        .to_kind(Kind::Float);
    let heard = (silent.ones_like() - silent).unsqueeze(-1);
    let e = embed.forward(&x).tanh() * &heard;
    let count = heard.sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
    let pooled = e.sum_dim_intlist([1i64].as_slice(), false, Kind::Float) / count.clamp_min(1.0);
    Tensor::cat(&[pooled, (count + 1.0).log()], 1)
}

/// Two tanh layers: the observation or message encoder.
#[derive(Debug)]
struct Mlp {
    l1: nn::Linear,
    l2: nn::Linear,
}

impl Mlp {
    /// `tanh(W2 tanh(W1 x + b1) + b2)`.
    fn forward(&self, x: &Tensor) -> Tensor {
        self.after_l1(&self.l1.forward(x))
    }

    /// The encoder from the first layer's output `W1 x + b1` on.
    fn after_l1(&self, pre: &Tensor) -> Tensor {
        self.after_tanh1(&pre.tanh())
    }

    /// The encoder from the first layer's activation `tanh(W1 x + b1)` on.
    fn after_tanh1(&self, act: &Tensor) -> Tensor {
        self.l2.forward(act).tanh()
    }
}

/// How [`Policy::encode_obs_sparse_with`] computes φ_o's first layer over sparse rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SparseKernel {
    /// The whole first layer on the host: the weight rows summed
    /// ([`crate::sparse::gather_sum`]), the bias added and the activation taken
    /// ([`crate::fastnet::tanh_approx`], as the acting copy does), and its weight and bias
    /// gradients added by [`Policy::backward_sparse`] ([`crate::sparse::scatter_grad`]):
    /// the CPU's way (libtorch's sparse operators are slower there than the dense matmul,
    /// and its `tanh` is MKL's vector one, whose bits follow the CPU's code path).
    Host,
    /// libtorch's `embedding_bag` (sum mode) on the transposed weight, on the parameters'
    /// device, differentiated by libtorch.
    EmbeddingBag,
}

/// φ_o of sparse rows ([`Policy::encode_obs_sparse`]); hand it to
/// [`Policy::backward_sparse`] with the loss built on `z`.
#[derive(Debug)]
pub struct SparseEncoding<'a> {
    /// φ_o of the rows ([rows, hidden]).
    pub z: Tensor,
    /// With [`SparseKernel::Host`]: the first layer's activation on the host.
    host: Option<HostLayer<'a>>,
}

/// φ_o's first layer computed on the host ([`SparseKernel::Host`]).
#[derive(Debug)]
struct HostLayer<'a> {
    /// `tanh(W1 x + b1)` as a leaf tensor that collects its gradient.
    leaf: Tensor,
    /// The same activations on the host ([rows × hidden]).
    act: Vec<f32>,
    /// The rows and which of them.
    obs: &'a SparseRows,
    rows: Vec<usize>,
}

/// The network of one agent.
#[derive(Debug)]
pub struct Policy {
    obs_enc: Mlp,
    msg_enc: Option<MsgEnc>,
    actor: nn::Linear,
    critic: nn::Linear,
    radius: Option<Tensor>,
    /// Sizes.
    pub shape: NetShape,
}

fn linear(p: nn::Path, i: i64, o: i64, gain: f64) -> nn::Linear {
    nn::linear(
        p,
        i,
        o,
        nn::LinearConfig {
            ws_init: nn::Init::Orthogonal { gain },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
    )
}

fn mlp(p: nn::Path, i: i64, h: i64) -> Mlp {
    let g = 2f64.sqrt();
    Mlp {
        l1: linear(&p / "l1", i, h, g),
        l2: linear(&p / "l2", h, h, g),
    }
}

impl Policy {
    /// Builds the network's parameters under `p`.
    pub fn new(p: &nn::Path, shape: NetShape) -> Self {
        let h = shape.hidden;
        let obs_enc = mlp(p / "obs_enc", shape.obs_in, h);
        let msg_enc = (shape.msg_in > 0).then(|| match shape.set {
            None => MsgEnc::Concat(mlp(p / "msg_enc", shape.msg_in, h)),
            Some(set) => MsgEnc::Set {
                embed: linear(p / "msg_enc" / "embed", set.slot, h, 2f64.sqrt()),
                mlp: mlp(p / "msg_enc", h + 1, h),
                set,
            },
        });
        let joint = if msg_enc.is_some() { 2 * h } else { h };
        let actor = linear(p / "actor", joint, shape.actions, 0.01);
        let critic = linear(p / "critic", joint, 1, 1.0);
        let radius = shape.spherical.then(|| {
            p.sub("scale_norm")
                .var("r", &[1], nn::Init::Const((h as f64).sqrt()))
        });
        Self {
            obs_enc,
            msg_enc,
            actor,
            critic,
            radius,
            shape,
        }
    }

    /// φ_o: the representation that is clustered and sent ([n, hidden]).
    pub fn encode_obs(&self, obs: &Tensor) -> Tensor {
        self.normalise(self.obs_enc.forward(obs))
    }

    /// ScaleNorm in the spherical mode.
    fn normalise(&self, z: Tensor) -> Tensor {
        match &self.radius {
            Some(r) => scale_norm(&z, r),
            None => z,
        }
    }

    /// [`Policy::encode_obs`] of the rows `select` of `obs` (one observation row each, by
    /// its non-zero inputs), with the kernel for the parameters' device: the host sums on
    /// the CPU, `embedding_bag` elsewhere. The loss built on it must be differentiated by
    /// [`Policy::backward_sparse`].
    pub fn encode_obs_sparse<'a>(
        &self,
        obs: &'a SparseRows,
        select: &[i64],
    ) -> Result<SparseEncoding<'a>> {
        let kernel = if self.obs_enc.l1.ws.device() == Device::Cpu {
            SparseKernel::Host
        } else {
            SparseKernel::EmbeddingBag
        };
        self.encode_obs_sparse_with(obs, select, kernel)
    }

    /// [`Policy::encode_obs_sparse`] with a given kernel (both give the dense layer's
    /// values and gradients up to float rounding).
    pub fn encode_obs_sparse_with<'a>(
        &self,
        obs: &'a SparseRows,
        select: &[i64],
        kernel: SparseKernel,
    ) -> Result<SparseEncoding<'a>> {
        if obs.cols() as i64 != self.shape.obs_in {
            return Err(Error::Config(format!(
                "sparse rows of {} inputs for an encoder of {}",
                obs.cols(),
                self.shape.obs_in
            )));
        }
        let rows = obs.check_rows(select)?;
        let l1 = &self.obs_enc.l1;
        let bias = l1
            .bs
            .as_ref()
            .ok_or_else(|| Error::Config("obs_enc.l1 has no bias".into()))?;
        let h = self.shape.hidden;
        let device = l1.ws.device();
        match kernel {
            SparseKernel::Host => {
                let wt = Vec::<f32>::try_from(l1.ws.detach().tr().contiguous().flatten(0, -1))?;
                let b = Vec::<f32>::try_from(bias.detach())?;
                let mut act = vec![0.0f32; rows.len() * h as usize];
                gather_sum(obs, &rows, &wt, h as usize, &mut act);
                for row in act.chunks_exact_mut(h as usize) {
                    for (x, &bj) in row.iter_mut().zip(&b) {
                        *x = tanh_approx(*x + bj);
                    }
                }
                let leaf = Tensor::from_slice(&act)
                    .view([rows.len() as i64, h])
                    .to_device(device)
                    .set_requires_grad(true);
                let z = self.normalise(self.obs_enc.after_tanh1(&leaf));
                Ok(SparseEncoding {
                    z,
                    host: Some(HostLayer {
                        leaf,
                        act,
                        obs,
                        rows,
                    }),
                })
            }
            SparseKernel::EmbeddingBag => {
                let (idx, offsets, vals) = obs.bags(&rows);
                let idx = Tensor::from_slice(&idx).to_device(device);
                let offsets = Tensor::from_slice(&offsets).to_device(device);
                let vals = vals.map(|v| Tensor::from_slice(&v).to_device(device));
                let (sum, _, _, _) = Tensor::f_embedding_bag(
                    &l1.ws.tr().contiguous(),
                    &idx,
                    &offsets,
                    false,
                    0,
                    false,
                    vals.as_ref(),
                    false,
                )?;
                let z = self.normalise(self.obs_enc.after_l1(&(sum + bias)));
                Ok(SparseEncoding { z, host: None })
            }
        }
    }

    /// Differentiates `loss` (built on `enc.z`): the gradients of every parameter, φ_o's
    /// first layer included, accumulate as `loss.backward()` of the dense network would.
    /// With [`SparseKernel::Host`] the first layer's weight gradient is computed on the
    /// host from its output's and added to the weight's.
    pub fn backward_sparse(&self, loss: &Tensor, enc: &SparseEncoding) -> Result<()> {
        loss.f_backward()?;
        let Some(host) = &enc.host else {
            return Ok(());
        };
        let g = host.leaf.grad();
        if !g.defined() {
            // The loss does not depend on the observation.
            return Ok(());
        }
        let mut d_pre = Vec::<f32>::try_from(g.contiguous().flatten(0, -1))?;
        // Through the activation: ∂/∂pre = ∂/∂act · (1 − act²), as libtorch's
        // `tanh_backward` computes it.
        for (d, &y) in d_pre.iter_mut().zip(&host.act) {
            *d *= 1.0 - y * y;
        }
        let (cols, h) = (self.shape.obs_in as usize, self.shape.hidden as usize);
        // The bias: the rows' sum, in row order.
        let mut db = vec![0.0f32; h];
        for row in d_pre.chunks_exact(h) {
            for (a, &d) in db.iter_mut().zip(row) {
                *a += d;
            }
        }
        let mut dwt = vec![0.0f32; cols * h];
        scatter_grad(host.obs, &host.rows, &d_pre, h, &mut dwt);
        // dW^T ([cols, h]) in libtorch's layout ([h, cols]).
        let mut dw = vec![0.0f32; cols * h];
        for (i, row) in dwt.chunks_exact(h).enumerate() {
            for (o, &v) in row.iter().enumerate() {
                dw[o * cols + i] = v;
            }
        }
        let l1 = &self.obs_enc.l1;
        let bias = l1
            .bs
            .as_ref()
            .ok_or_else(|| Error::Config("obs_enc.l1 has no bias".into()))?;
        add_grad(&l1.ws, &dw)?;
        add_grad(bias, &db)?;
        Ok(())
    }

    /// Action logits and values from a representation and the message input.
    pub fn heads(&self, z: &Tensor, msg: Option<&Tensor>) -> (Tensor, Tensor) {
        let joint = match (&self.msg_enc, msg) {
            (Some(enc), Some(m)) => Tensor::cat(&[z.shallow_clone(), enc.forward(m)], 1),
            _ => z.shallow_clone(),
        };
        let logits = self.actor.forward(&joint);
        let value = self.critic.forward(&joint).squeeze_dim(1);
        (logits, value)
    }
}

/// A layer's weight and bias.
pub(crate) type LayerRef<'a> = (&'a Tensor, Option<&'a Tensor>);

fn of(l: &nn::Linear) -> LayerRef<'_> {
    (&l.ws, l.bs.as_ref())
}

/// The parameters of a [`Policy`] with the paper's message encoder, for the host pass
/// ([`crate::hostnet`]).
pub(crate) struct Parts<'a> {
    pub l1: LayerRef<'a>,
    pub l2: LayerRef<'a>,
    pub msg: Option<(LayerRef<'a>, LayerRef<'a>)>,
    pub actor: LayerRef<'a>,
    pub critic: LayerRef<'a>,
    pub radius: Option<&'a Tensor>,
}

impl Policy {
    /// Whether the parameters live on the CPU.
    pub fn on_cpu(&self) -> bool {
        self.obs_enc.l1.ws.device() == Device::Cpu
    }

    /// The parameters by layer (the set encoder's are not given: its message encoder
    /// is left out).
    pub(crate) fn parts(&self) -> Parts<'_> {
        Parts {
            l1: of(&self.obs_enc.l1),
            l2: of(&self.obs_enc.l2),
            msg: match &self.msg_enc {
                Some(MsgEnc::Concat(m)) => Some((of(&m.l1), of(&m.l2))),
                _ => None,
            },
            actor: of(&self.actor),
            critic: of(&self.critic),
            radius: self.radius.as_ref(),
        }
    }
}

/// Adds `values` (in the parameter's layout) to the gradient of `param`, as a backward
/// pass through it would: in place on the host where the gradient is a host tensor;
/// through libtorch where it is on another device or does not exist yet (then libtorch
/// creates it as for any other parameter: d/dθ Σ θ ∘ v = v, exactly).
pub(crate) fn add_grad(param: &Tensor, values: &[f32]) -> Result<()> {
    let mut grad = param.grad();
    // SAFETY: the parameter's gradient alone is borrowed, while nothing else runs on it.
    if let Some(acc) = unsafe { crate::adam::host_f32(&grad) } {
        for (a, &v) in acc.iter_mut().zip(values) {
            *a += v;
        }
        return Ok(());
    }
    let v = Tensor::from_slice(values)
        .view(param.size().as_slice())
        .to_device(param.device());
    if grad.defined() {
        let _ = tch::no_grad(|| grad.f_add_(&v))?;
    } else {
        (param * v).sum(Kind::Float).f_backward()?;
    }
    Ok(())
}

/// libtorch's random generator is one per process: seeding it and drawing from it (a
/// network's initial weights) must not interleave with another thread doing the same, or
/// both get other numbers than their seed promises (in-process use, and the tests, which
/// run in parallel threads).
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `f` with libtorch's generator seeded with `seed` and held by this thread alone.
pub fn with_torch_rng<T>(seed: i64, f: impl FnOnce() -> T) -> T {
    let _held = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(seed);
    f()
}

/// ScaleNorm: r · x / ‖x‖ (rows), with a guard against ‖x‖ = 0.
pub fn scale_norm(x: &Tensor, r: &Tensor) -> Tensor {
    let norm = x
        .norm_scalaropt_dim(2, [1i64].as_slice(), true)
        .clamp_min(1e-6);
    x / norm * r
}

/// log π(a|s) and the entropy per row from logits, in libtorch operators: with
/// [`crate::ppo::ppo_losses`] the autograd reference of the update's host losses.
#[cfg(test)]
pub fn logprob_entropy(logits: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
    let logp = logits.log_softmax(-1, Kind::Float);
    let lp = logp.gather(1, &actions.unsqueeze(1), false).squeeze_dim(1);
    let entropy = -(logp.exp() * &logp).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    (lp, entropy)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn spherical_normalisation_puts_rows_on_the_sphere() {
        let x = Tensor::from_slice(&[3.0f32, 4.0, 0.0, 0.0, 0.0, 2.0]).view([2, 3]);
        let r = Tensor::from_slice(&[2.0f32]);
        let y = scale_norm(&x, &r);
        let v: Vec<f32> = Vec::try_from(y.flatten(0, 1)).unwrap();
        let want = [1.2, 1.6, 0.0, 0.0, 0.0, 2.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
    }

    #[test]
    fn radius_is_learned() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let shape = NetShape {
            obs_in: 4,
            msg_in: 0,
            hidden: 8,
            actions: 3,
            spherical: true,
            set: None,
        };
        let p = with_torch_rng(0, || Policy::new(&vs.root(), shape));
        let names: Vec<String> = vs.variables().into_keys().collect();
        assert!(names.iter().any(|n| n == "scale_norm.r"), "{names:?}");
        let z = p.encode_obs(&Tensor::ones([5, 4], (Kind::Float, tch::Device::Cpu)));
        let norms: Vec<f32> =
            Vec::try_from(z.norm_scalaropt_dim(2, [1i64].as_slice(), false)).unwrap();
        for n in norms {
            assert!((n - 8f32.sqrt()).abs() < 1e-4);
        }
    }

    /// Every parameter's gradient, by name.
    /// Every parameter's gradient by name (sorted), then zeroed.
    pub(crate) fn grads(vs: &nn::VarStore) -> Vec<(String, Vec<f32>)> {
        let mut out: Vec<(String, Vec<f32>)> = vs
            .variables()
            .into_iter()
            .map(|(name, v)| {
                let g = v.grad();
                assert!(g.defined(), "{name} has no gradient");
                (name, Vec::try_from(g.flatten(0, -1)).unwrap())
            })
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        for (_, v) in vs.variables() {
            let _ = v.grad().detach_().zero_();
        }
        out
    }

    /// Random one-hot rows like the real ones (one of 11 channels per cell, or a hidden
    /// cell), rows 0 and 3 without any input; values 2 here and there unless `binary`.
    fn one_hot_rows(rows: usize, cols: usize, binary: bool) -> Vec<f32> {
        let cells = Tensor::randint(
            12,
            [(rows * cols.div_ceil(11)) as i64],
            tch::kind::INT64_CPU,
        );
        let cells: Vec<i64> = Vec::try_from(cells).unwrap();
        let mut x = vec![0.0f32; rows * cols];
        for (j, &c) in cells.iter().enumerate() {
            let (r, cell) = (j / cols.div_ceil(11), j % cols.div_ceil(11));
            let i = cell * 11 + c as usize;
            if c < 11 && i < cols && r != 0 && r != 3 {
                x[r * cols + i] = if !binary && j % 7 == 0 { 2.0 } else { 1.0 };
            }
        }
        x
    }

    /// A loss that reaches every parameter, from φ_o, the logits and the values.
    fn loss_of(p: &Policy, z: &Tensor, msg: &Tensor, coef: &[Tensor; 3]) -> Tensor {
        let m = (p.shape.msg_in > 0).then(|| msg.shallow_clone());
        let (logits, value) = p.heads(z, m.as_ref());
        (z * &coef[0]).sum(Kind::Float)
            + (logits.log_softmax(-1, Kind::Float) * &coef[1]).sum(Kind::Float)
            + (value * &coef[2]).sum(Kind::Float)
    }

    /// The sparse first layer, with both kernels, against the dense one: the same loss and
    /// every parameter's gradient to 1e-5, over random one-hot batches with empty rows
    /// (and a batch of nothing but empty rows), rows picked twice, values other than 1,
    /// both fixed-width host sums and the general one, with and without ScaleNorm.
    #[test]
    fn the_sparse_first_layer_gives_the_dense_losses_and_gradients() {
        let shapes = [
            (825, 9, 32, 5, false, true),
            (825, 0, 32, 5, false, false),
            (120, 18, 64, 4, true, false),
            (60, 0, 7, 3, true, true),
        ];
        let cpu = (Kind::Float, Device::Cpu);
        for (obs_in, msg_in, hidden, actions, spherical, binary) in shapes {
            let shape = NetShape {
                obs_in,
                msg_in,
                hidden,
                actions,
                spherical,
                set: None,
            };
            for kernel in [SparseKernel::Host, SparseKernel::EmbeddingBag] {
                for empty in [false, true] {
                    let what = format!("{shape:?} {kernel:?} empty {empty}");
                    let vs = nn::VarStore::new(Device::Cpu);
                    let rows = 23usize;
                    let (p, x, msg, coef) = with_torch_rng(obs_in + hidden, || {
                        let p = Policy::new(&vs.root(), shape);
                        tch::no_grad(|| {
                            for (_, mut v) in vs.variables() {
                                let _ = v.g_add_(&(Tensor::randn(v.size(), cpu) * 0.1));
                            }
                        });
                        let mut x = one_hot_rows(rows, obs_in as usize, binary);
                        if empty {
                            x.fill(0.0);
                        }
                        let select: Vec<i64> = (0..rows as i64).rev().chain([5, 0, 5]).collect();
                        let n = select.len() as i64;
                        let msg = Tensor::randn([n, msg_in], cpu);
                        let coef = [
                            Tensor::randn([n, hidden], cpu),
                            Tensor::randn([n, actions], cpu),
                            Tensor::randn([n], cpu),
                        ];
                        (p, (x, select), msg, coef)
                    });
                    let (x, select) = x;
                    let sparse = SparseRows::from_dense(&x, obs_in as usize).unwrap();
                    assert_eq!(sparse.is_binary(), binary || empty, "{what}");
                    // Sparse first, while no gradient exists yet.
                    let enc = p.encode_obs_sparse_with(&sparse, &select, kernel).unwrap();
                    let loss_s = loss_of(&p, &enc.z, &msg, &coef);
                    p.backward_sparse(&loss_s, &enc).unwrap();
                    let g_s = grads(&vs);
                    let dense = Tensor::from_slice(&x)
                        .view([rows as i64, obs_in])
                        .index_select(0, &Tensor::from_slice(&select));
                    let loss_d = loss_of(&p, &p.encode_obs(&dense), &msg, &coef);
                    loss_d.backward();
                    let g_d = grads(&vs);
                    let (ls, ld) = (loss_s.double_value(&[]), loss_d.double_value(&[]));
                    assert!(
                        (ls - ld).abs() <= 1e-5 * ld.abs().max(1.0),
                        "{what}: {ls} vs {ld}"
                    );
                    assert_eq!(g_s.len(), g_d.len());
                    for ((name, a), (_, b)) in g_s.iter().zip(&g_d) {
                        assert_eq!(a.len(), b.len(), "{what} {name}");
                        for (i, (u, v)) in a.iter().zip(b).enumerate() {
                            assert!(
                                (u - v).abs() <= 1e-5 * v.abs().max(1.0),
                                "{what}: {name}[{i}] sparse {u} vs dense {v}"
                            );
                        }
                        // Not vacuous: the first layer's gradient is there.
                        if name == "obs_enc.l1.weight" && !empty {
                            assert!(b.iter().any(|v| v.abs() > 1e-3), "{what}");
                        }
                    }
                    // Onto gradients that exist, a sparse pass accumulates as a dense one.
                    let enc = p.encode_obs_sparse_with(&sparse, &select, kernel).unwrap();
                    p.backward_sparse(&loss_of(&p, &enc.z, &msg, &coef), &enc)
                        .unwrap();
                    loss_of(&p, &p.encode_obs(&dense), &msg, &coef).backward();
                    let twice = grads(&vs);
                    for ((name, a), (_, b)) in twice.iter().zip(&g_d) {
                        for (u, v) in a.iter().zip(b) {
                            assert!(
                                (u - 2.0 * v).abs() <= 2e-5 * v.abs().max(1.0),
                                "{what}: twice {name} {u} vs {v}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn sparse_rows_of_another_width_or_out_of_range_are_refused() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = NetShape {
            obs_in: 4,
            msg_in: 0,
            hidden: 8,
            actions: 3,
            spherical: false,
            set: None,
        };
        let p = with_torch_rng(0, || Policy::new(&vs.root(), shape));
        let rows = SparseRows::from_dense(&[0.0, 1.0, 0.0, 0.0, 1.0], 5).unwrap();
        assert!(p.encode_obs_sparse(&rows, &[0]).is_err());
        let rows = SparseRows::from_dense(&[0.0, 1.0, 0.0, 0.0], 4).unwrap();
        assert!(p.encode_obs_sparse(&rows, &[0]).is_ok());
        assert!(p.encode_obs_sparse(&rows, &[1]).is_err());
    }

    #[test]
    fn shapes_with_and_without_messages() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let shape = NetShape {
            obs_in: 6,
            msg_in: 9,
            hidden: 32,
            actions: 5,
            spherical: false,
            set: None,
        };
        let p = with_torch_rng(0, || Policy::new(&vs.root(), shape));
        let z = p.encode_obs(&Tensor::zeros([4, 6], (Kind::Float, tch::Device::Cpu)));
        let m = Tensor::zeros([4, 9], (Kind::Float, tch::Device::Cpu));
        let (l, v) = p.heads(&z, Some(&m));
        assert_eq!(l.size(), vec![4, 5]);
        assert_eq!(v.size(), vec![4]);
    }

    /// The set encoder: one network for any number of senders, blind to their order and
    /// to silent ones.
    #[test]
    fn the_set_encoder_ignores_order_and_silence_and_takes_any_team() {
        let set = SetShape { slot: 10, group: 5 }; // K = 4, M = 2
        let shape = |senders: i64| NetShape {
            obs_in: 6,
            msg_in: senders * set.slot,
            hidden: 8,
            actions: 3,
            spherical: false,
            set: Some(set),
        };
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let p = with_torch_rng(1, || Policy::new(&vs.root(), shape(3)));
        let names: Vec<String> = vs.variables().into_keys().collect();
        assert!(
            names.iter().any(|n| n == "msg_enc.embed.weight"),
            "{names:?}"
        );
        // A sender's slot: two one-hots over 4 indices and silence.
        let slot = |a: usize, b: usize| {
            let mut v = vec![0.0f32; 10];
            v[a] = 1.0;
            v[5 + b] = 1.0;
            v
        };
        let silent = slot(4, 4);
        let row = |senders: &[Vec<f32>]| {
            let flat: Vec<f32> = senders.concat();
            Tensor::from_slice(&flat).view([1, flat.len() as i64])
        };
        let z = Tensor::ones([1, 8], (Kind::Float, tch::Device::Cpu));
        let out = |m: &Tensor| {
            let (logits, value) = tch::no_grad(|| p.heads(&z, Some(m)));
            let mut v: Vec<f32> = Vec::try_from(logits.flatten(0, -1)).unwrap();
            v.extend(Vec::<f32>::try_from(value).unwrap());
            v
        };
        let (a, b, c) = (slot(0, 3), slot(2, 1), slot(1, 1));
        let base = out(&row(&[a.clone(), b.clone(), c.clone()]));
        for perm in [[&b, &a, &c], [&c, &b, &a], [&a, &c, &b]] {
            let got = out(&row(&[perm[0].clone(), perm[1].clone(), perm[2].clone()]));
            for (x, y) in got.iter().zip(&base) {
                assert!(
                    (x - y).abs() < 1e-6,
                    "order changed the output: {got:?} vs {base:?}"
                );
            }
        }
        // A silent sender is an absent one: 3 senders with one silent = the 2 others.
        let with_silent = out(&row(&[a.clone(), silent.clone(), b.clone()]));
        let two = out(&row(&[a.clone(), b.clone()]));
        assert_eq!(with_silent, two);
        // And every sender silent is no sender at all; a fourth sender is taken too.
        assert_eq!(
            out(&row(&[silent.clone(), silent.clone()])),
            out(&row(&[silent]))
        );
        let four = out(&row(&[a, b, c.clone(), c]));
        assert_eq!(four.len(), base.len());
        assert_ne!(four, base, "a fourth voice is heard");
    }
}

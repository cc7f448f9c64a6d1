//! The policy network of DESIGN §6: observation encoder φ_o (frames → 32 → 32, tanh),
//! message encoder φ_m (received messages → 32 → 32, tanh), an actor (linear 64 → |A|)
//! and a value head beside it on the concatenation. Orthogonal init as in CleanRL
//! (√2 for hidden layers, 0.01 for the actor, 1 for the value head). Parameters are named
//! hierarchically (`obs_enc/l1`, `msg_enc/l2`, `actor`, `critic`, `scale_norm/r`).

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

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
}

/// The network of one agent.
#[derive(Debug)]
pub struct Policy {
    obs_enc: nn::Sequential,
    msg_enc: Option<nn::Sequential>,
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

fn mlp(p: nn::Path, i: i64, h: i64) -> nn::Sequential {
    let g = 2f64.sqrt();
    nn::seq()
        .add(linear(&p / "l1", i, h, g))
        .add_fn(|x| x.tanh())
        .add(linear(&p / "l2", h, h, g))
        .add_fn(|x| x.tanh())
}

impl Policy {
    /// Builds the network's parameters under `p`.
    pub fn new(p: &nn::Path, shape: NetShape) -> Self {
        let h = shape.hidden;
        let obs_enc = mlp(p / "obs_enc", shape.obs_in, h);
        let msg_enc = (shape.msg_in > 0).then(|| mlp(p / "msg_enc", shape.msg_in, h));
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
        let z = self.obs_enc.forward(obs);
        match &self.radius {
            Some(r) => scale_norm(&z, r),
            None => z,
        }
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

/// log π(a|s) and the entropy per row from logits.
pub fn logprob_entropy(logits: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
    let logp = logits.log_softmax(-1, Kind::Float);
    let lp = logp.gather(1, &actions.unsqueeze(1), false).squeeze_dim(1);
    let entropy = -(logp.exp() * &logp).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    (lp, entropy)
}

#[cfg(test)]
mod tests {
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

    #[test]
    fn shapes_with_and_without_messages() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let shape = NetShape {
            obs_in: 6,
            msg_in: 9,
            hidden: 32,
            actions: 5,
            spherical: false,
        };
        let p = with_torch_rng(0, || Policy::new(&vs.root(), shape));
        let z = p.encode_obs(&Tensor::zeros([4, 6], (Kind::Float, tch::Device::Cpu)));
        let m = Tensor::zeros([4, 9], (Kind::Float, tch::Device::Cpu));
        let (l, v) = p.heads(&z, Some(&m));
        assert_eq!(l.size(), vec![4, 5]);
        assert_eq!(v.size(), vec![4]);
    }
}

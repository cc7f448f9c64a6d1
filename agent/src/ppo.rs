//! PPO pieces in CleanRL's order: rollout storage, GAE in reverse, the clipped losses
//! and their debug statistics. The update loop itself is in [`crate::learner`].
//!
//! The losses are computed on the host with their gradient with respect to the logits and
//! the values ([`host_losses`]): a few hundred floats per minibatch, where libtorch's
//! two dozen small operators and their autograd nodes cost more than the arithmetic, and
//! whose vector kernels round by the CPU they run on. The same objective written in
//! libtorch operators ([`ppo_losses`], test builds) is the reference the host version is
//! tested against.

#[cfg(test)]
use tch::{Kind, Tensor};

/// A rollout's transitions as [`gae`] reads them, stored step-major (`[t * copies + b]`).
#[derive(Clone, Copy, Debug)]
pub struct Transitions<'a> {
    /// The reward of each transition (the discounted sum of its env steps' rewards when
    /// it spans several, see `discount`).
    pub rewards: &'a [f32],
    /// The value of the state each transition started from.
    pub values: &'a [f32],
    /// The episode ended after this transition (terminated or truncated): nothing of the
    /// next episode flows back into it.
    pub terminal: &'a [bool],
    /// What the next state is worth where `terminal` is set: the value of the final
    /// observation of an episode cut by the step limit, 0 where the task ended it.
    pub bootstrap: &'a [f32],
    /// γ^span: the discount of the next state's value, for a transition that spans `span`
    /// env steps (1 normally; more when the env applied the no-op for observations the
    /// agent did not act on).
    pub discount: &'a [f32],
}

/// Generalised advantage estimation over a rollout; `next_values` are the values of the
/// observations that follow the last step. Each transition discounts its successor by its
/// own `discount` (γ^span), and the λ-trace with it. Returns `(advantages, returns)`.
#[allow(clippy::needless_range_loop)] // b indexes the interleaved rollout, not one slice
pub fn gae(
    tr: Transitions<'_>,
    next_values: &[f32],
    copies: usize,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = tr.rewards.len();
    assert_eq!(n % copies, 0, "rollout length is a multiple of the copies");
    for len in [
        tr.values.len(),
        tr.terminal.len(),
        tr.bootstrap.len(),
        tr.discount.len(),
    ] {
        assert_eq!(len, n, "one entry per transition");
    }
    let steps = n / copies;
    let mut adv = vec![0.0f32; n];
    for b in 0..copies {
        let mut last = 0.0f32;
        for t in (0..steps).rev() {
            let i = t * copies + b;
            let next_v = if tr.terminal[i] {
                tr.bootstrap[i]
            } else if t + 1 == steps {
                next_values[b]
            } else {
                tr.values[i + copies]
            };
            let carry = if tr.terminal[i] { 0.0 } else { 1.0 };
            let delta = tr.rewards[i] + tr.discount[i] * next_v - tr.values[i];
            last = delta + tr.discount[i] * lambda * carry * last;
            adv[i] = last;
        }
    }
    let returns = adv.iter().zip(tr.values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// The losses of one minibatch, and CleanRL's debug statistics.
#[cfg(test)]
#[derive(Debug)]
pub struct Losses {
    /// Total loss to minimise.
    pub loss: Tensor,
    /// Clipped surrogate policy loss.
    pub pg_loss: f64,
    /// Value loss (clipped if asked).
    pub v_loss: f64,
    /// Mean entropy.
    pub entropy: f64,
    /// Mean of −log ratio.
    pub old_approx_kl: f64,
    /// Mean of (ratio − 1) − log ratio (Schulman's low-variance estimator).
    pub approx_kl: f64,
    /// Share of samples whose ratio was clipped.
    pub clipfrac: f64,
}

/// Coefficients of the PPO objective.
#[derive(Clone, Copy, Debug)]
pub struct LossCoefs {
    /// Surrogate clip ε.
    pub clip_coef: f64,
    /// Clip the value loss.
    pub clip_vloss: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f64,
    /// Value loss coefficient.
    pub vf_coef: f64,
    /// Normalise advantages within the minibatch.
    pub norm_adv: bool,
}

/// One minibatch, as [`ppo_losses`] reads it (all 1-D tensors of the same length).
#[cfg(test)]
#[derive(Debug)]
pub struct Minibatch<'a> {
    /// log π(a|s) under the current weights.
    pub new_logprob: &'a Tensor,
    /// log π(a|s) when the action was taken.
    pub old_logprob: &'a Tensor,
    /// Entropy of π(·|s) under the current weights.
    pub entropy: &'a Tensor,
    /// Advantages.
    pub advantages: &'a Tensor,
    /// V(s) under the current weights.
    pub new_value: &'a Tensor,
    /// V(s) when the action was taken.
    pub old_value: &'a Tensor,
    /// Value targets.
    pub returns: &'a Tensor,
    /// 1 where the policy chose the action the env applied, 0 where the env replaced a
    /// late action by the no-op: the surrogate is averaged over the chosen ones only
    /// (the policy did not pick the no-op, so its ratio says nothing about π). `None`:
    /// all were chosen.
    pub chosen: Option<&'a Tensor>,
}

/// PPO's clipped objective on one minibatch in libtorch operators, differentiated by
/// autograd: the reference for [`host_losses`].
#[cfg(test)]
pub fn ppo_losses(m: Minibatch<'_>, c: LossCoefs) -> Losses {
    let Minibatch {
        new_logprob,
        old_logprob,
        entropy,
        advantages,
        new_value,
        old_value,
        returns,
        chosen,
    } = m;
    let logratio = new_logprob - old_logprob;
    let ratio = logratio.exp();
    let (old_approx_kl, approx_kl, clipfrac) = tch::no_grad(|| {
        let old = (-&logratio).mean(Kind::Float).double_value(&[]);
        let kl = ((&ratio - 1.0) - &logratio)
            .mean(Kind::Float)
            .double_value(&[]);
        let cf = (&ratio - 1.0)
            .abs()
            .gt(c.clip_coef)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
        (old, kl, cf)
    });
    let adv = if c.norm_adv && advantages.size()[0] > 1 {
        (advantages - advantages.mean(Kind::Float)) / (advantages.std(true) + 1e-8)
    } else {
        advantages.shallow_clone()
    };
    let pg1 = -&adv * &ratio;
    let pg2 = -&adv * ratio.clamp(1.0 - c.clip_coef, 1.0 + c.clip_coef);
    let pg = pg1.max_other(&pg2);
    let pg_loss = match chosen {
        Some(w) => (pg * w).sum(Kind::Float) / w.sum(Kind::Float).clamp_min(1.0),
        None => pg.mean(Kind::Float),
    };
    let v_unclipped = (new_value - returns).pow_tensor_scalar(2);
    let v_loss = if c.clip_vloss {
        let v_clipped = old_value + (new_value - old_value).clamp(-c.clip_coef, c.clip_coef);
        let v_clipped_loss = (v_clipped - returns).pow_tensor_scalar(2);
        v_unclipped.max_other(&v_clipped_loss).mean(Kind::Float) * 0.5
    } else {
        v_unclipped.mean(Kind::Float) * 0.5
    };
    let ent = entropy.mean(Kind::Float);
    let loss = &pg_loss - &ent * c.ent_coef + &v_loss * c.vf_coef;
    Losses {
        pg_loss: pg_loss.double_value(&[]),
        v_loss: v_loss.double_value(&[]),
        entropy: ent.double_value(&[]),
        old_approx_kl,
        approx_kl,
        clipfrac,
        loss,
    }
}

/// One minibatch on the host, as [`host_losses`] reads it: `m` rows, the logits row-major
/// (`m × actions`), everything else one entry per row.
#[derive(Clone, Copy, Debug)]
pub struct HostMinibatch<'a> {
    /// Action logits under the current weights (`m × actions`).
    pub logits: &'a [f32],
    /// Number of actions (the logits' row length).
    pub actions: usize,
    /// The action taken in each row.
    pub action: &'a [i64],
    /// log π(a|s) when the action was taken.
    pub old_logprob: &'a [f32],
    /// Advantages.
    pub advantages: &'a [f32],
    /// V(s) under the current weights.
    pub new_value: &'a [f32],
    /// V(s) when the action was taken.
    pub old_value: &'a [f32],
    /// Value targets.
    pub returns: &'a [f32],
    /// 1 where the policy chose the applied action, 0 where the
    /// env replaced it by the no-op; `None`: all were chosen.
    pub chosen: Option<&'a [f32]>,
}

/// The losses of one minibatch computed on the host, CleanRL's debug statistics, and the
/// loss's gradient with respect to the logits and the values (written by [`host_losses`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HostLosses {
    /// Total loss (`pg_loss − ent_coef · entropy + vf_coef · v_loss`).
    pub loss: f64,
    /// Clipped surrogate policy loss.
    pub pg_loss: f64,
    /// Value loss (clipped if asked).
    pub v_loss: f64,
    /// Mean entropy.
    pub entropy: f64,
    /// Mean of −log ratio.
    pub old_approx_kl: f64,
    /// Mean of (ratio − 1) − log ratio.
    pub approx_kl: f64,
    /// Share of samples whose ratio was clipped.
    pub clipfrac: f64,
}

/// log-softmax of one row into `logp`, in f64 (its `exp` and `ln` are libm's double ones,
/// whose f32 roundings are the same on every machine, unlike the vector kernels libtorch
/// picks by CPU).
fn log_softmax_row(logits: &[f32], logp: &mut [f64]) {
    let max = logits
        .iter()
        .fold(f64::NEG_INFINITY, |m, &l| m.max(l as f64));
    let sum: f64 = logits.iter().map(|&l| (l as f64 - max).exp()).sum();
    let lse = max + sum.ln();
    for (o, &l) in logp.iter_mut().zip(logits) {
        *o = l as f64 - lse;
    }
}

/// PPO's clipped objective on one minibatch, computed on the host with its gradient: the
/// same loss as [`ppo_losses`] (to float rounding; tested against libtorch's autograd), in
/// a fixed order of operations, so its bits do not depend on the CPU. `d_logits` (`m ×
/// actions`) and `d_value` (`m`) receive ∂loss/∂logits and ∂loss/∂values; the caller hands
/// them to libtorch's backward through the network below the heads.
///
/// Where two terms of a `max` are equal the gradient is split between them, and a clamp at
/// its bound passes the gradient, as libtorch's `maximum` and `clamp` do.
pub fn host_losses(
    mb: &HostMinibatch<'_>,
    c: LossCoefs,
    d_logits: &mut [f32],
    d_value: &mut [f32],
) -> HostLosses {
    let m = mb.action.len();
    let a = mb.actions;
    debug_assert_eq!(mb.logits.len(), m * a);
    debug_assert_eq!(d_logits.len(), m * a);
    debug_assert_eq!(d_value.len(), m);
    for len in [
        mb.old_logprob.len(),
        mb.advantages.len(),
        mb.new_value.len(),
        mb.old_value.len(),
        mb.returns.len(),
    ] {
        debug_assert_eq!(len, m);
    }
    if m == 0 {
        return HostLosses {
            loss: 0.0,
            pg_loss: f64::NAN,
            v_loss: f64::NAN,
            entropy: f64::NAN,
            old_approx_kl: f64::NAN,
            approx_kl: f64::NAN,
            clipfrac: f64::NAN,
        };
    }
    let mf = m as f64;
    // Advantage normalisation within the minibatch (unbiased std, as libtorch's `std`).
    let (adv_mean, adv_scale) = if c.norm_adv && m > 1 {
        let mean = mb.advantages.iter().map(|&x| x as f64).sum::<f64>() / mf;
        let var = mb
            .advantages
            .iter()
            .map(|&x| (x as f64 - mean).powi(2))
            .sum::<f64>()
            / (mf - 1.0);
        (mean, 1.0 / (var.sqrt() + 1e-8))
    } else {
        (0.0, 1.0)
    };
    // Each row's weight in the policy loss.
    let pg_den = match mb.chosen {
        Some(w) => w.iter().map(|&x| x as f64).sum::<f64>().max(1.0),
        None => mf,
    };
    let (lo, hi) = ((1.0 - c.clip_coef) as f32, (1.0 + c.clip_coef) as f32);
    let vclip = c.clip_coef as f32;
    let mut logp = vec![0.0f64; a];
    let (mut pg_sum, mut v_sum, mut ent_sum) = (0.0f64, 0.0f64, 0.0f64);
    let (mut old_kl, mut kl, mut clipped) = (0.0f64, 0.0f64, 0usize);
    for i in 0..m {
        let row = &mb.logits[i * a..(i + 1) * a];
        log_softmax_row(row, &mut logp);
        let act = mb.action[i] as usize;
        let h: f64 = -logp.iter().map(|&lp| lp.exp() * lp).sum::<f64>();
        ent_sum += h;
        // The surrogate.
        let logratio = (logp[act] - mb.old_logprob[i] as f64) as f32;
        let ratio = (logratio as f64).exp() as f32;
        old_kl += -(logratio as f64);
        kl += (ratio as f64 - 1.0) - logratio as f64;
        clipped += usize::from((ratio - 1.0).abs() > c.clip_coef as f32);
        let adv = ((mb.advantages[i] as f64 - adv_mean) * adv_scale) as f32;
        let pg1 = -adv * ratio;
        let pg2 = -adv * ratio.clamp(lo, hi);
        let w = mb.chosen.map_or(1.0, |w| w[i] as f64);
        pg_sum += w * pg1.max(pg2) as f64;
        // ∂pg/∂ratio: through pg1 where it is the larger, through the clamp (which passes
        // the gradient only inside its bounds) where pg2 is; half each on a tie.
        let inside = (lo..=hi).contains(&ratio);
        let d_pg = if pg1 > pg2 {
            1.0
        } else if pg1 < pg2 {
            if inside {
                1.0
            } else {
                0.0
            }
        } else {
            0.5 + if inside { 0.5 } else { 0.0 }
        };
        let g_logratio = w / pg_den * d_pg * -(adv as f64) * ratio as f64;
        // The entropy bonus: ∂H/∂l_j = −p_j (log p_j + H), times −ent_coef / m.
        let g_ent = c.ent_coef / mf;
        let dl = &mut d_logits[i * a..(i + 1) * a];
        for (j, (d, &lp)) in dl.iter_mut().zip(logp.iter()).enumerate() {
            let p = lp.exp();
            let onehot = if j == act { 1.0 } else { 0.0 };
            *d = (g_logratio * (onehot - p) + g_ent * p * (lp + h)) as f32;
        }
        // The value loss.
        let (v, old, ret) = (mb.new_value[i], mb.old_value[i], mb.returns[i]);
        let e_u = v - ret;
        let sq_u = e_u * e_u;
        let d_v = if c.clip_vloss {
            let dv = v - old;
            let v_c = old + dv.clamp(-vclip, vclip);
            let e_c = v_c - ret;
            let sq_c = e_c * e_c;
            let pass = if (-vclip..=vclip).contains(&dv) {
                1.0
            } else {
                0.0
            };
            v_sum += sq_u.max(sq_c) as f64;
            let (gu, gc) = (2.0 * e_u as f64, 2.0 * e_c as f64 * pass);
            if sq_u > sq_c {
                gu
            } else if sq_u < sq_c {
                gc
            } else {
                0.5 * (gu + gc)
            }
        } else {
            v_sum += sq_u as f64;
            2.0 * e_u as f64
        };
        d_value[i] = (c.vf_coef * 0.5 / mf * d_v) as f32;
    }
    let pg_loss = pg_sum / pg_den;
    let v_loss = 0.5 * v_sum / mf;
    let entropy = ent_sum / mf;
    HostLosses {
        loss: pg_loss - c.ent_coef * entropy + c.vf_coef * v_loss,
        pg_loss,
        v_loss,
        entropy,
        old_approx_kl: old_kl / mf,
        approx_kl: kl / mf,
        clipfrac: clipped as f64 / mf,
    }
}

/// Explained variance 1 − Var(y − ŷ)/Var(y), NaN when Var(y) = 0 (as in CleanRL).
pub fn explained_variance(pred: &[f32], target: &[f32]) -> f64 {
    let n = target.len() as f64;
    if n == 0.0 {
        return f64::NAN;
    }
    let mean = |xs: &mut dyn Iterator<Item = f64>| xs.sum::<f64>() / n;
    let my = mean(&mut target.iter().map(|&x| x as f64));
    let vy = mean(&mut target.iter().map(|&x| (x as f64 - my).powi(2)));
    let d: Vec<f64> = target
        .iter()
        .zip(pred)
        .map(|(&y, &p)| (y - p) as f64)
        .collect();
    let md = mean(&mut d.iter().copied());
    let vd = mean(&mut d.iter().map(|&x| (x - md).powi(2)));
    if vy == 0.0 {
        f64::NAN
    } else {
        1.0 - vd / vy
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Transitions of one-step spans at discount γ, no bootstrap.
    fn plain<'a>(
        rewards: &'a [f32],
        values: &'a [f32],
        terminal: &'a [bool],
        zeros: &'a [f32],
        discount: &'a [f32],
    ) -> Transitions<'a> {
        Transitions {
            rewards,
            values,
            terminal,
            bootstrap: zeros,
            discount,
        }
    }

    #[test]
    fn gae_matches_hand_computed_values() {
        // One copy, three steps, γ = 0.5, λ = 0.5, the episode ends after step 1.
        let rewards = [1.0, 2.0, 3.0];
        let values = [0.5, 1.0, 2.0];
        let terminal = [false, true, false];
        let tr = plain(&rewards, &values, &terminal, &[0.0; 3], &[0.5; 3]);
        let (adv, ret) = gae(tr, &[4.0], 1, 0.5);
        // t=2: δ = 3 + 0.5·4 − 2 = 3;             A2 = 3
        // t=1: δ = 2 + 0 − 1 = 1 (terminal);      A1 = 1
        // t=0: δ = 1 + 0.5·1 − 0.5 = 1;           A0 = 1 + 0.25·1 = 1.25
        let want = [1.25, 1.0, 3.0];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        assert!((ret[0] - 1.75).abs() < 1e-6 && (ret[2] - 5.0).abs() < 1e-6);
    }

    #[test]
    fn a_truncated_step_bootstraps_from_its_final_observation() {
        // The same rollout, but the episode was cut by the step limit after step 1, and
        // its final observation is worth 6: step 1 bootstraps from it, and nothing of the
        // next episode (steps 2…) flows back.
        let rewards = [1.0, 2.0, 3.0];
        let values = [0.5, 1.0, 2.0];
        let terminal = [false, true, false];
        let tr = Transitions {
            bootstrap: &[0.0, 6.0, 0.0],
            ..plain(&rewards, &values, &terminal, &[0.0; 3], &[0.5; 3])
        };
        let (adv, _) = gae(tr, &[4.0], 1, 0.5);
        // t=2: A2 = 3 as before.
        // t=1: δ = 2 + 0.5·6 − 1 = 4;              A1 = 4 (no trace from t=2)
        // t=0: δ = 1 + 0.5·1 − 0.5 = 1;            A0 = 1 + 0.25·4 = 2
        let want = [2.0, 4.0, 3.0];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        // A real termination ignores the bootstrap slot only if it is 0: the learner
        // writes 0 there.
        let tr = plain(&rewards, &values, &terminal, &[0.0; 3], &[0.5; 3]);
        assert_eq!(gae(tr, &[4.0], 1, 0.5).0[1], 1.0);
    }

    #[test]
    fn a_transition_over_two_env_steps_discounts_its_successor_twice() {
        // Step 0 spans two env steps (the env applied the no-op for a skipped observation):
        // its successor's value and trace are discounted by γ² = 0.25 instead of γ = 0.5.
        let rewards = [1.0, 2.0];
        let values = [0.5, 1.0];
        let terminal = [false, false];
        let tr = plain(&rewards, &values, &terminal, &[0.0; 2], &[0.25, 0.5]);
        let (adv, _) = gae(tr, &[2.0], 1, 0.5);
        // t=1: δ = 2 + 0.5·2 − 1 = 2;              A1 = 2
        // t=0: δ = 1 + 0.25·1 − 0.5 = 0.75;        A0 = 0.75 + 0.25·0.5·2 = 1
        assert!(
            (adv[1] - 2.0).abs() < 1e-6 && (adv[0] - 1.0).abs() < 1e-6,
            "{adv:?}"
        );
    }

    #[test]
    fn gae_keeps_copies_apart() {
        // Two copies interleaved step-major; copy 1 has zero rewards.
        let rewards = [1.0, 0.0, 1.0, 0.0];
        let values = [0.0; 4];
        let terminal = [false; 4];
        let tr = plain(&rewards, &values, &terminal, &[0.0; 4], &[1.0; 4]);
        let (adv, _) = gae(tr, &[0.0, 0.0], 2, 1.0);
        assert_eq!(adv, vec![2.0, 0.0, 1.0, 0.0]);
    }

    fn t(xs: &[f32]) -> Tensor {
        Tensor::from_slice(xs)
    }

    #[test]
    fn clipped_surrogate_on_a_small_case() {
        // Ratios e^0.5 ≈ 1.6487 with advantage +1 and e^-0.5 ≈ 0.6065 with advantage −1:
        // both are outside [0.8, 1.2], so the pessimistic (max) term is the clipped one.
        let c = LossCoefs {
            clip_coef: 0.2,
            clip_vloss: false,
            ent_coef: 0.0,
            vf_coef: 0.0,
            norm_adv: false,
        };
        let old = t(&[0.0, 0.0]);
        let new = t(&[0.5, -0.5]);
        let adv = t(&[1.0, -1.0]);
        let zero = t(&[0.0, 0.0]);
        let mb = |chosen| Minibatch {
            new_logprob: &new,
            old_logprob: &old,
            entropy: &zero,
            advantages: &adv,
            new_value: &zero,
            old_value: &zero,
            returns: &zero,
            chosen,
        };
        let l = ppo_losses(mb(None), c);
        // Sample 0: max(−1·1.6487, −1·1.2) = −1.2. Sample 1: max(0.6065, 0.8) = 0.8.
        assert!(
            (l.pg_loss - (-1.2 + 0.8) / 2.0).abs() < 1e-5,
            "{}",
            l.pg_loss
        );
        assert_eq!(l.clipfrac, 1.0);
        let kl = ((0.5f64.exp() - 1.0 - 0.5) + ((-0.5f64).exp() - 1.0 + 0.5)) / 2.0;
        assert!((l.approx_kl - kl).abs() < 1e-5);
        // Sample 1's action was the env's no-op, not the policy's: only sample 0 counts.
        let only_first = t(&[1.0, 0.0]);
        let l = ppo_losses(mb(Some(&only_first)), c);
        assert!((l.pg_loss - (-1.2)).abs() < 1e-5, "{}", l.pg_loss);
        // And its gradient reaches sample 0 only (the clipped term has none: both are
        // clipped, so try a ratio inside the clip range).
        let new = t(&[0.1, -0.1]).set_requires_grad(true);
        let l = ppo_losses(
            Minibatch {
                new_logprob: &new,
                ..mb(Some(&only_first))
            },
            c,
        );
        l.loss.backward();
        let g = Vec::<f32>::try_from(new.grad()).unwrap();
        assert!(g[0] < 0.0 && g[1] == 0.0, "{g:?}");
    }

    #[test]
    fn value_loss_clipping_takes_the_larger_error() {
        let c = LossCoefs {
            clip_coef: 0.2,
            clip_vloss: true,
            ent_coef: 0.0,
            vf_coef: 1.0,
            norm_adv: false,
        };
        let zero = t(&[0.0]);
        // old value 0, new 1, return 1: unclipped error 0, clipped (0.2) error 0.64.
        let one = t(&[1.0]);
        let l = ppo_losses(
            Minibatch {
                new_logprob: &zero,
                old_logprob: &zero,
                entropy: &zero,
                advantages: &zero,
                new_value: &one,
                old_value: &zero,
                returns: &one,
                chosen: None,
            },
            c,
        );
        assert!((l.v_loss - 0.5 * 0.64).abs() < 1e-6, "{}", l.v_loss);
    }

    /// Deterministic pseudo-random floats in [-scale, scale).
    fn noise(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        crate::adam::tests::param(n, seed, 2.0 * scale)
    }

    #[test]
    fn host_losses_and_gradients_equal_libtorchs_autograd() {
        use crate::net::logprob_entropy;
        let (m, a) = (37usize, 5usize);
        for (case, (norm_adv, clip_vloss, masked)) in [
            (false, false, false),
            (true, true, false),
            (true, false, true),
            (false, true, true),
        ]
        .into_iter()
        .enumerate()
        {
            let seed = 10 * case as u64;
            let logits = noise(m * a, seed + 1, 2.0);
            let action: Vec<i64> = noise(m, seed + 2, 1.0)
                .iter()
                .map(|x| ((x + 1.0) * 2.5) as i64 % a as i64)
                .collect();
            // Old log-probabilities near the new ones: ratios inside and outside the clip
            // range.
            let lt = Tensor::from_slice(&logits).view([m as i64, a as i64]);
            let at = Tensor::from_slice(&action);
            let (lp0, _) = logprob_entropy(&lt, &at);
            let lp0 = Vec::<f32>::try_from(lp0).unwrap();
            let old_logprob: Vec<f32> = lp0
                .iter()
                .zip(noise(m, seed + 3, 0.4))
                .map(|(l, d)| l + d)
                .collect();
            let advantages = noise(m, seed + 4, 3.0);
            let new_value = noise(m, seed + 5, 1.0);
            let old_value: Vec<f32> = new_value
                .iter()
                .zip(noise(m, seed + 6, 0.5))
                .map(|(v, d)| v + d)
                .collect();
            let returns = noise(m, seed + 7, 2.0);
            let chosen: Vec<f32> = (0..m).map(|i| if i % 4 == 1 { 0.0 } else { 1.0 }).collect();
            let c = LossCoefs {
                clip_coef: 0.2,
                clip_vloss,
                ent_coef: 0.03,
                vf_coef: 0.5,
                norm_adv,
            };
            // libtorch, differentiated by autograd.
            let lt = lt.set_requires_grad(true);
            let vt = Tensor::from_slice(&new_value).set_requires_grad(true);
            let (new_lp, ent) = logprob_entropy(&lt, &at);
            let w = Tensor::from_slice(&chosen);
            let (ol, adv, ov, ret) = (t(&old_logprob), t(&advantages), t(&old_value), t(&returns));
            let want = ppo_losses(
                Minibatch {
                    new_logprob: &new_lp,
                    old_logprob: &ol,
                    entropy: &ent,
                    advantages: &adv,
                    new_value: &vt,
                    old_value: &ov,
                    returns: &ret,
                    chosen: masked.then_some(&w),
                },
                c,
            );
            want.loss.backward();
            let want_dl = Vec::<f32>::try_from(lt.grad().flatten(0, -1)).unwrap();
            let want_dv = Vec::<f32>::try_from(vt.grad()).unwrap();
            // The host.
            let (mut dl, mut dv) = (vec![0.0; m * a], vec![0.0; m]);
            let got = host_losses(
                &HostMinibatch {
                    logits: &logits,
                    actions: a,
                    action: &action,
                    old_logprob: &old_logprob,
                    advantages: &advantages,
                    new_value: &new_value,
                    old_value: &old_value,
                    returns: &returns,
                    chosen: masked.then_some(chosen.as_slice()),
                },
                c,
                &mut dl,
                &mut dv,
            );
            assert!(
                got.clipfrac > 0.1 && got.clipfrac < 0.9,
                "case {case}: {got:?}"
            );
            let close = |x: f64, y: f64, what: &str| {
                assert!(
                    (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                    "case {case} {what}: {x} vs {y}"
                );
            };
            close(got.loss, want.loss.double_value(&[]), "loss");
            close(got.pg_loss, want.pg_loss, "pg_loss");
            close(got.v_loss, want.v_loss, "v_loss");
            close(got.entropy, want.entropy, "entropy");
            close(got.old_approx_kl, want.old_approx_kl, "old_approx_kl");
            close(got.approx_kl, want.approx_kl, "approx_kl");
            close(got.clipfrac, want.clipfrac, "clipfrac");
            for (i, (x, y)) in dl.iter().zip(&want_dl).enumerate() {
                close(*x as f64, *y as f64, &format!("d_logits[{i}]"));
            }
            for (i, (x, y)) in dv.iter().zip(&want_dv).enumerate() {
                close(*x as f64, *y as f64, &format!("d_value[{i}]"));
            }
            // Not trivially zero: every row's logits and values get a gradient.
            assert!(dl.chunks(a).all(|r| r.iter().any(|&g| g != 0.0)));
            assert!(dv.iter().any(|&g| g != 0.0));
        }
    }

    #[test]
    fn explained_variance_by_hand() {
        assert!((explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[0.0, 0.0], &[1.0, 1.0]).is_nan());
        assert!((explained_variance(&[0.0, 0.0], &[1.0, -1.0]) - 0.0).abs() < 1e-12);
    }
}

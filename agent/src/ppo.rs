//! PPO pieces in CleanRL's order: rollout storage, GAE in reverse, the clipped losses
//! and their debug statistics. The update loop itself is in [`crate::learner`].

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

/// PPO's clipped objective on one minibatch.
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

    #[test]
    fn explained_variance_by_hand() {
        assert!((explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[0.0, 0.0], &[1.0, 1.0]).is_nan());
        assert!((explained_variance(&[0.0, 0.0], &[1.0, -1.0]) - 0.0).abs() < 1e-12);
    }
}

//! PPO pieces in CleanRL's order: rollout storage, GAE in reverse, the clipped losses
//! and their debug statistics. The update loop itself is in [`crate::learner`].

use tch::{Kind, Tensor};

/// Generalised advantage estimation over a rollout stored step-major (`[t * copies + b]`).
///
/// `terminal[t*B+b]` says the episode of copy b ended after the action at step t;
/// `next_values` are the values of the observations that follow the last step.
/// Returns `(advantages, returns)`.
#[allow(clippy::needless_range_loop)] // b indexes the interleaved rollout, not one slice
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminal: &[bool],
    next_values: &[f32],
    copies: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    assert_eq!(n % copies, 0, "rollout length is a multiple of the copies");
    let steps = n / copies;
    let mut adv = vec![0.0f32; n];
    for b in 0..copies {
        let mut last = 0.0f32;
        for t in (0..steps).rev() {
            let i = t * copies + b;
            let next_v = if t + 1 == steps {
                next_values[b]
            } else {
                values[i + copies]
            };
            let nonterminal = if terminal[i] { 0.0 } else { 1.0 };
            let delta = rewards[i] + gamma * next_v * nonterminal - values[i];
            last = delta + gamma * lambda * nonterminal * last;
            adv[i] = last;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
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

/// PPO's clipped objective on one minibatch (all 1-D tensors of the same length).
#[allow(clippy::too_many_arguments)]
pub fn ppo_losses(
    new_logprob: &Tensor,
    old_logprob: &Tensor,
    entropy: &Tensor,
    advantages: &Tensor,
    new_value: &Tensor,
    old_value: &Tensor,
    returns: &Tensor,
    c: LossCoefs,
) -> Losses {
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
    let pg_loss = pg1.max_other(&pg2).mean(Kind::Float);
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

    #[test]
    fn gae_matches_hand_computed_values() {
        // One copy, three steps, γ = 0.5, λ = 0.5, the episode ends after step 1.
        let rewards = [1.0, 2.0, 3.0];
        let values = [0.5, 1.0, 2.0];
        let terminal = [false, true, false];
        let (adv, ret) = gae(&rewards, &values, &terminal, &[4.0], 1, 0.5, 0.5);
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
    fn gae_keeps_copies_apart() {
        // Two copies interleaved step-major; copy 1 has zero rewards.
        let rewards = [1.0, 0.0, 1.0, 0.0];
        let values = [0.0; 4];
        let terminal = [false; 4];
        let (adv, _) = gae(&rewards, &values, &terminal, &[0.0, 0.0], 2, 1.0, 1.0);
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
        let l = ppo_losses(&new, &old, &zero, &adv, &zero, &zero, &zero, c);
        // Sample 0: max(−1·1.6487, −1·1.2) = −1.2. Sample 1: max(0.6065, 0.8) = 0.8.
        assert!(
            (l.pg_loss - (-1.2 + 0.8) / 2.0).abs() < 1e-5,
            "{}",
            l.pg_loss
        );
        assert_eq!(l.clipfrac, 1.0);
        let kl = ((0.5f64.exp() - 1.0 - 0.5) + ((-0.5f64).exp() - 1.0 + 0.5)) / 2.0;
        assert!((l.approx_kl - kl).abs() < 1e-5);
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
        let l = ppo_losses(&zero, &zero, &zero, &zero, &t(&[1.0]), &zero, &t(&[1.0]), c);
        assert!((l.v_loss - 0.5 * 0.64).abs() < 1e-6, "{}", l.v_loss);
    }

    #[test]
    fn explained_variance_by_hand() {
        assert!((explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[0.0, 0.0], &[1.0, 1.0]).is_nan());
        assert!((explained_variance(&[0.0, 0.0], &[1.0, -1.0]) - 0.0).abs() < 1e-12);
    }
}

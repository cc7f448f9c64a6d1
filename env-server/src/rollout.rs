//! Random-policy rollouts (the paper's "Random" rows) and the environment speed
//! benchmark, both on a [`VecEnv`] with uniformly random actions.

use std::time::Instant;

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::envs::{EnvConfig, EnvRng};
use crate::vec_env::{copy_rng, VecEnv};
use crate::{Error, Result};

/// Copies a rollout steps together.
const ROLLOUT_COPIES: usize = 8;

/// Outcome of [`random_rollout`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RolloutReport {
    /// Environment name.
    pub env: String,
    /// Agent count.
    pub agents: usize,
    /// Episodes played.
    pub episodes: usize,
    /// Mean over episodes of the mean over agents of the episode return.
    pub mean_reward: f64,
    /// Fraction of episodes that ended in success.
    pub success_rate: f64,
    /// Mean episode length in steps.
    pub mean_steps: f64,
}

/// Outcome of [`bench()`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// Environment name.
    pub env: String,
    /// Copies stepped together.
    pub copies: usize,
    /// Steps of single copies per second (one `VecEnv::step` counts `copies`),
    /// observation encoding and random action drawing included.
    pub env_steps_per_sec: f64,
}

/// A uniformly random action in `0..n` (multiply-shift; the bias is below 2^-29).
#[inline]
fn random_action(rng: &mut EnvRng, n: usize) -> u8 {
    ((rng.next_u32() as u64 * n as u64) >> 32) as u8
}

/// The rng of the random policy, apart from every copy's.
fn policy_rng(seed: u64) -> EnvRng {
    copy_rng(seed ^ 0x5EED_0FA1_1AC7, usize::MAX)
}

/// Plays `episodes` episodes with uniformly random actions and reports mean reward,
/// success rate and mean length. The episodes are spread evenly over a few copies
/// (each copy plays a fixed share, so short episodes are not over-counted); the result
/// depends only on `cfg`, `episodes` and `seed`.
pub fn random_rollout(cfg: &EnvConfig, episodes: usize, seed: u64) -> Result<RolloutReport> {
    if episodes == 0 {
        return Err(Error::InvalidConfig("episodes must be at least 1".into()));
    }
    let copies = episodes.min(ROLLOUT_COPIES);
    let mut venv = VecEnv::new(cfg, copies, seed)?;
    let spec = venv.spec().clone();
    let quota: Vec<usize> = (0..copies)
        .map(|b| episodes / copies + usize::from(b < episodes % copies))
        .collect();
    let mut played = vec![0usize; copies];
    let mut rng = policy_rng(seed);
    let mut actions = vec![0u8; copies * spec.agents];
    let (mut done, mut reward, mut successes, mut steps) = (0usize, 0.0f64, 0usize, 0u64);
    while done < episodes {
        for a in actions.iter_mut() {
            *a = random_action(&mut rng, spec.actions);
        }
        for rec in venv.step(&actions) {
            if played[rec.copy] >= quota[rec.copy] {
                continue;
            }
            played[rec.copy] += 1;
            done += 1;
            reward += rec.returns.iter().map(|&r| r as f64).sum::<f64>() / spec.agents as f64;
            successes += rec.success as usize;
            steps += rec.steps as u64;
        }
    }
    let n = episodes as f64;
    Ok(RolloutReport {
        env: spec.name.as_str().to_string(),
        agents: spec.agents,
        episodes,
        mean_reward: reward / n,
        success_rate: successes as f64 / n,
        mean_steps: steps as f64 / n,
    })
}

/// Steps `copies` copies with random actions for `seconds` seconds (wall clock) and
/// reports env steps per second, one env step being one step of one copy.
pub fn bench(cfg: &EnvConfig, copies: usize, seconds: f64, seed: u64) -> Result<BenchReport> {
    if !(seconds.is_finite() && seconds > 0.0) {
        return Err(Error::InvalidConfig(format!(
            "seconds must be positive, got {seconds}"
        )));
    }
    let mut venv = VecEnv::new(cfg, copies, seed)?;
    let (agents, n_actions) = (venv.spec().agents, venv.spec().actions);
    let mut rng = policy_rng(seed);
    let mut actions = vec![0u8; copies * agents];
    // Look at the clock about every 4096 env steps.
    let check_every = (4096 / copies).max(1) as u64;
    let start = Instant::now();
    let mut iters = 0u64;
    let mut until_check = check_every;
    let elapsed = loop {
        for a in actions.iter_mut() {
            *a = random_action(&mut rng, n_actions);
        }
        venv.step(&actions);
        iters += 1;
        until_check -= 1;
        if until_check == 0 {
            until_check = check_every;
            let t = start.elapsed().as_secs_f64();
            if t >= seconds {
                break t;
            }
        }
    };
    Ok(BenchReport {
        env: cfg.name.as_str().to_string(),
        copies,
        env_steps_per_sec: (iters * copies as u64) as f64 / elapsed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::EnvName;

    fn cfg(name: EnvName, agents: usize) -> EnvConfig {
        EnvConfig::new(name, Some(agents)).unwrap()
    }

    #[test]
    fn rollout_is_deterministic_and_counts_exactly() {
        let c = cfg(EnvName::ClosedRooms, 2);
        let a = random_rollout(&c, 37, 4).unwrap();
        let b = random_rollout(&c, 37, 4).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.episodes, 37);
        assert_eq!(a.env, "closedrooms");
        assert!(a.mean_steps >= 1.0 && a.mean_steps <= 16.0);
        assert!((0.0..=1.0).contains(&a.success_rate));
        assert_ne!(random_rollout(&c, 37, 5).unwrap(), a);
        assert!(random_rollout(&c, 0, 4).is_err());
    }

    #[test]
    fn random_lbf_runs_out_of_time_with_about_minus_one() {
        let r = random_rollout(&cfg(EnvName::Lbf, 2), 50, 0).unwrap();
        assert!(r.mean_steps > 120.0, "{r:?}");
        assert!(r.mean_reward < -0.8, "{r:?}");
    }

    #[test]
    fn random_bottleneck_rarely_succeeds() {
        let r = random_rollout(&cfg(EnvName::Bottleneck, 2), 200, 0).unwrap();
        assert!(r.success_rate < 0.1, "{r:?}");
        assert!(r.mean_reward < -0.5, "{r:?}");
        assert_eq!(r.agents, 2);
    }

    #[test]
    fn bench_reports_a_rate_and_rejects_bad_input() {
        let r = bench(&cfg(EnvName::Lbf, 2), 2, 0.05, 0).unwrap();
        assert!(r.env_steps_per_sec > 1000.0, "{r:?}");
        assert_eq!(r.copies, 2);
        assert!(bench(&cfg(EnvName::Lbf, 2), 0, 0.05, 0).is_err());
        assert!(bench(&cfg(EnvName::Lbf, 2), 1, 0.0, 0).is_err());
        assert!(bench(&cfg(EnvName::Lbf, 2), 1, f64::NAN, 0).is_err());
    }

    #[test]
    fn random_action_covers_the_range_uniformly() {
        let mut rng = policy_rng(0);
        let mut counts = [0usize; 6];
        for _ in 0..60_000 {
            counts[random_action(&mut rng, 6) as usize] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
    }
}

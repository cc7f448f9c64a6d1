//! An in-process two-agent referential game, to check that communication works end to
//! end inside the learner without any bus: the speaker sees a random bit at the first
//! step of each two-step episode; at the second step the listener, which never sees the
//! bit, must choose the action equal to it, using the speaker's message of the first
//! step. Both receive 1 for a right choice, 0 otherwise. Without communication the best
//! is a coin flip.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::comm::{discrete_input, latent_input, Heard};
use crate::config::{AgentConfig, CommMode};
use crate::learner::{Learner, LearnerSpec, Observed};
use crate::Result;

/// Trains a speaker and a listener for `updates` PPO updates with `copies` copies, then
/// returns the listener's success rate over `eval_episodes` evaluation episodes; messages
/// of the discrete modes carry `msg_indices` indices (`--msg-indices`).
#[allow(clippy::needless_range_loop)] // k indexes several per-agent arrays at once
pub fn referential_game(
    mode: CommMode,
    msg_indices: usize,
    updates: u64,
    copies: usize,
    seed: u64,
    eval_episodes: usize,
) -> Result<f64> {
    let cfg = AgentConfig {
        comm: mode,
        k: Some(4),
        msg_indices,
        num_steps: Some(16),
        learning_rate: Some(5e-3),
        ..AgentConfig::default()
    }
    .resolve("game", 2)?;
    let total = updates * (cfg.num_steps * copies) as u64;
    let spec = |agent| LearnerSpec {
        agent,
        agents: 2,
        copies,
        obs_dim: 3,
        actions: 2,
        noop: 0,
        total_steps: total,
        seed: seed + agent as u64,
        may_lack_body: false,
    };
    let mut agents = [
        Learner::new(cfg.clone(), spec(0))?,
        Learner::new(cfg.clone(), spec(1))?,
    ];
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut bits: Vec<u8> = (0..copies).map(|_| rng.random_range(0..2)).collect();
    let mut phase = 0u8; // 0: the speaker sees the bit; 1: the listener decides.
    let mut rewards = vec![0.0f32; copies];
    let mut dones = vec![true; copies];
    let mut last_idx: [Vec<u8>; 2] = [
        vec![protocol::SILENCE; copies],
        vec![protocol::SILENCE; copies],
    ];
    let mut last_vec: [Vec<f32>; 2] = [vec![0.0; copies * 32], vec![0.0; copies * 32]];
    let mut msg = [
        vec![0.0f32; agents[0].msg_in() * copies],
        vec![0.0f32; agents[1].msg_in() * copies],
    ];
    let mut successes = 0usize;
    let mut judged = 0usize;
    let train_steps = updates as usize * cfg.num_steps + 1;
    let mut step = 0usize;
    loop {
        let train = step < train_steps;
        if !train && judged >= eval_episodes {
            break;
        }
        let mut frames = [vec![0u8; copies * 3], vec![0u8; copies * 3]];
        for c in 0..copies {
            if phase == 0 {
                frames[0][c * 3 + bits[c] as usize] = 1;
            } else {
                frames[0][c * 3 + 2] = 1;
                frames[1][c * 3 + 2] = 1;
            }
        }
        for k in 0..2 {
            let other = 1 - k;
            match mode {
                CommMode::Cluster | CommMode::ClusterSpherical => discrete_input(
                    &mut msg[k],
                    &[Some(&last_idx[other])],
                    &dones,
                    copies,
                    cfg.k,
                    cfg.base.msg_indices,
                ),
                CommMode::Latent | CommMode::Centroid => latent_input(
                    &mut msg[k],
                    &[Some(Heard::Vectors(&last_vec[other]))],
                    &dones,
                    copies,
                    32,
                ),
                CommMode::None | CommMode::Random => {}
            }
        }
        let mut actions = [vec![], vec![]];
        let no_cut = vec![false; copies];
        for k in 0..2 {
            let o = Observed {
                frame: protocol::Frames::Cells(&frames[k]),
                rewards: &rewards,
                dones: &dones,
                truncated: &no_cut,
                final_obs: protocol::Frames::Cells(&[]),
                missed: false,
                cut: false,
            };
            agents[k].step(&o, &msg[k], &msg[k], train)?;
            actions[k] = agents[k].actions().to_vec();
        }
        for k in 0..2 {
            last_idx[k] = agents[k].indices().to_vec();
            last_vec[k] = agents[k].latent().to_vec();
        }
        if phase == 0 {
            rewards.iter_mut().for_each(|r| *r = 0.0);
            dones.iter_mut().for_each(|d| *d = false);
            phase = 1;
        } else {
            for c in 0..copies {
                let ok = actions[1][c] == bits[c];
                rewards[c] = ok as u8 as f32;
                if !train {
                    successes += ok as usize;
                    judged += 1;
                }
                bits[c] = rng.random_range(0..2);
            }
            dones.iter_mut().for_each(|d| *d = true);
            phase = 0;
        }
        step += 1;
    }
    Ok(successes as f64 / judged.max(1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cluster_solves_the_referential_game_and_none_cannot() {
        let cluster = referential_game(CommMode::Cluster, 1, 60, 16, 7, 400).unwrap();
        let none = referential_game(CommMode::None, 1, 60, 16, 7, 400).unwrap();
        assert!(cluster >= 0.95, "cluster success {cluster}");
        assert!((0.35..=0.65).contains(&none), "none success {none}");
    }

    #[test]
    fn latent_solves_the_referential_game() {
        let latent = referential_game(CommMode::Latent, 1, 60, 16, 3, 400).unwrap();
        assert!(latent >= 0.95, "latent success {latent}");
    }

    #[test]
    fn two_indices_per_message_solve_the_referential_game() {
        let pq = referential_game(CommMode::Cluster, 2, 60, 16, 7, 400).unwrap();
        assert!(pq >= 0.95, "cluster with --msg-indices 2: success {pq}");
    }
}

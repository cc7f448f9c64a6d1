//! `B` copies of one environment stepped together, with auto-reset.
//!
//! [`VecEnv`] owns the copies, one [`EnvRng`] per copy (derived from the seed and the
//! copy index, see [`copy_rng`]), and flat, copy-major buffers that the server sends
//! as they are: per agent `k`, [`VecEnv::obs`]`(k)` holds `B * obs_dim` bytes, copy `b`
//! at `b * obs_dim`; [`VecEnv::rewards`] holds `B * agents` rewards, copy `b`, agent `k`
//! at `b * agents + k`; [`VecEnv::dones`] one flag per copy. Stepping allocates nothing
//! once every buffer has grown to its size.

use rand::SeedableRng;

use crate::envs::{make, Env, EnvConfig, EnvRng, EnvSpec};
use crate::{Error, Result};

/// One finished episode of one copy.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeRecord {
    /// The copy it ran in.
    pub copy: usize,
    /// Each agent's undiscounted return.
    pub returns: Vec<f32>,
    /// Whether it ended in success.
    pub success: bool,
    /// Its length in steps.
    pub steps: u32,
}

/// The rng of copy `copy` for a run seeded with `seed`: distinct copies and seeds give
/// unrelated streams (both are mixed through SplitMix64 before seeding PCG).
pub fn copy_rng(seed: u64, copy: usize) -> EnvRng {
    fn splitmix64(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    EnvRng::seed_from_u64(splitmix64(splitmix64(seed) ^ copy as u64))
}

/// `B` copies of one environment; see the module documentation.
pub struct VecEnv {
    spec: EnvSpec,
    envs: Vec<Box<dyn Env>>,
    rngs: Vec<EnvRng>,
    /// Per agent: `B * obs_dim` observation bytes, copy-major.
    obs: Vec<Vec<u8>>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// Per copy: whether its episode was cut by the step limit at the last step.
    truncated: Vec<bool>,
    /// Per agent: the last observation of each episode truncated at the last step, before
    /// its reset, one frame per truncated copy in copy order.
    final_obs: Vec<Vec<u8>>,
    /// Running returns of the current episodes, `B * agents`.
    returns: Vec<f32>,
    /// Records of the last step's finished episodes, `finished[..n_finished]`; the
    /// vector keeps older records to reuse their allocations.
    finished: Vec<EpisodeRecord>,
    n_finished: usize,
    /// Padded actions when a step is given too few.
    scratch: Vec<u8>,
}

impl VecEnv {
    /// `copies` copies of the configured environment, seeded from `seed`, all reset and
    /// observed. Fails on an invalid config or `copies == 0`.
    pub fn new(cfg: &EnvConfig, copies: usize, seed: u64) -> Result<Self> {
        if copies == 0 {
            return Err(Error::InvalidConfig("copies must be at least 1".into()));
        }
        cfg.validate()?;
        let spec = cfg.spec();
        let envs = (0..copies).map(|_| make(cfg)).collect::<Result<Vec<_>>>()?;
        let rngs = (0..copies).map(|b| copy_rng(seed, b)).collect();
        let n = spec.agents;
        let mut v = VecEnv {
            obs: vec![vec![0u8; copies * spec.obs_dim]; n],
            rewards: vec![0.0; copies * n],
            dones: vec![false; copies],
            truncated: vec![false; copies],
            final_obs: vec![Vec::new(); n],
            returns: vec![0.0; copies * n],
            finished: Vec::new(),
            n_finished: 0,
            scratch: vec![spec.noop_action; copies * n],
            spec,
            envs,
            rngs,
        };
        v.reset_all();
        Ok(v)
    }

    /// The environment's sizes.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Number of copies `B`.
    pub fn copies(&self) -> usize {
        self.envs.len()
    }

    /// Starts a new episode in every copy (continuing each copy's rng), clears rewards,
    /// dones and running returns, and writes every observation.
    pub fn reset_all(&mut self) {
        let n = self.spec.agents;
        let d = self.spec.obs_dim;
        for (b, (env, rng)) in self.envs.iter_mut().zip(self.rngs.iter_mut()).enumerate() {
            env.reset(rng);
            for (k, obs) in self.obs.iter_mut().enumerate().take(n) {
                env.observe(k, &mut obs[b * d..(b + 1) * d]);
            }
        }
        self.rewards.fill(0.0);
        self.returns.fill(0.0);
        self.dones.fill(false);
        self.truncated.fill(false);
        self.final_obs.iter_mut().for_each(Vec::clear);
        self.n_finished = 0;
    }

    /// Steps every copy with `actions` (copy-major: `actions[b * agents + k]`; missing
    /// entries and values `>= actions` act as the no-op) and returns the episodes that
    /// ended in this step. A copy whose episode ended is reset at once: its observation
    /// is then the first one of its new episode, while its rewards and done flag are
    /// those of the step that ended the old one; where the step limit cut the episode,
    /// the observation it ended in is kept in [`VecEnv::final_obs`] first.
    pub fn step(&mut self, actions: &[u8]) -> &[EpisodeRecord] {
        let n = self.spec.agents;
        let d = self.spec.obs_dim;
        let need = self.envs.len() * n;
        let acts: &[u8] = if actions.len() >= need {
            actions
        } else {
            self.scratch.fill(self.spec.noop_action);
            self.scratch[..actions.len()].copy_from_slice(actions);
            &self.scratch
        };
        self.n_finished = 0;
        self.final_obs.iter_mut().for_each(Vec::clear);
        for (b, (env, rng)) in self.envs.iter_mut().zip(self.rngs.iter_mut()).enumerate() {
            let span = b * n..(b + 1) * n;
            let rewards = &mut self.rewards[span.clone()];
            let res = env.step(&acts[span.clone()], rng, rewards);
            let returns = &mut self.returns[span];
            for (ret, r) in returns.iter_mut().zip(rewards.iter()) {
                *ret += *r;
            }
            self.dones[b] = res.done;
            self.truncated[b] = res.truncated;
            if res.truncated {
                for (k, fin) in self.final_obs.iter_mut().enumerate().take(n) {
                    let at = fin.len();
                    fin.resize(at + d, 0);
                    env.observe(k, &mut fin[at..]);
                }
            }
            if res.done {
                let steps = env.steps();
                if let Some(rec) = self.finished.get_mut(self.n_finished) {
                    rec.copy = b;
                    rec.returns.clear();
                    rec.returns.extend_from_slice(returns);
                    rec.success = res.success;
                    rec.steps = steps;
                } else {
                    self.finished.push(EpisodeRecord {
                        copy: b,
                        returns: returns.to_vec(),
                        success: res.success,
                        steps,
                    });
                }
                self.n_finished += 1;
                returns.fill(0.0);
                env.reset(rng);
            }
            for (k, obs) in self.obs.iter_mut().enumerate().take(n) {
                env.observe(k, &mut obs[b * d..(b + 1) * d]);
            }
        }
        &self.finished[..self.n_finished]
    }

    /// Open teams: the agents that have a body in each copy from that copy's next episode
    /// start on ([`Env::set_members`]); the running episodes keep theirs.
    pub fn set_members(&mut self, members: &[bool]) {
        for env in &mut self.envs {
            env.set_members(members);
        }
    }

    /// Agent `agent`'s observations of every copy, `B * obs_dim` bytes, copy-major
    /// (empty for an agent that does not exist).
    pub fn obs(&self, agent: usize) -> &[u8] {
        self.obs.get(agent).map(|v| v.as_slice()).unwrap_or(&[])
    }

    /// Rewards of the last step, `B * agents`, copy-major (zeros after a reset).
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// Per copy: whether its episode ended at the last step.
    pub fn dones(&self) -> &[bool] {
        &self.dones
    }

    /// Per copy: whether its episode was cut by the step limit at the last step (a
    /// truncation; implies the done flag).
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Agent `agent`'s last observation of each episode truncated at the last step, one
    /// frame of `obs_dim` bytes per truncated copy, in copy order (empty for an agent that
    /// does not exist).
    pub fn final_obs(&self, agent: usize) -> &[u8] {
        self.final_obs
            .get(agent)
            .map(|v| v.as_slice())
            .unwrap_or(&[])
    }

    /// Running returns of the current episodes, `B * agents`, copy-major.
    pub fn running_returns(&self) -> &[f32] {
        &self.returns
    }

    /// Agent `agent`'s ground truth in copy `copy` ([`crate::envs::Env::truth`]; empty
    /// for a copy or agent that does not exist).
    pub fn truth(&self, copy: usize, agent: usize) -> Vec<(&'static str, i64)> {
        match self.envs.get(copy) {
            Some(e) if agent < self.spec.agents => e.truth(agent),
            _ => Vec::new(),
        }
    }

    /// The whole grid of copy `copy` as text (empty for a copy that does not exist).
    pub fn render(&self, copy: usize) -> String {
        self.envs.get(copy).map(|e| e.render()).unwrap_or_default()
    }

    /// Agent `agent`'s view in copy `copy` as text (empty for a copy or agent that does
    /// not exist).
    pub fn render_view(&self, copy: usize, agent: usize) -> String {
        match self.envs.get(copy) {
            Some(e) if agent < self.spec.agents => e.render_view(agent),
            _ => String::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::EnvName;
    use rand::Rng;

    fn cfg(name: EnvName) -> EnvConfig {
        EnvConfig::new(name, None).unwrap()
    }

    #[test]
    fn zero_copies_and_bad_configs_are_errors() {
        assert!(matches!(
            VecEnv::new(&cfg(EnvName::Lbf), 0, 0),
            Err(Error::InvalidConfig(_))
        ));
        let bad = EnvConfig {
            agents: 3,
            ..cfg(EnvName::ClosedRooms)
        };
        assert!(matches!(
            VecEnv::new(&bad, 2, 0),
            Err(Error::UnsupportedAgents { .. })
        ));
    }

    #[test]
    fn layout_is_copy_major_and_matches_single_envs() {
        for name in EnvName::ALL {
            let c = cfg(name);
            let b = 3;
            let mut v = VecEnv::new(&c, b, 42).unwrap();
            let n = c.agents;
            let d = v.spec().obs_dim;
            assert_eq!(v.copies(), b);
            assert_eq!(v.obs(0).len(), b * d);
            assert_eq!(v.rewards().len(), b * n);
            assert_eq!(v.dones().len(), b);
            assert!(v.obs(n).is_empty());
            // The same copies by hand.
            let mut envs: Vec<_> = (0..b).map(|_| make(&c).unwrap()).collect();
            let mut rngs: Vec<_> = (0..b).map(|i| copy_rng(42, i)).collect();
            for i in 0..b {
                envs[i].reset(&mut rngs[i]);
            }
            let mut arng = copy_rng(7, 0);
            let mut rew = vec![0.0f32; n];
            let mut o = vec![0u8; d];
            for _ in 0..40 {
                let acts: Vec<u8> = (0..b * n)
                    .map(|_| arng.random_range(0..c.spec().actions as u8))
                    .collect();
                v.step(&acts);
                let mut cut = 0;
                for i in 0..b {
                    let res = envs[i].step(&acts[i * n..(i + 1) * n], &mut rngs[i], &mut rew);
                    assert_eq!(&v.rewards()[i * n..(i + 1) * n], &rew[..]);
                    assert_eq!(v.dones()[i], res.done);
                    assert_eq!(v.truncated()[i], res.truncated);
                    if res.truncated {
                        for k in 0..n {
                            envs[i].observe(k, &mut o);
                            assert_eq!(&v.final_obs(k)[cut * d..(cut + 1) * d], &o[..]);
                        }
                        cut += 1;
                    }
                    if res.done {
                        envs[i].reset(&mut rngs[i]);
                    }
                    for k in 0..n {
                        envs[i].observe(k, &mut o);
                        assert_eq!(&v.obs(k)[i * d..(i + 1) * d], &o[..], "{name} copy {i}");
                    }
                    assert_eq!(v.render(i), envs[i].render());
                }
            }
        }
    }

    #[test]
    fn finished_copies_are_reset_and_reported() {
        // ClosedRooms with everyone staying: every copy times out after 3 steps.
        let c = EnvConfig {
            max_steps: Some(3),
            ..cfg(EnvName::ClosedRooms)
        };
        let mut v = VecEnv::new(&c, 4, 1).unwrap();
        let first: Vec<u8> = v.obs(1).to_vec();
        let acts = vec![0u8; 8];
        assert!(v.step(&acts).is_empty());
        assert!(v.step(&acts).is_empty());
        assert_eq!(v.dones(), &[false; 4]);
        let done = v.step(&acts).to_vec();
        assert_eq!(done.len(), 4);
        for (i, rec) in done.iter().enumerate() {
            assert_eq!(rec.copy, i);
            assert_eq!(rec.steps, 3);
            assert!(!rec.success);
            assert_eq!(rec.returns, vec![0.0, 0.0]);
        }
        assert_eq!(v.dones(), &[true; 4]);
        // The observation is the first of the new episode (the listener's start view).
        assert_eq!(v.obs(1), &first[..]);
        assert!(v.step(&acts).is_empty());
        assert_eq!(v.dones(), &[false; 4]);
    }

    #[test]
    fn the_step_limit_truncates_and_keeps_the_final_observation() {
        // Every environment, everyone doing nothing: nothing ends the task, so every copy
        // is cut by the limit, and the final frame is the view the episode ended in.
        for name in EnvName::ALL {
            let c = EnvConfig {
                max_steps: Some(4),
                ..cfg(name)
            };
            let n = c.agents;
            let noop = c.spec().noop_action;
            let mut v = VecEnv::new(&c, 3, 2).unwrap();
            let d = v.spec().obs_dim;
            let acts = vec![noop; 3 * n];
            let mut before = Vec::new();
            for t in 1..=4 {
                before = (0..n).map(|k| v.obs(k).to_vec()).collect::<Vec<_>>();
                v.step(&acts);
                assert_eq!(v.truncated(), &[t == 4; 3], "{name} step {t}");
                assert_eq!(v.dones(), v.truncated());
            }
            // Doing nothing changes no view, so the final frames are the last ones seen.
            for (k, seen) in before.iter().enumerate() {
                assert_eq!(v.final_obs(k).len(), 3 * d);
                assert_eq!(v.final_obs(k), &seen[..], "{name} agent {k}");
            }
            assert!(v.final_obs(n).is_empty());
            v.step(&acts);
            assert_eq!(v.truncated(), &[false; 3]);
            assert!(v.final_obs(0).is_empty());
        }
        // A success is a termination, not a truncation, even on the last step.
        let c = cfg(EnvName::Lbf);
        assert_eq!(
            crate::envs::StepResult::new(true, true, true),
            crate::envs::StepResult {
                done: true,
                success: true,
                truncated: false
            }
        );
        assert!(VecEnv::new(&c, 1, 0)
            .unwrap()
            .truncated()
            .iter()
            .all(|&t| !t));
    }

    #[test]
    fn episode_returns_sum_the_step_rewards() {
        let c = cfg(EnvName::Bottleneck);
        let mut v = VecEnv::new(&c, 2, 3).unwrap();
        let mut arng = copy_rng(3, 99);
        let mut sums = [0.0f32; 4];
        let mut checked = 0;
        for _ in 0..2000 {
            let acts: Vec<u8> = (0..4).map(|_| arng.random_range(0..5)).collect();
            let recs = v.step(&acts).to_vec();
            for (s, r) in sums.iter_mut().zip(v.rewards()) {
                *s += *r;
            }
            for rec in recs {
                let b = rec.copy;
                assert!((rec.returns[0] - sums[b * 2]).abs() < 1e-4);
                assert!((rec.returns[1] - sums[b * 2 + 1]).abs() < 1e-4);
                sums[b * 2] = 0.0;
                sums[b * 2 + 1] = 0.0;
                checked += 1;
            }
            assert_eq!(v.running_returns(), &sums[..]);
        }
        assert!(checked > 50);
    }

    #[test]
    fn same_seed_same_trajectory_other_seed_other() {
        for name in EnvName::ALL {
            // 3-agent Bottleneck: its starts are random (the 2-agent ones are fixed).
            let agents = if name == EnvName::Bottleneck { 3 } else { 2 };
            let c = EnvConfig::new(name, Some(agents)).unwrap();
            let run = |seed: u64| {
                let mut v = VecEnv::new(&c, 2, seed).unwrap();
                let mut arng = copy_rng(5, 0);
                let mut trace = Vec::new();
                for _ in 0..300 {
                    let acts: Vec<u8> = (0..2 * c.agents)
                        .map(|_| arng.random_range(0..c.spec().actions as u8))
                        .collect();
                    let n = v.step(&acts).len();
                    trace.push((v.obs(0).to_vec(), v.rewards().to_vec(), n));
                }
                trace
            };
            assert_eq!(run(11), run(11), "{name}");
            assert_ne!(run(11), run(12), "{name}");
        }
    }

    #[test]
    fn copies_get_different_streams() {
        let v = VecEnv::new(&cfg(EnvName::RedBlueDoors), 8, 0).unwrap();
        let renders: std::collections::HashSet<String> = (0..8).map(|b| v.render(b)).collect();
        assert!(renders.len() > 1);
    }

    #[test]
    fn short_and_invalid_actions_do_not_panic() {
        let mut v = VecEnv::new(&cfg(EnvName::Lbf), 3, 0).unwrap();
        v.step(&[]);
        v.step(&[255, 6, 7]);
        v.step(&[1; 100]);
        assert_eq!(v.render(3), "");
        assert_eq!(v.render_view(0, 2), "");
        assert_eq!(v.render_view(0, 1).lines().count(), 5);
    }

    #[test]
    fn reset_all_clears_the_step_buffers() {
        let c = EnvConfig {
            max_steps: Some(1),
            ..cfg(EnvName::Lbf)
        };
        let mut v = VecEnv::new(&c, 2, 0).unwrap();
        assert_eq!(v.step(&[0; 4]).len(), 2);
        v.reset_all();
        assert_eq!(v.dones(), &[false, false]);
        assert_eq!(v.rewards(), &[0.0; 4]);
    }
}

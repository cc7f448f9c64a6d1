//! What the launcher must know of the agents' settings before it starts them: the length
//! of one rollout (an agent updates its policy once per rollout, so a training budget
//! shorter than one learns nothing) and the codebook size K. The defaults come from
//! [`protocol::defaults`], where the agents take theirs from; `--num-steps` and `--k`
//! given to the agents (`--agent-arg`) override them, as in the agents.

use anyhow::{bail, Result};

/// An agent setting the launcher reads, with where its value came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Setting {
    /// The value.
    pub value: usize,
    /// Where it came from, for messages: `--agent-arg=--num-steps` or `the agents'
    /// default for closedrooms`.
    pub origin: String,
}

impl Setting {
    /// `flag` (e.g. `--k`) from the agents' extra arguments, or `default` for `env`.
    fn read(agent_args: &[String], flag: &str, env: &str, default: usize) -> Result<Self> {
        Ok(match agent_flag(agent_args, flag)? {
            Some(value) => Self {
                value,
                origin: format!("--agent-arg={flag}"),
            },
            None => Self {
                value: default,
                origin: format!("the agents' default for {env}"),
            },
        })
    }
}

/// The last value of the agent flag `flag` in `args` (`--flag=V`, or `--flag` then `V`),
/// as a number; `None` when absent.
pub fn agent_flag(args: &[String], flag: &str) -> Result<Option<usize>> {
    let mut found = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let value = if a == flag {
            match it.next() {
                Some(v) => v.as_str(),
                None => bail!("--agent-arg={flag} has no value: give --agent-arg={flag}=N"),
            }
        } else if let Some(v) = a.strip_prefix(flag).and_then(|r| r.strip_prefix('=')) {
            v
        } else {
            continue;
        };
        let n = value
            .parse::<usize>()
            .map_err(|_| anyhow::anyhow!("--agent-arg={flag}={value}: expected a whole number"))?;
        found = Some(n);
    }
    Ok(found)
}

/// One rollout of a run's agents: `num_steps` lock-steps × `copies` env steps.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rollout {
    /// Lock-steps per rollout (the agents' `--num-steps`).
    pub num_steps: Setting,
    /// Parallel env copies.
    pub copies: usize,
}

impl Rollout {
    /// The rollout of agents started with `agent_args` on `env` with `copies` copies.
    pub fn of(env: &str, agent_args: &[String], copies: usize) -> Result<Self> {
        let num_steps = Setting::read(
            agent_args,
            "--num-steps",
            env,
            protocol::defaults::rollout_steps(env),
        )?;
        if num_steps.value == 0 {
            bail!("--agent-arg=--num-steps must be at least 1");
        }
        Ok(Self { num_steps, copies })
    }

    /// Env steps of one rollout.
    pub fn env_steps(&self) -> u64 {
        self.num_steps.value as u64 * self.copies as u64
    }

    /// Refuses a training budget `steps` (the value of `flag`) that ends before the first
    /// PPO update; `consequence` says what that would mean for this command, `also` what
    /// else the user may do (empty: nothing).
    pub fn check(&self, flag: &str, steps: u64, consequence: &str, also: &str) -> Result<()> {
        let rollout = self.env_steps();
        if steps < rollout {
            bail!(
                "{flag} {steps} ends before the first PPO update: one rollout is {} \
                 lock-steps ({}) × {} copies = {rollout} env steps, so {consequence}. Give \
                 {flag} of at least {rollout}, better several rollouts{}{also}",
                self.num_steps.value,
                self.num_steps.origin,
                self.copies,
                if also.is_empty() { "" } else { "; " },
            );
        }
        Ok(())
    }
}

/// Refuses the training budget of a run that trains (`launcher up`, a cell of `launcher
/// experiment`) when it ends before the first PPO update: zero updates, then an untrained
/// policy evaluated as if trained. A budget of 0 (evaluate untrained agents on purpose)
/// and `--comm random` (which learns nothing) have no minimum.
pub fn check_training_budget(
    env: &str,
    comm: protocol::CommMode,
    steps: u64,
    copies: usize,
    agent_args: &[String],
) -> Result<()> {
    let rollout = Rollout::of(env, agent_args, copies)?;
    if steps == 0 || !comm.learns() {
        return Ok(());
    }
    rollout.check(
        "--steps",
        steps,
        "the agents would learn nothing and then be evaluated untrained",
        "or shorten the rollout (fewer --copies, a smaller --agent-arg=--num-steps); \
         --steps 0 evaluates untrained agents on purpose",
    )
}

/// The codebook size K of agents started with `agent_args` on `env`.
pub fn codebook_size(env: &str, agent_args: &[String]) -> Result<Setting> {
    let k = Setting::read(
        agent_args,
        "--k",
        env,
        protocol::defaults::codebook_size(env),
    )?;
    if !(2..=protocol::MAX_K).contains(&k.value) {
        bail!(
            "--agent-arg=--k must be between 2 and {}, got {}",
            protocol::MAX_K,
            k.value
        );
    }
    Ok(k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::CommMode;

    fn args(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn agent_flags_are_read_in_both_spellings() {
        let a = args(&["--learning-rate=1e-3", "--num-steps=16", "--k", "4"]);
        assert_eq!(agent_flag(&a, "--num-steps").unwrap(), Some(16));
        assert_eq!(agent_flag(&a, "--k").unwrap(), Some(4));
        // A flag that only starts like --k is another flag.
        assert_eq!(
            agent_flag(&args(&["--kmeans-batch=64"]), "--k").unwrap(),
            None
        );
        assert!(agent_flag(&args(&["--k"]), "--k").is_err());
        let err = agent_flag(&args(&["--num-steps=many"]), "--num-steps").unwrap_err();
        assert!(err.to_string().contains("many"), "{err}");
    }

    #[test]
    fn a_budget_below_one_rollout_is_refused_with_the_numbers() {
        // ClosedRooms: 32 lock-steps × 16 copies = 512 env steps.
        let err =
            check_training_budget("closedrooms", CommMode::Cluster, 500, 16, &[]).unwrap_err();
        let msg = err.to_string();
        for part in [
            "--steps 500",
            "32 lock-steps",
            "the agents' default for closedrooms",
            "16 copies",
            "512 env steps",
            "at least 512",
        ] {
            assert!(msg.contains(part), "{part:?} missing: {msg}");
        }
        assert!(check_training_budget("closedrooms", CommMode::Cluster, 512, 16, &[]).is_ok());
        // The agents' own --num-steps counts.
        let a = args(&["--num-steps=8"]);
        assert!(check_training_budget("closedrooms", CommMode::Cluster, 128, 16, &a).is_ok());
        let err = check_training_budget("closedrooms", CommMode::None, 127, 16, &a).unwrap_err();
        assert!(
            err.to_string()
                .contains("8 lock-steps (--agent-arg=--num-steps)"),
            "{err}"
        );
        // Bottleneck at 64 copies: 64 × 64.
        assert!(check_training_budget("bottleneck", CommMode::Latent, 4095, 64, &[]).is_err());
        assert!(check_training_budget("bottleneck", CommMode::Latent, 4096, 64, &[]).is_ok());
    }

    #[test]
    fn zero_steps_and_random_agents_have_no_minimum() {
        assert!(check_training_budget("closedrooms", CommMode::Cluster, 0, 16, &[]).is_ok());
        assert!(check_training_budget("lbf", CommMode::Random, 1, 64, &[]).is_ok());
        // A broken --num-steps is still refused.
        assert!(
            check_training_budget("lbf", CommMode::Random, 1, 64, &args(&["--num-steps=0"]))
                .is_err()
        );
    }

    #[test]
    fn the_codebook_size_is_the_agents_default_or_their_flag() {
        let k = codebook_size("closedrooms", &[]).unwrap();
        assert_eq!(k.value, 8);
        assert_eq!(k.origin, "the agents' default for closedrooms");
        assert_eq!(codebook_size("lbf", &[]).unwrap().value, 16);
        let k = codebook_size("lbf", &args(&["--k=4"])).unwrap();
        assert_eq!((k.value, k.origin.as_str()), (4, "--agent-arg=--k"));
        assert!(codebook_size("lbf", &args(&["--k=1"])).is_err());
        assert!(codebook_size("lbf", &args(&["--k=256"])).is_err());
    }
}

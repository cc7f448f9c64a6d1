//! Command-line flags shared by the env-server subcommands and passed on by the launcher.

use crate::envs::{EnvConfig, EnvName};
use crate::{Error, Result};

/// Which environment, and its options.
#[derive(clap::Args, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvArgs {
    /// Environment: bottleneck, closedrooms, redbluedoors or lbf; or, for the launcher,
    /// pettingzoo:MODULE:FACTORY (any PettingZoo ParallelEnv, served by the Python host).
    #[arg(long, value_name = "NAME")]
    pub env: String,
    /// Number of agents (bottleneck: 2, 3 or 4; lbf: 2 to 16; the others: 2) [default: 2].
    #[arg(long)]
    pub agents: Option<usize>,
    /// Side of the square view centred on each agent (odd).
    #[arg(long, default_value_t = 5)]
    pub view: usize,
    /// Let agents see through walls and closed doors (no line-of-sight occlusion).
    #[arg(long)]
    pub see_through_walls: bool,
    /// Episode length limit [default: the env's: 32/64 bottleneck, 16 closedrooms,
    /// 512 redbluedoors, 128 lbf].
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Level-based Foraging grid side [default: 8 for 2 players, round(8·√(N/2)) for N,
    /// the same number of cells per player: 11 for 4, 16 for 8, 23 for 16].
    #[arg(long)]
    pub lbf_size: Option<usize>,
    /// Level-based Foraging food items [default: one per player].
    #[arg(long)]
    pub lbf_food: Option<usize>,
    /// Bottleneck with 3 or 4 agents: random start corners each episode (default: agent k
    /// on corner k).
    #[arg(long)]
    #[serde(default)]
    pub random_starts: bool,
    /// pettingzoo: keyword arguments of the factory, a JSON object.
    #[arg(long, value_name = "JSON")]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env_kwargs: Option<String>,
    /// pettingzoo: an episode is a success when an agent's final info[KEY] is true.
    #[arg(long, value_name = "KEY")]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_key: Option<String>,
    /// pettingzoo: an episode is a success when the team's mean return reaches X.
    #[arg(long, value_name = "X", allow_negative_numbers = true)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_return: Option<f64>,
}

/// The prefix of an environment served by the PettingZoo host.
pub const PETTINGZOO: &str = "pettingzoo:";

impl EnvArgs {
    /// Flags for `env` with every option at its default.
    pub fn named(env: &str, agents: Option<usize>) -> Self {
        Self {
            env: env.to_owned(),
            agents,
            view: 5,
            see_through_walls: false,
            max_steps: None,
            lbf_size: None,
            lbf_food: None,
            random_starts: false,
            env_kwargs: None,
            success_key: None,
            success_return: None,
        }
    }

    /// `MODULE:FACTORY` of a `pettingzoo:MODULE:FACTORY` environment; `None` for a
    /// gridworld.
    pub fn pettingzoo(&self) -> Option<&str> {
        self.env.strip_prefix(PETTINGZOO)
    }

    /// The validated environment configuration.
    pub fn to_config(&self) -> Result<EnvConfig> {
        if self.pettingzoo().is_some() {
            return Err(Error::InvalidConfig(format!(
                "--env {}: a PettingZoo environment is served by the Python host (`launcher up \
                 --env {}` starts it), not by env-server",
                self.env, self.env
            )));
        }
        if self.env_kwargs.is_some() || self.success_key.is_some() || self.success_return.is_some()
        {
            return Err(Error::InvalidConfig(format!(
                "--env-kwargs, --success-key and --success-return are for pettingzoo:MODULE:FACTORY \
                 environments; {} takes none",
                self.env
            )));
        }
        let name = EnvName::parse(&self.env)?;
        let mut cfg = EnvConfig::new(name, self.agents)?;
        cfg.view = self.view;
        cfg.see_through_walls = self.see_through_walls;
        cfg.max_steps = self.max_steps;
        cfg.lbf_size = self.lbf_size.unwrap_or(cfg.lbf_size);
        cfg.lbf_food = self.lbf_food.unwrap_or(cfg.lbf_food);
        cfg.random_starts = self.random_starts;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The world of a team that starts with `--agents` and, given `max_agents` (an open
    /// team, `--max-agents`), has room for that many (grid and food sized for them):
    /// the validated configuration and the size of the starting team. Refuses an
    /// environment that cannot take an open team, and a capacity below the start.
    pub fn team(&self, max_agents: Option<usize>) -> Result<(EnvConfig, usize)> {
        let start = self.to_config()?;
        let n = start.agents;
        let Some(max) = max_agents else {
            return Ok((start, n));
        };
        start.name.open_team()?;
        if max < n {
            return Err(Error::InvalidConfig(format!(
                "--max-agents {max} is below --agents {n}: the capacity must hold the team it \
                 starts with"
            )));
        }
        let mut world = self.clone();
        world.agents = Some(max);
        Ok((world.to_config()?, n))
    }

    /// These flags as arguments for a child process.
    pub fn to_args(&self) -> Vec<String> {
        let mut v = vec!["--env".to_owned(), self.env.clone()];
        if let Some(n) = self.agents {
            v.extend(["--agents".to_owned(), n.to_string()]);
        }
        v.extend(["--view".to_owned(), self.view.to_string()]);
        if self.see_through_walls {
            v.push("--see-through-walls".to_owned());
        }
        if let Some(m) = self.max_steps {
            v.extend(["--max-steps".to_owned(), m.to_string()]);
        }
        if let Some(s) = self.lbf_size {
            v.extend(["--lbf-size".to_owned(), s.to_string()]);
        }
        if let Some(f) = self.lbf_food {
            v.extend(["--lbf-food".to_owned(), f.to_string()]);
        }
        if self.random_starts {
            v.push("--random-starts".to_owned());
        }
        v
    }
}

//! The four environments of the paper on one small gridworld engine ([`grid`]).
//!
//! * [`EnvName`] names an environment, [`EnvConfig`] configures one (agent count, view,
//!   line of sight, episode length, foraging size), and [`EnvConfig::spec`] gives the
//!   sizes every other process needs ([`EnvSpec`]: actions, observation length, ...).
//! * [`make`] builds one copy as a `Box<dyn Env>`; [`crate::vec_env::VecEnv`] steps `B`
//!   copies together.
//! * Every environment draws all its randomness from the [`EnvRng`] it is handed, so the
//!   same seed gives the same trajectory.
//!
//! The observation of every environment is the same kind of vector: a `view` × `view`
//! square centred on the agent (never rotated), each cell one-hot encoded in the
//! [`grid::CHANNELS`] channels listed in [`grid::ch`]; cells hidden by walls or closed
//! doors are all zeros. See `docs/ENVIRONMENTS.md` for the layouts and rules.

pub mod bottleneck;
pub mod closedrooms;
pub mod grid;
pub mod lbf;
pub mod redbluedoors;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The random number generator every environment draws from (one per env copy).
pub type EnvRng = rand_pcg::Pcg64Mcg;

/// Action names shared by the four-move environments (Bottleneck, ClosedRooms).
pub const MOVE_ACTIONS: [&str; 5] = ["stay", "right", "down", "left", "up"];
/// Action names of RedBlueDoors: the five moves plus toggle.
pub const DOOR_ACTIONS: [&str; 6] = ["stay", "right", "down", "left", "up", "toggle"];
/// Action names of Level-based Foraging, in lbforaging's order.
pub const LBF_ACTIONS: [&str; 6] = ["none", "north", "south", "west", "east", "load"];

/// The largest supported view side (odd); larger views would only see walls.
pub const MAX_VIEW: usize = 15;
/// The largest supported Level-based Foraging grid side.
pub const MAX_LBF_SIZE: usize = 64;

/// One of the four environments of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvName {
    /// Two one-row rooms joined by a single cell; 2, 3 or 4 agents must swap rooms.
    Bottleneck,
    /// Speaker and listener in two closed rooms; the listener must learn the goal side.
    ClosedRooms,
    /// Open the red door, then the blue one.
    RedBlueDoors,
    /// Cooperative Level-based Foraging: both agents load every food together.
    Lbf,
}

impl EnvName {
    /// Every environment, in the order of the paper's tables.
    pub const ALL: [EnvName; 4] = [
        EnvName::Bottleneck,
        EnvName::ClosedRooms,
        EnvName::RedBlueDoors,
        EnvName::Lbf,
    ];

    /// Parses a CLI name (`bottleneck`, `closedrooms`, `redbluedoors`, `lbf`); case,
    /// `-` and `_` are ignored, and `foraging` is accepted for `lbf`.
    pub fn parse(s: &str) -> Result<Self> {
        let norm: String = s
            .chars()
            .filter(|c| *c != '-' && *c != '_')
            .map(|c| c.to_ascii_lowercase())
            .collect();
        match norm.as_str() {
            "bottleneck" => Ok(EnvName::Bottleneck),
            "closedrooms" => Ok(EnvName::ClosedRooms),
            "redbluedoors" => Ok(EnvName::RedBlueDoors),
            "lbf" | "foraging" | "levelbasedforaging" => Ok(EnvName::Lbf),
            _ => Err(Error::UnknownEnv(s.to_string())),
        }
    }

    /// The CLI name, the inverse of [`EnvName::parse`].
    pub fn as_str(&self) -> &'static str {
        match self {
            EnvName::Bottleneck => "bottleneck",
            EnvName::ClosedRooms => "closedrooms",
            EnvName::RedBlueDoors => "redbluedoors",
            EnvName::Lbf => "lbf",
        }
    }

    /// The agent count used when none is given (2 for every environment).
    pub fn default_agents(&self) -> usize {
        2
    }

    /// The agent counts this environment supports.
    pub fn supported_agents(&self) -> &'static [usize] {
        match self {
            EnvName::Bottleneck => &[2, 3, 4],
            EnvName::Lbf => &[2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16],
            _ => &[2],
        }
    }

    /// Whether agents may join and leave a running team: an agent's body enters and leaves
    /// a copy only at that copy's episode start ([`Env::set_members`]). Only Level-based
    /// Foraging can: its players are interchangeable and any two of them can load a food.
    /// The other three give each agent id a fixed role or start cell, and their success
    /// needs every one of them (Bottleneck: every agent in the other room; ClosedRooms: the
    /// speaker and the listener; RedBlueDoors: both doors, one agent each in the paper's
    /// setting), so a missing body makes an episode unwinnable.
    pub fn open_team(&self) -> Result<()> {
        debug_assert_eq!(
            matches!(self, EnvName::Lbf),
            protocol::defaults::takes_open_teams(self.as_str()),
            "the agents' rule for bodiless frames follows this one"
        );
        match self {
            EnvName::Lbf => Ok(()),
            EnvName::Bottleneck => Err(Error::InvalidConfig(
                "bottleneck cannot take agents joining or leaving (--max-agents): each agent \
                 id has its own start corner and the episode is won only when every agent has \
                 crossed; use lbf"
                    .into(),
            )),
            EnvName::ClosedRooms => Err(Error::InvalidConfig(
                "closedrooms cannot take agents joining or leaving (--max-agents): agent 0 is \
                 the speaker and agent 1 the listener, and neither can win alone; use lbf"
                    .into(),
            )),
            EnvName::RedBlueDoors => Err(Error::InvalidConfig(
                "redbluedoors cannot take agents joining or leaving (--max-agents): it has \
                 exactly two agents, one per door; use lbf"
                    .into(),
            )),
        }
    }

    /// [`EnvName::supported_agents`] as text, for error messages.
    fn supported_text(&self) -> &'static str {
        match self {
            EnvName::Bottleneck => "2, 3, 4",
            EnvName::Lbf => "2 to 16",
            _ => "2",
        }
    }

    /// The number of actions of this environment.
    pub fn actions(&self) -> usize {
        self.action_names().len()
    }

    /// The action names, indexed by action value.
    pub fn action_names(&self) -> &'static [&'static str] {
        match self {
            EnvName::Bottleneck | EnvName::ClosedRooms => &MOVE_ACTIONS,
            EnvName::RedBlueDoors => &DOOR_ACTIONS,
            EnvName::Lbf => &LBF_ACTIONS,
        }
    }

    /// The episode length limit when [`EnvConfig::max_steps`] is `None`.
    pub fn default_max_steps(&self, agents: usize) -> u32 {
        match self {
            EnvName::Bottleneck if agents >= 4 => 64,
            EnvName::Bottleneck => 32,
            EnvName::ClosedRooms => 16,
            EnvName::RedBlueDoors => 512,
            EnvName::Lbf => 128,
        }
    }
}

impl std::fmt::Display for EnvName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for EnvName {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        EnvName::parse(s)
    }
}

/// Everything that selects and shapes one environment; the same for every copy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    /// Which environment.
    pub name: EnvName,
    /// Number of agents (Bottleneck: 2, 3 or 4; the others: 2).
    pub agents: usize,
    /// Side of the square view centred on each agent, odd, 3 to [`MAX_VIEW`] (default 5,
    /// as in the paper).
    pub view: usize,
    /// When true, walls and closed doors hide nothing (default false: line of sight).
    pub see_through_walls: bool,
    /// Episode length limit; `None` takes [`EnvName::default_max_steps`].
    pub max_steps: Option<u32>,
    /// Level-based Foraging grid side (default 8).
    pub lbf_size: usize,
    /// Level-based Foraging food count (default 2).
    pub lbf_food: usize,
    /// Bottleneck with 3 or 4 agents: draw the start corners at random each episode
    /// (default false: agent k always starts on corner k, as gym-multigrid's
    /// `fixed_pos=True`).
    #[serde(default)]
    pub random_starts: bool,
}

/// The default Level-based Foraging grid side for `players`: 8 for 2 (lbforaging's
/// `Foraging-8x8-2p-2f`), then the same number of cells per player, round(8·√(N/2)).
pub fn lbf_default_size(players: usize) -> usize {
    (8.0 * (players as f64 / 2.0).sqrt()).round() as usize
}

impl EnvConfig {
    /// The default configuration of `name` with `agents` agents (`None`: the default
    /// count); fails with [`Error::UnsupportedAgents`] for a count the env cannot take.
    pub fn new(name: EnvName, agents: Option<usize>) -> Result<Self> {
        let agents = agents.unwrap_or_else(|| name.default_agents());
        let cfg = EnvConfig {
            name,
            agents,
            view: 5,
            see_through_walls: false,
            max_steps: None,
            lbf_size: lbf_default_size(agents),
            lbf_food: agents,
            random_starts: false,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every field: agent count, view side, episode length and (for
    /// Level-based Foraging) grid size and food count.
    pub fn validate(&self) -> Result<()> {
        if !self.name.supported_agents().contains(&self.agents) {
            return Err(Error::UnsupportedAgents {
                env: self.name.as_str(),
                agents: self.agents,
                supported: self.name.supported_text(),
            });
        }
        if self.view < 3 || self.view > MAX_VIEW || self.view % 2 != 1 {
            return Err(Error::InvalidConfig(format!(
                "view must be odd and between 3 and {MAX_VIEW}, got {}",
                self.view
            )));
        }
        if self.max_steps == Some(0) {
            return Err(Error::InvalidConfig("max_steps must be at least 1".into()));
        }
        if self.name == EnvName::Lbf {
            if self.lbf_size < 3 || self.lbf_size > MAX_LBF_SIZE {
                return Err(Error::InvalidConfig(format!(
                    "lbf_size must be between 3 and {MAX_LBF_SIZE}, got {}",
                    self.lbf_size
                )));
            }
            let inner = (self.lbf_size - 2) * (self.lbf_size - 2);
            if self.lbf_food == 0 || self.lbf_food > inner.min(255) {
                return Err(Error::InvalidConfig(format!(
                    "lbf_food must be between 1 and {} for lbf_size {}, got {}",
                    inner.min(255),
                    self.lbf_size,
                    self.lbf_food
                )));
            }
            if self.lbf_food + self.agents > self.lbf_size * self.lbf_size {
                return Err(Error::InvalidConfig(format!(
                    "{} food and {} agents do not fit on a {}x{} grid",
                    self.lbf_food, self.agents, self.lbf_size, self.lbf_size
                )));
            }
        }
        Ok(())
    }

    /// The episode length limit in effect.
    pub fn effective_max_steps(&self) -> u32 {
        self.max_steps
            .unwrap_or_else(|| self.name.default_max_steps(self.agents))
    }

    /// The sizes other processes need: actions, observation length, episode length.
    pub fn spec(&self) -> EnvSpec {
        EnvSpec {
            name: self.name,
            agents: self.agents,
            actions: self.name.actions(),
            obs_dim: self.view * self.view * grid::CHANNELS,
            max_steps: self.effective_max_steps(),
            noop_action: 0,
            action_names: self
                .name
                .action_names()
                .iter()
                .map(|s| s.to_string())
                .collect(),
        }
    }
}

/// The fixed sizes of one configured environment, shared with the agents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Which environment.
    pub name: EnvName,
    /// Number of agents.
    pub agents: usize,
    /// Number of discrete actions; action values are `0..actions`.
    pub actions: usize,
    /// Length of one agent's observation: `view * view * CHANNELS`, values 0 or 1.
    pub obs_dim: usize,
    /// Episode length limit.
    pub max_steps: u32,
    /// The action that does nothing, substituted for missing and invalid actions.
    pub noop_action: u8,
    /// Action names, indexed by action value.
    pub action_names: Vec<String>,
}

/// What one step of one copy ended in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StepResult {
    /// The episode ended at this step (success, failure or the step limit).
    pub done: bool,
    /// The episode ended in success at this step.
    pub success: bool,
    /// The episode was cut by the step limit alone: the task had not ended it (no success,
    /// no failure), so its last state still has a future a learner should bootstrap.
    pub truncated: bool,
}

impl StepResult {
    /// The outcome of a step: `terminated` when the task ended the episode (in success when
    /// `success`), `at_limit` when the episode reached its step limit. A step that does
    /// both is a termination.
    pub fn new(terminated: bool, success: bool, at_limit: bool) -> Self {
        StepResult {
            done: terminated || at_limit,
            success: terminated && success,
            truncated: at_limit && !terminated,
        }
    }

    /// The task ended the episode (in success or not).
    pub fn terminated(success: bool) -> Self {
        Self::new(true, success, false)
    }
}

/// One copy of an environment.
///
/// All randomness comes from the `rng` handed to [`Env::reset`] and [`Env::step`].
/// Action values `>= spec().actions`, and actions missing from a short slice, act as
/// the no-op.
pub trait Env: Send {
    /// The sizes of this environment.
    fn spec(&self) -> &EnvSpec;
    /// Starts a new episode.
    fn reset(&mut self, rng: &mut EnvRng);
    /// Applies one action per agent (`actions.len() == agents`) and writes each agent's
    /// reward of this step into `rewards` (length `agents`; panics if shorter). Stepping
    /// after `done` is allowed but meaningless: call [`Env::reset`].
    fn step(&mut self, actions: &[u8], rng: &mut EnvRng, rewards: &mut [f32]) -> StepResult;
    /// Writes `agent`'s observation (length `obs_dim`, values 0/1) into `out`; panics if
    /// `agent >= agents` or `out` is shorter than `obs_dim`.
    fn observe(&self, agent: usize, out: &mut [u8]);
    /// Steps taken in this episode.
    fn steps(&self) -> u32;
    /// The whole grid as text, one character per cell, agents as digits (see
    /// [`grid::Tile::glyph`]).
    fn render(&self) -> String;
    /// `agent`'s view as text, hidden cells as `?`.
    fn render_view(&self, agent: usize) -> String;
    /// The ground-truth variables a message of `agent` may be about, at this state:
    /// `(name, value)` in a fixed order (what `launcher analyze` measures the mutual
    /// information against; see each environment's list in docs/ENVIRONMENTS.md).
    fn truth(&self, agent: usize) -> Vec<(&'static str, i64)>;
    /// Open teams ([`EnvName::open_team`]): the agents that have a body from the next
    /// [`Env::reset`] on (`members[k]`, one per agent; the current episode is unchanged).
    /// An agent without a body is not on the map, its actions do nothing, its rewards are
    /// 0 and its observation is all zeros (which no agent with a body ever gets: its own
    /// cell always carries its `SELF` bit). Environments that cannot take it ignore it (the
    /// env server refuses `--max-agents` for them first).
    fn set_members(&mut self, _members: &[bool]) {}
}

/// Builds one copy of the configured environment, ready to step (it is reset with a
/// fixed seed; call [`Env::reset`] with your own rng to start a seeded episode).
pub fn make(cfg: &EnvConfig) -> Result<Box<dyn Env>> {
    cfg.validate()?;
    Ok(match cfg.name {
        EnvName::Bottleneck => Box::new(bottleneck::Bottleneck::new(cfg)),
        EnvName::ClosedRooms => Box::new(closedrooms::ClosedRooms::new(cfg)),
        EnvName::RedBlueDoors => Box::new(redbluedoors::RedBlueDoors::new(cfg)),
        EnvName::Lbf => Box::new(lbf::Lbf::new(cfg)),
    })
}

/// The action of agent `k`: missing or out-of-range values become the no-op (0).
#[inline]
pub(crate) fn action_of(actions: &[u8], k: usize, n_actions: usize) -> u8 {
    match actions.get(k) {
        Some(&a) if (a as usize) < n_actions => a,
        _ => 0,
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    //! Helpers shared by the environment tests.
    use super::*;
    use rand::SeedableRng;

    /// A seeded rng.
    pub fn rng(seed: u64) -> EnvRng {
        EnvRng::seed_from_u64(seed)
    }

    /// Observation of `agent` as a vector.
    pub fn obs(env: &dyn Env, agent: usize) -> Vec<u8> {
        let mut out = vec![0u8; env.spec().obs_dim];
        env.observe(agent, &mut out);
        out
    }

    /// Channel `ch` of the view cell at offset (dx, dy) from the agent.
    pub fn cell(obs: &[u8], view: usize, dx: i32, dy: i32, ch: usize) -> u8 {
        let r = (view / 2) as i32;
        let o = ((dy + r) as usize) * view + (dx + r) as usize;
        obs[o * grid::CHANNELS + ch]
    }

    /// Whether the view cell at (dx, dy) is hidden (all channels zero).
    pub fn hidden(obs: &[u8], view: usize, dx: i32, dy: i32) -> bool {
        (0..grid::CHANNELS).all(|c| cell(obs, view, dx, dy, c) == 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_reject_unknown() {
        for n in EnvName::ALL {
            assert_eq!(EnvName::parse(n.as_str()).unwrap(), n);
            let json = serde_json::to_string(&n).unwrap();
            assert_eq!(json, format!("\"{}\"", n.as_str()));
        }
        assert_eq!(
            EnvName::parse("Closed-Rooms").unwrap(),
            EnvName::ClosedRooms
        );
        assert!(matches!(EnvName::parse("maze"), Err(Error::UnknownEnv(_))));
    }

    #[test]
    fn agent_counts_are_validated() {
        for a in [2, 3, 4] {
            assert!(EnvConfig::new(EnvName::Bottleneck, Some(a)).is_ok());
        }
        for a in [0, 1, 5] {
            assert!(matches!(
                EnvConfig::new(EnvName::Bottleneck, Some(a)),
                Err(Error::UnsupportedAgents { .. })
            ));
        }
        for n in [EnvName::ClosedRooms, EnvName::RedBlueDoors] {
            assert!(EnvConfig::new(n, None).is_ok());
            assert!(matches!(
                EnvConfig::new(n, Some(3)),
                Err(Error::UnsupportedAgents { .. })
            ));
        }
        // LBF takes 2 to 16 players, its field and food scaled with the team.
        for (players, side) in [(2, 8), (4, 11), (8, 16), (16, 23)] {
            let c = EnvConfig::new(EnvName::Lbf, Some(players)).unwrap();
            assert_eq!((c.lbf_size, c.lbf_food), (side, players));
        }
        for a in [0, 1, 17] {
            assert!(matches!(
                EnvConfig::new(EnvName::Lbf, Some(a)),
                Err(Error::UnsupportedAgents { .. })
            ));
        }
    }

    #[test]
    fn bad_fields_are_rejected() {
        let base = EnvConfig::new(EnvName::Lbf, None).unwrap();
        for view in [0, 1, 2, 4, MAX_VIEW + 2] {
            let cfg = EnvConfig {
                view,
                ..base.clone()
            };
            assert!(
                matches!(cfg.validate(), Err(Error::InvalidConfig(_))),
                "{view}"
            );
            assert!(make(&cfg).is_err());
        }
        let cfg = EnvConfig {
            max_steps: Some(0),
            ..base.clone()
        };
        assert!(cfg.validate().is_err());
        let cfg = EnvConfig {
            lbf_size: 2,
            ..base.clone()
        };
        assert!(cfg.validate().is_err());
        let cfg = EnvConfig {
            lbf_food: 0,
            ..base.clone()
        };
        assert!(cfg.validate().is_err());
        let cfg = EnvConfig {
            lbf_size: 3,
            lbf_food: 2,
            ..base.clone()
        };
        assert!(cfg.validate().is_err());
        let cfg = EnvConfig {
            lbf_size: 3,
            lbf_food: 1,
            ..base
        };
        assert!(cfg.validate().is_ok());
    }

    /// Each environment names its ground truth and its values follow the state: the
    /// goal corner takes both values over resets, the Bottleneck agent starts 3 steps
    /// from the gap, the LBF food is within the field.
    #[test]
    fn ground_truth_follows_the_state() {
        let mut rng = test_util::rng(5);
        let mut names = |name, agents| {
            let mut env = make(&EnvConfig::new(name, Some(agents)).unwrap()).unwrap();
            env.reset(&mut rng);
            (0..agents)
                .map(|k| env.truth(k).iter().map(|v| v.0).collect::<Vec<_>>())
                .collect::<Vec<_>>()
        };
        assert_eq!(names(EnvName::ClosedRooms, 2)[0], ["goal_corner"]);
        assert_eq!(names(EnvName::RedBlueDoors, 2)[1], ["red_open"]);
        assert_eq!(
            names(EnvName::Bottleneck, 4)[3],
            ["cell", "gap_distance", "row"]
        );
        assert_eq!(
            names(EnvName::Lbf, 2)[0],
            ["food_direction", "food_distance"]
        );
        let cfg = EnvConfig::new(EnvName::ClosedRooms, None).unwrap();
        let mut env = make(&cfg).unwrap();
        let mut seen = [false; 2];
        for _ in 0..40 {
            env.reset(&mut rng);
            let t = env.truth(0);
            assert_eq!(t, env.truth(1), "one goal for both agents");
            seen[t[0].1 as usize] = true;
        }
        assert_eq!(seen, [true, true]);
        let mut env = make(&EnvConfig::new(EnvName::Bottleneck, Some(2)).unwrap()).unwrap();
        env.reset(&mut rng);
        // Agent 0 starts at (1, 1): cell 8, |1 − 3| + |1 − 2| = 3 from the gap, row 1.
        assert_eq!(
            env.truth(0),
            vec![("cell", 8), ("gap_distance", 3), ("row", 1)]
        );
        let mut env = make(&EnvConfig::new(EnvName::Lbf, None).unwrap()).unwrap();
        for _ in 0..20 {
            env.reset(&mut rng);
            let t = env.truth(1);
            assert!((0..9).contains(&t[0].1) && t[0].1 != 4, "{t:?}");
            assert!((1..=14).contains(&t[1].1), "{t:?}");
        }
    }

    #[test]
    fn specs_have_the_documented_sizes() {
        let cases = [
            (EnvName::Bottleneck, 2, 5, 32),
            (EnvName::Bottleneck, 3, 5, 32),
            (EnvName::Bottleneck, 4, 5, 64),
            (EnvName::ClosedRooms, 2, 5, 16),
            (EnvName::RedBlueDoors, 2, 6, 512),
            (EnvName::Lbf, 2, 6, 128),
        ];
        for (name, agents, actions, max_steps) in cases {
            let cfg = EnvConfig::new(name, Some(agents)).unwrap();
            let spec = cfg.spec();
            assert_eq!(spec.actions, actions);
            assert_eq!(spec.action_names.len(), actions);
            assert_eq!(spec.max_steps, max_steps);
            assert_eq!(spec.obs_dim, 5 * 5 * grid::CHANNELS);
            assert_eq!(spec.noop_action, 0);
            let env = make(&cfg).unwrap();
            assert_eq!(env.spec(), &spec);
        }
        let cfg = EnvConfig {
            view: 7,
            max_steps: Some(10),
            ..EnvConfig::new(EnvName::ClosedRooms, None).unwrap()
        };
        assert_eq!(cfg.spec().obs_dim, 49 * grid::CHANNELS);
        assert_eq!(cfg.spec().max_steps, 10);
    }

    #[test]
    fn config_round_trips_through_json() {
        let cfg = EnvConfig::new(EnvName::Bottleneck, Some(3)).unwrap();
        let back: EnvConfig = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let spec = cfg.spec();
        let back: EnvSpec = serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
        assert_eq!(back, spec);
    }

    #[test]
    fn action_of_maps_invalid_and_missing_to_noop() {
        assert_eq!(action_of(&[3, 9], 0, 5), 3);
        assert_eq!(action_of(&[3, 9], 1, 5), 0);
        assert_eq!(action_of(&[3], 1, 5), 0);
        assert_eq!(action_of(&[255], 0, 6), 0);
    }
}

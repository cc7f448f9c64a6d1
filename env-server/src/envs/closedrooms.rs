//! ClosedRooms: a speaker and a listener in two closed rooms; only the speaker sees
//! which side is right.
//!
//! ```text
//! #######      x = 0..6, y = 0..4
//! #G.0..#      the speaker's room (y = 1); its goal: a random top corner
//! #######      a solid wall on row 2
//! #G.1.G#      the listener's room (y = 3); goal tiles in both bottom corners
//! #######
//! ```
//!
//! The speaker (agent 0) starts at (3, 1), the listener (agent 1) at (3, 3). The
//! speaker's goal is (1, 1) or (5, 1), drawn at reset; it sees it as its own goal. The
//! listener sees both bottom corners as its own goal tiles, identical; the right one is
//! the one in the speaker's goal's column. Nothing of the speaker's room is ever visible
//! from the listener's (every segment between the rooms crosses the wall row).
//!
//! Actions: stay, right, down, left, up. The episode ends
//! * in success when the speaker is on its goal and the listener on the right corner at
//!   the same time: both get `1 − 0.9·t/max_steps` (t = steps taken, this one included);
//! * in failure, reward 0, as soon as the listener stands on the wrong corner;
//! * at `max_steps` (16), reward 0.
//!
//! Either agent on its right corner alone ends nothing: the speaker may arrive early and
//! wait, or leave again. There is no per-step penalty: the success reward already
//! shrinks with time.

use super::grid::{shuffle, Grid, Move, Tile};
use super::{action_of, Env, EnvConfig, EnvRng, EnvSpec, StepResult};
use rand::Rng;

/// Map width.
pub const WIDTH: usize = 7;
/// Map height.
pub const HEIGHT: usize = 5;
/// The speaker's start.
pub const SPEAKER_START: (i32, i32) = (3, 1);
/// The listener's start.
pub const LISTENER_START: (i32, i32) = (3, 3);

/// The ClosedRooms environment; see the module documentation.
pub struct ClosedRooms {
    spec: EnvSpec,
    grid: Grid,
    steps: u32,
    /// Column of the speaker's goal (1 or 5); the listener's right corner is below it.
    goal_x: i32,
    order: Vec<usize>,
}

impl ClosedRooms {
    /// A ClosedRooms for a validated config.
    pub fn new(cfg: &EnvConfig) -> ClosedRooms {
        let spec = cfg.spec();
        let mut env = ClosedRooms {
            grid: Grid::new(WIDTH, HEIGHT, spec.agents, cfg.view, cfg.see_through_walls),
            spec,
            steps: 0,
            goal_x: 1,
            order: vec![0, 1],
        };
        env.reset(&mut EnvRng::new(0));
        env
    }

    /// Column of the speaker's goal, 1 (left) or 5 (right).
    pub fn goal_column(&self) -> i32 {
        self.goal_x
    }

    /// The underlying grid (for tests and tools).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }
}

impl Env for ClosedRooms {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut EnvRng) {
        let g = &mut self.grid;
        g.fill(Tile::Floor);
        g.wall_border();
        for x in 0..WIDTH as i32 {
            g.set_tile(x, 2, Tile::Wall);
        }
        self.goal_x = if rng.random::<bool>() { 5 } else { 1 };
        g.set_tile(self.goal_x, 1, Tile::Goal(0b01));
        g.set_tile(1, 3, Tile::Goal(0b10));
        g.set_tile(5, 3, Tile::Goal(0b10));
        g.place_agent(0, SPEAKER_START.0, SPEAKER_START.1);
        g.place_agent(1, LISTENER_START.0, LISTENER_START.1);
        self.steps = 0;
    }

    fn step(&mut self, actions: &[u8], rng: &mut EnvRng, rewards: &mut [f32]) -> StepResult {
        self.steps += 1;
        shuffle(&mut self.order, rng);
        for i in 0..2 {
            let k = self.order[i];
            let a = action_of(actions, k, self.spec.actions);
            self.grid.try_move(k, Move::from_action(a));
        }
        rewards[0] = 0.0;
        rewards[1] = 0.0;
        let (sx, sy) = self.grid.agent_pos(0);
        let (lx, ly) = self.grid.agent_pos(1);
        let listener_on_corner = ly == 3 && (lx == 1 || lx == 5);
        let speaker_on_goal = (sx, sy) == (self.goal_x, 1);
        let timeout = self.steps >= self.spec.max_steps;
        if listener_on_corner && lx != self.goal_x {
            return StepResult::terminated(false);
        }
        if listener_on_corner && speaker_on_goal {
            let r = 1.0 - 0.9 * self.steps as f32 / self.spec.max_steps as f32;
            rewards[0] = r;
            rewards[1] = r;
            return StepResult::terminated(true);
        }
        StepResult::new(false, false, timeout)
    }

    fn observe(&self, agent: usize, out: &mut [u8]) {
        self.grid.observe(agent, out);
    }

    fn steps(&self) -> u32 {
        self.steps
    }

    fn render(&self) -> String {
        self.grid.render()
    }

    fn render_view(&self, agent: usize) -> String {
        self.grid.render_view(agent)
    }

    /// `goal_corner`: the speaker's goal, 0 on the left, 1 on the right (the same for
    /// both agents; only the speaker sees it).
    fn truth(&self, _agent: usize) -> Vec<(&'static str, i64)> {
        vec![("goal_corner", (self.goal_x > 1) as i64)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::grid::{ch, CHANNELS};
    use crate::envs::test_util::{cell, obs, rng};
    use crate::envs::EnvName;

    fn cfg() -> EnvConfig {
        EnvConfig::new(EnvName::ClosedRooms, None).unwrap()
    }

    /// A fresh env whose speaker goal is on column `goal_x`.
    fn env_with_goal(goal_x: i32) -> ClosedRooms {
        let mut e = ClosedRooms::new(&cfg());
        let mut r = rng(0);
        while e.goal_x != goal_x {
            e.reset(&mut r);
        }
        e
    }

    const R: u8 = 1;
    const L: u8 = 3;

    #[test]
    fn layout_starts_and_random_goal_side() {
        let mut e = ClosedRooms::new(&cfg());
        let mut r = rng(9);
        let mut sides = [0; 2];
        for _ in 0..100 {
            e.reset(&mut r);
            assert_eq!(e.grid.agent_pos(0), (3, 1));
            assert_eq!(e.grid.agent_pos(1), (3, 3));
            let top = if e.goal_x == 1 { "#G.0..#" } else { "#..0.G#" };
            assert_eq!(
                e.render(),
                format!("#######\n{top}\n#######\n#G.1.G#\n#######\n")
            );
            sides[(e.goal_x == 5) as usize] += 1;
        }
        assert!(sides[0] > 20 && sides[1] > 20, "{sides:?}");
    }

    #[test]
    fn success_pays_both_the_time_discounted_reward() {
        let mut e = env_with_goal(5);
        let mut r = rng(0);
        let mut rew = [9.0f32; 2];
        // The speaker arrives first and waits: nothing ends.
        let res = e.step(&[R, 0], &mut r, &mut rew);
        assert!(!res.done);
        let res = e.step(&[R, R], &mut r, &mut rew);
        assert!(!res.done, "speaker on goal alone ends nothing");
        assert_eq!(rew, [0.0, 0.0]);
        let res = e.step(&[0, R], &mut r, &mut rew);
        assert_eq!(res, StepResult::terminated(true));
        let want = 1.0 - 0.9 * 3.0 / 16.0;
        assert_eq!(rew, [want, want]);
    }

    #[test]
    fn listener_on_the_right_corner_alone_waits() {
        let mut e = env_with_goal(1);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        assert!(!e.step(&[0, L], &mut r, &mut rew).done);
        assert!(!e.step(&[0, L], &mut r, &mut rew).done, "listener on (1,3)");
        assert!(!e.step(&[R, 0], &mut r, &mut rew).done, "speaker leaves");
        assert!(!e.step(&[L, 0], &mut r, &mut rew).done);
        assert!(!e.step(&[L, 0], &mut r, &mut rew).done);
        let res = e.step(&[L, 0], &mut r, &mut rew);
        assert_eq!(res, StepResult::terminated(true));
        assert_eq!(rew[0], 1.0 - 0.9 * 6.0 / 16.0);
    }

    #[test]
    fn wrong_corner_ends_with_zero() {
        let mut e = env_with_goal(1);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        // The speaker is on its goal, but the listener goes right.
        e.step(&[L, R], &mut r, &mut rew);
        let res = e.step(&[L, R], &mut r, &mut rew);
        assert_eq!(e.grid.agent_pos(0), (1, 1));
        assert_eq!(res, StepResult::terminated(false));
        assert_eq!(rew, [0.0, 0.0]);
    }

    #[test]
    fn episode_ends_at_max_steps_with_zero() {
        let mut e = env_with_goal(5);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        for i in 1..=16 {
            let res = e.step(&[R, 2], &mut r, &mut rew);
            assert_eq!(res.done, i == 16, "step {i}");
            assert!(!res.success);
            assert_eq!(rew, [0.0, 0.0]);
        }
        assert_eq!(e.steps(), 16);
    }

    #[test]
    fn speaker_sees_its_goal_listener_sees_two_identical_corners() {
        let e = env_with_goal(5);
        let o = obs(&e, 0);
        assert_eq!(cell(&o, 5, 2, 0, ch::OWN_GOAL), 1);
        assert_eq!(cell(&o, 5, -2, 0, ch::OWN_GOAL), 0);
        let o = obs(&e, 1);
        let left = &o[(2 * 5) * CHANNELS..(2 * 5 + 1) * CHANNELS];
        let right = &o[(2 * 5 + 4) * CHANNELS..(2 * 5 + 5) * CHANNELS];
        assert_eq!(left, right);
        assert_eq!(left[ch::OWN_GOAL], 1);
        // The listener's observation is the same for both goal sides.
        let other = env_with_goal(1);
        assert_eq!(obs(&other, 1), o);
        assert_ne!(obs(&other, 0), obs(&e, 0));
    }

    /// Every reachable state: speaker anywhere in the top room, listener anywhere in
    /// the bottom room, both goal sides, for several view sizes.
    #[test]
    fn listener_never_sees_the_speaker_or_its_goal() {
        for view in [3, 5, 7, 9, 11] {
            let cfg = EnvConfig { view, ..cfg() };
            for goal_x in [1, 5] {
                let mut e = ClosedRooms::new(&cfg);
                let mut r = rng(0);
                while e.goal_x != goal_x {
                    e.reset(&mut r);
                }
                for sx in 1..=5 {
                    for lx in 1..=5 {
                        e.grid.place_agent(0, sx, 1);
                        e.grid.place_agent(1, lx, 3);
                        let mut o = vec![0u8; cfg.spec().obs_dim];
                        e.observe(1, &mut o);
                        let rad = (view / 2) as i32;
                        for dy in -rad..=rad {
                            for dx in -rad..=rad {
                                assert_eq!(cell(&o, view, dx, dy, ch::AGENT), 0);
                                assert_eq!(cell(&o, view, dx, dy, ch::OTHER_GOAL), 0);
                                if 3 + dy < 2 {
                                    let hidden =
                                        (0..CHANNELS).all(|c| cell(&o, view, dx, dy, c) == 0);
                                    assert!(hidden, "view {view} l=({lx},3) cell ({dx},{dy})");
                                }
                            }
                        }
                        // Symmetrically, the speaker never sees the listener.
                        e.observe(0, &mut o);
                        assert!(o.chunks(CHANNELS).all(|c| c[ch::AGENT] == 0));
                    }
                }
            }
        }
    }

    #[test]
    fn random_walks_never_show_the_speaker_to_the_listener() {
        let mut e = ClosedRooms::new(&cfg());
        let mut r = rng(11);
        let mut rew = [0.0f32; 2];
        let mut o = vec![0u8; e.spec().obs_dim];
        for _ in 0..20_000 {
            let a = [r.random_range(0..5u8), r.random_range(0..5u8)];
            if e.step(&a, &mut r, &mut rew).done {
                e.reset(&mut r);
            }
            e.observe(1, &mut o);
            assert!(o
                .chunks(CHANNELS)
                .all(|c| c[ch::AGENT] == 0 && c[ch::OTHER_GOAL] == 0));
            assert_eq!(e.grid.agent_pos(0).1, 1);
            assert_eq!(e.grid.agent_pos(1).1, 3);
        }
    }

    #[test]
    fn with_see_through_walls_the_listener_does_see_the_speaker() {
        // The occlusion test above can fail: without line of sight it would.
        let cfg = EnvConfig {
            see_through_walls: true,
            ..cfg()
        };
        let e = ClosedRooms::new(&cfg);
        let o = obs(&e, 1);
        assert_eq!(cell(&o, 5, 0, -2, ch::AGENT), 1);
    }
}

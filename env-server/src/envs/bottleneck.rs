//! Bottleneck: two one-row rooms joined by a single cell; the agents must swap rooms.
//!
//! ```text
//! #######      x = 0..6, y = 0..4
//! #0..GG#      room A: y = 1, x = 1..5   (GG: agent 1's goal zone)
//! ###.###      the bottleneck: (3, 2)
//! #GG..1#      room B: y = 3, x = 1..5   (GG: agent 0's goal zone)
//! #######
//! ```
//!
//! * 2 agents (as in gym-multigrid's `BottleneckGame2A7x5F`): agent 0 starts at (1, 1)
//!   with its goal zone (1, 3) and (2, 3) — the corner of the other room plus one cell
//!   inward; agent 1 starts at (5, 3) with goal zone (5, 1) and (4, 1).
//! * 3 or 4 agents: agent k starts on corner k of (1, 1), (5, 1), (1, 3), (5, 3) (or, with
//!   `random_starts`, on distinct corners drawn at random each episode), and an agent's
//!   goal is the whole opposite row (`x = 1..5`).
//!
//! Actions: stay, right, down, left, up. Reward per agent: `−1/max_steps` every step,
//! `+1` the first time it stands on its goal. Success: every agent on its goal at once,
//! which ends the episode. `max_steps` 32 (2 and 3 agents) or 64 (4 agents).

use super::grid::{shuffle, Grid, Move, Tile};
use super::{action_of, Env, EnvConfig, EnvRng, EnvSpec, StepResult};

/// Map width.
pub const WIDTH: usize = 7;
/// Map height.
pub const HEIGHT: usize = 5;
/// The four room corners: top-left, top-right, bottom-left, bottom-right.
pub const CORNERS: [(i32, i32); 4] = [(1, 1), (5, 1), (1, 3), (5, 3)];

/// The Bottleneck environment; see the module documentation.
pub struct Bottleneck {
    spec: EnvSpec,
    grid: Grid,
    steps: u32,
    /// Whether each agent has already been paid its +1.
    reached: Vec<bool>,
    order: Vec<usize>,
    random_starts: bool,
}

impl Bottleneck {
    /// A Bottleneck for a validated config (2, 3 or 4 agents).
    pub fn new(cfg: &EnvConfig) -> Bottleneck {
        let spec = cfg.spec();
        let n = spec.agents;
        let mut env = Bottleneck {
            spec,
            grid: Grid::new(WIDTH, HEIGHT, n, cfg.view, cfg.see_through_walls),
            steps: 0,
            reached: vec![false; n],
            order: (0..n).collect(),
            random_starts: cfg.random_starts,
        };
        env.reset(&mut EnvRng::new(0));
        env
    }

    /// Whether agent `k` stands on one of its goal cells.
    fn on_goal(&self, k: usize) -> bool {
        let (x, y) = self.grid.agent_pos(k);
        matches!(self.grid.tile(x, y), Tile::Goal(m) if m & (1 << k) != 0)
    }

    /// The underlying grid (for tests and tools).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }
}

impl Env for Bottleneck {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut EnvRng) {
        let n = self.spec.agents;
        let g = &mut self.grid;
        g.fill(Tile::Floor);
        g.wall_border();
        for x in 0..WIDTH as i32 {
            if x != 3 {
                g.set_tile(x, 2, Tile::Wall);
            }
        }
        if n == 2 {
            g.place_agent(0, 1, 1);
            g.place_agent(1, 5, 3);
            g.set_tile(1, 3, Tile::Goal(0b01));
            g.set_tile(2, 3, Tile::Goal(0b01));
            g.set_tile(5, 1, Tile::Goal(0b10));
            g.set_tile(4, 1, Tile::Goal(0b10));
        } else {
            let mut corners = [0, 1, 2, 3];
            if self.random_starts {
                shuffle(&mut corners, rng);
            }
            let mut masks = [0u8; 2]; // goal masks of rows y = 1 and y = 3
            for k in 0..n {
                let (x, y) = CORNERS[corners[k]];
                g.place_agent(k, x, y);
                // The goal is the opposite row.
                masks[if y == 1 { 1 } else { 0 }] |= 1 << k;
            }
            for x in 1..=5 {
                for (row, &m) in [1, 3].iter().zip(masks.iter()) {
                    if m != 0 {
                        g.set_tile(x, *row, Tile::Goal(m));
                    }
                }
            }
        }
        self.steps = 0;
        self.reached.fill(false);
    }

    fn step(&mut self, actions: &[u8], rng: &mut EnvRng, rewards: &mut [f32]) -> StepResult {
        let n = self.spec.agents;
        self.steps += 1;
        shuffle(&mut self.order, rng);
        for i in 0..n {
            let k = self.order[i];
            let a = action_of(actions, k, self.spec.actions);
            self.grid.try_move(k, Move::from_action(a));
        }
        let penalty = -1.0 / self.spec.max_steps as f32;
        let mut all = true;
        for (k, r) in rewards.iter_mut().enumerate().take(n) {
            *r = penalty;
            if self.on_goal(k) {
                if !self.reached[k] {
                    self.reached[k] = true;
                    *r += 1.0;
                }
            } else {
                all = false;
            }
        }
        StepResult::new(all, all, self.steps >= self.spec.max_steps)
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

    /// The agent's own place: `cell` (y·7 + x), `gap_distance` (steps to the bottleneck
    /// cell (3, 2), walls aside: |x − 3| + |y − 2|) and `row` (1 top room, 2 the gap, 3
    /// bottom room).
    fn truth(&self, agent: usize) -> Vec<(&'static str, i64)> {
        let (x, y) = self.grid.agent_pos(agent);
        vec![
            ("cell", (y * WIDTH as i32 + x) as i64),
            ("gap_distance", ((x - 3).abs() + (y - 2).abs()) as i64),
            ("row", y as i64),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::grid::ch;
    use crate::envs::test_util::{cell, hidden, obs, rng};
    use crate::envs::EnvName;

    fn env(agents: usize) -> Bottleneck {
        Bottleneck::new(&EnvConfig::new(EnvName::Bottleneck, Some(agents)).unwrap())
    }

    const R: u8 = 1;
    const D: u8 = 2;
    const L: u8 = 3;
    const U: u8 = 4;

    #[test]
    fn two_agent_layout_and_starts() {
        let e = env(2);
        assert_eq!(e.render(), "#######\n#0..GG#\n###.###\n#GG..1#\n#######\n");
        assert_eq!(e.grid.tile(4, 1), Tile::Goal(0b10));
        assert_eq!(e.grid.tile(5, 1), Tile::Goal(0b10));
        assert_eq!(e.grid.tile(1, 3), Tile::Goal(0b01));
        assert_eq!(e.grid.tile(2, 3), Tile::Goal(0b01));
        assert_eq!(e.steps(), 0);
    }

    #[test]
    fn three_and_four_agent_starts_are_distinct_corners_with_opposite_row_goals() {
        for n in [3, 4] {
            let mut e = Bottleneck::new(&EnvConfig {
                random_starts: true,
                ..EnvConfig::new(EnvName::Bottleneck, Some(n)).unwrap()
            });
            let mut seen = std::collections::HashSet::new();
            let mut r = rng(5);
            for _ in 0..50 {
                e.reset(&mut r);
                let mut pos: Vec<_> = (0..n).map(|k| e.grid.agent_pos(k)).collect();
                seen.insert(pos.clone());
                for (k, &(x, y)) in pos.iter().enumerate() {
                    assert!(CORNERS.contains(&(x, y)));
                    let goal_row = 4 - y;
                    for gx in 1..=5 {
                        match e.grid.tile(gx, goal_row) {
                            Tile::Goal(m) => assert!(m & (1 << k) != 0),
                            t => panic!("{t:?} at ({gx},{goal_row})"),
                        }
                    }
                    assert!(!e.on_goal(k));
                }
                pos.sort();
                pos.dedup();
                assert_eq!(pos.len(), n);
                // The bottleneck stays floor.
                assert_eq!(e.grid.tile(3, 2), Tile::Floor);
            }
            assert!(seen.len() > 5, "starts are random");
        }
    }

    #[test]
    fn fixed_starts_put_agent_k_on_corner_k() {
        for n in [3, 4] {
            let mut e = env(n);
            let mut r = rng(9);
            for _ in 0..20 {
                e.reset(&mut r);
                for (k, &corner) in CORNERS.iter().enumerate().take(n) {
                    assert_eq!(e.grid.agent_pos(k), corner);
                }
            }
        }
    }

    #[test]
    fn penalty_every_step_and_plus_one_only_once() {
        let mut e = env(2);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let p = -1.0 / 32.0;
        // Agent 0 crosses to (2,3); agent 1 waits at (5,3).
        for (i, a) in [R, R, D, D, L].into_iter().enumerate() {
            let res = e.step(&[a, 0], &mut r, &mut rew);
            assert!(!res.done, "step {i}");
            if i < 4 {
                assert_eq!(rew, [p, p], "step {i}");
            }
        }
        assert_eq!(e.grid.agent_pos(0), (2, 3));
        assert_eq!(rew, [1.0 + p, p], "reached at step 5");
        // Leave the goal and come back: no second +1.
        e.step(&[R, 0], &mut r, &mut rew);
        assert_eq!(rew, [p, p]);
        e.step(&[L, 0], &mut r, &mut rew);
        assert_eq!(rew, [p, p]);
        assert_eq!(e.steps(), 7);
    }

    #[test]
    fn success_needs_everyone_on_goal_at_once() {
        let mut e = env(2);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        // Agent 0 goes down first, agent 1 waits beside the bottleneck.
        let plan: [[u8; 2]; 9] = [
            [R, L],
            [R, 0],
            [D, 0],
            [D, 0], // agent 0 at (3,3), agent 1 at (4,3)
            [L, 0], // agent 0 at (2,3): on its goal
            [0, L], // agent 1 at (3,3)
            [0, U],
            [0, U], // agent 1 at (3,1)
            [0, R], // agent 1 at (4,1): on its goal -> success
        ];
        for (i, acts) in plan.iter().enumerate() {
            let res = e.step(acts, &mut r, &mut rew);
            assert_eq!(res.done, i == 8, "step {i}");
            assert_eq!(res.success, i == 8, "step {i}");
        }
        let p = -1.0 / 32.0;
        assert_eq!(rew, [p, 1.0 + p]);
        assert_eq!(e.steps(), 9);
    }

    #[test]
    fn episode_ends_at_max_steps() {
        let mut e = env(4);
        assert_eq!(e.spec().max_steps, 64);
        let mut r = rng(0);
        let mut rew = [0.0f32; 4];
        for i in 1..=64 {
            let res = e.step(&[0, 0, 0, 0], &mut r, &mut rew);
            assert_eq!(res.done, i == 64);
            assert!(!res.success);
        }
        assert_eq!(rew, [-1.0 / 64.0; 4]);
    }

    #[test]
    fn two_agents_moving_into_the_same_cell() {
        // Agent 0 at (3,1) and agent 1 at (3,3) both step into the bottleneck (3,2):
        // exactly one gets it, the other stays; over many seeds both orders happen.
        let mut winners = [0; 2];
        for seed in 0..64 {
            let mut e = env(2);
            e.grid.place_agent(0, 3, 1);
            e.grid.place_agent(1, 3, 3);
            let mut r = rng(seed);
            let mut rew = [0.0f32; 2];
            e.step(&[D, U], &mut r, &mut rew);
            let p0 = e.grid.agent_pos(0);
            let p1 = e.grid.agent_pos(1);
            assert_ne!(p0, p1);
            match (p0, p1) {
                ((3, 2), (3, 3)) => winners[0] += 1,
                ((3, 1), (3, 2)) => winners[1] += 1,
                other => panic!("{other:?}"),
            }
        }
        assert!(winners[0] > 0 && winners[1] > 0, "{winners:?}");
    }

    #[test]
    fn invalid_actions_are_noops() {
        let mut e = env(2);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        e.step(&[5, 200], &mut r, &mut rew);
        e.step(&[255], &mut r, &mut rew);
        assert_eq!(e.grid.agent_pos(0), (1, 1));
        assert_eq!(e.grid.agent_pos(1), (5, 3));
    }

    #[test]
    fn the_other_room_is_hidden_except_through_the_bottleneck() {
        let e = env(2);
        let o = obs(&e, 0);
        // Agent 0 at (1,1): the wall row is visible, the room below is not.
        assert_eq!(cell(&o, 5, 0, 1, ch::WALL), 1);
        assert!(hidden(&o, 5, 0, 2));
        assert!(hidden(&o, 5, 1, 2));
        assert!(hidden(&o, 5, 2, 2), "(3,3) is behind (2,2)");
        // The segment to the bottleneck (3,2) crosses the wall (2,2).
        assert!(hidden(&o, 5, 2, 1));
        assert_eq!(e.render_view(0), "?????\n?###?\n?#0..\n?###?\n?????\n");
        // From inside the bottleneck both rooms are in sight.
        let mut e = e;
        e.grid.place_agent(0, 3, 2);
        let o = obs(&e, 0);
        assert_eq!(cell(&o, 5, 0, 0, ch::SELF), 1);
        assert!(hidden(&o, 5, 2, 1), "agent 1 at (5,3), behind (4,2)");
        assert_eq!(cell(&o, 5, -1, 1, ch::OWN_GOAL), 1, "(2,3)");
        assert_eq!(cell(&o, 5, 1, -1, ch::OTHER_GOAL), 1, "(4,1)");
        assert_eq!(e.render_view(0), "#####\n?..G?\n?#0#?\n?G..?\n#####\n");
    }
}

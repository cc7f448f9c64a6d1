//! Level-based Foraging, cooperative: every food needs both agents loading it together.
//!
//! ```text
//! ........      an 8 × 8 field (lbf_size), no walls: off the field reads as wall
//! .F....0.
//! ........
//! ........
//! ...1....
//! .....F..      2 food items (lbf_food)
//! ........
//! ........
//! ```
//!
//! Placement follows lbforaging 2.0 (`Foraging-2s-8x8-2p-2f-coop-v3`): agents first,
//! on distinct random cells anywhere; then each food on a random empty cell off the
//! field's border with no other food in its 3 × 3 neighbourhood nor within two cells in
//! the same row or column (when no such cell is left the spacing, then the border rule,
//! is dropped).
//!
//! Levels are fixed as in lbforaging's cooperative mode for two players: every agent has
//! level 1 and every food level 2, so a food is collected only when two agents stand on
//! its four neighbours and choose load in the same step (with two players: both of them).
//! One agent alone loading does nothing. Since the levels never vary they are not part of
//! the observation.
//!
//! Teams of 2 to 16 players: by default the field grows with the team so that each
//! player has the same room, side round(8·√(N/2)) (8, 11, 16, 23 for 2, 4, 8, 16
//! players), with one food per player; a food still needs two of them.
//!
//! Open teams (`env-server serve --max-agents`): players may join and leave while the
//! team trains. A player's body enters or leaves a copy only when that copy starts its
//! next episode; a player without a body is not on the field, gets reward 0 and an
//! all-zero observation, and the food stays as many as the capacity's.
//!
//! Actions (lbforaging's order): none, north (y − 1), south (y + 1), west (x − 1),
//! east (x + 1), load. Food is not walkable. Rewards, per agent and step:
//! `−1/max_steps`, plus `1/food_count` to every agent for each food collected in the
//! step, so a team that eats everything collects 1 per agent. The episode ends in
//! success when all food is collected, or at `max_steps` (128).

use super::grid::{shuffle, Grid, Move, Tile, NEIGHBOURS};
use super::{action_of, Env, EnvConfig, EnvRng, EnvSpec, StepResult};

/// The load action.
pub const LOAD: u8 = 5;

/// The level of every food: the sum of two agents' levels (all 1).
pub const FOOD_LEVEL: u8 = 2;

/// The Level-based Foraging environment; see the module documentation.
pub struct Lbf {
    spec: EnvSpec,
    grid: Grid,
    steps: u32,
    size: i32,
    food_count: usize,
    food_left: usize,
    /// Level of every food: 2, so two loading agents beside it collect it (with two
    /// players: both, lbforaging's cooperative mode).
    food_level: u8,
    order: Vec<usize>,
    loading: Vec<bool>,
    /// Who has a body in this episode (open teams; all by default).
    members: Vec<bool>,
    /// Who gets one from the next reset on ([`Env::set_members`]).
    next_members: Vec<bool>,
}

/// Move of an lbforaging action value.
#[inline]
fn lbf_move(a: u8) -> Move {
    match a {
        1 => Move::Up,
        2 => Move::Down,
        3 => Move::Left,
        4 => Move::Right,
        _ => Move::Stay,
    }
}

impl Lbf {
    /// A Level-based Foraging env for a validated config.
    pub fn new(cfg: &EnvConfig) -> Lbf {
        let spec = cfg.spec();
        let n = spec.agents;
        let mut env = Lbf {
            grid: Grid::new(
                cfg.lbf_size,
                cfg.lbf_size,
                n,
                cfg.view,
                cfg.see_through_walls,
            ),
            spec,
            steps: 0,
            size: cfg.lbf_size as i32,
            food_count: cfg.lbf_food,
            food_left: 0,
            food_level: FOOD_LEVEL,
            order: (0..n).collect(),
            loading: vec![false; n],
            members: vec![true; n],
            next_members: vec![true; n],
        };
        env.reset(&mut EnvRng::new(0));
        env
    }

    /// How many players have a body in the current episode.
    #[cfg(test)]
    fn bodies(&self) -> usize {
        self.members.iter().filter(|&&m| m).count()
    }

    /// Food items not yet collected.
    pub fn food_left(&self) -> usize {
        self.food_left
    }

    /// The underlying grid (for tests and tools).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Whether a food lies within lbforaging's exclusion zone around (x, y).
    fn food_near(&self, x: i32, y: i32) -> bool {
        let is_food = |x: i32, y: i32| matches!(self.grid.tile(x, y), Tile::Food(_));
        for dy in -1..=1 {
            for dx in -1..=1 {
                if is_food(x + dx, y + dy) {
                    return true;
                }
            }
        }
        is_food(x - 2, y) || is_food(x + 2, y) || is_food(x, y - 2) || is_food(x, y + 2)
    }

    /// Places one food on a random cell, following lbforaging's rules where possible.
    fn place_food(&mut self, rng: &mut EnvRng) {
        let s = self.size;
        let inner = |x: i32, y: i32| x >= 1 && y >= 1 && x < s - 1 && y < s - 1;
        let cell = self
            .grid
            .random_cell(rng, |x, y, t| {
                t == Tile::Floor && inner(x, y) && !self.food_near(x, y)
            })
            .or_else(|| {
                self.grid
                    .random_cell(rng, |x, y, t| t == Tile::Floor && inner(x, y))
            })
            .or_else(|| self.grid.random_cell(rng, |_, _, t| t == Tile::Floor));
        let (x, y) = cell.expect("validated: food and agents fit on the field");
        self.grid.set_tile(x, y, Tile::Food(self.food_level));
    }
}

impl Env for Lbf {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut EnvRng) {
        self.grid.fill(Tile::Floor);
        self.members.clone_from(&self.next_members);
        for k in 0..self.spec.agents {
            if !self.members[k] {
                continue;
            }
            let (x, y) = self
                .grid
                .random_cell(rng, |_, _, _| true)
                .expect("validated: agents fit on the field");
            self.grid.place_agent(k, x, y);
        }
        for _ in 0..self.food_count {
            self.place_food(rng);
        }
        self.food_left = self.food_count;
        self.steps = 0;
    }

    fn step(&mut self, actions: &[u8], rng: &mut EnvRng, rewards: &mut [f32]) -> StepResult {
        let n = self.spec.agents;
        self.steps += 1;
        shuffle(&mut self.order, rng);
        let mut any_load = false;
        for i in 0..n {
            let k = self.order[i];
            if !self.members[k] {
                self.loading[k] = false;
                continue;
            }
            let a = action_of(actions, k, self.spec.actions);
            self.loading[k] = a == LOAD;
            any_load |= a == LOAD;
            self.grid.try_move(k, lbf_move(a));
        }
        let mut eaten = 0usize;
        if any_load {
            for k in 0..n {
                if !self.loading[k] {
                    continue;
                }
                let (x, y) = self.grid.agent_pos(k);
                for (dx, dy) in NEIGHBOURS {
                    let (fx, fy) = (x + dx, y + dy);
                    let Tile::Food(level) = self.grid.tile(fx, fy) else {
                        continue;
                    };
                    // Sum the levels (all 1) of the loading agents around this food.
                    let mut total = 0u32;
                    for (ex, ey) in NEIGHBOURS {
                        if let Some(j) = self.grid.agent_at(fx + ex, fy + ey) {
                            total += self.loading[j] as u32;
                        }
                    }
                    if total >= level as u32 {
                        self.grid.set_tile(fx, fy, Tile::Floor);
                        eaten += 1;
                    }
                }
            }
        }
        self.food_left -= eaten;
        let r = -1.0 / self.spec.max_steps as f32 + eaten as f32 / self.food_count as f32;
        for (x, &member) in rewards.iter_mut().zip(&self.members).take(n) {
            *x = if member { r } else { 0.0 };
        }
        let success = self.food_left == 0;
        StepResult::new(success, success, self.steps >= self.spec.max_steps)
    }

    fn observe(&self, agent: usize, out: &mut [u8]) {
        if self.members[agent] {
            self.grid.observe(agent, out);
        } else {
            out[..self.spec.obs_dim].fill(0);
        }
    }

    fn steps(&self) -> u32 {
        self.steps
    }

    fn render(&self) -> String {
        self.grid.render()
    }

    fn render_view(&self, agent: usize) -> String {
        if self.members[agent] {
            self.grid.render_view(agent)
        } else {
            "(no body in this episode)\n".to_owned()
        }
    }

    fn set_members(&mut self, members: &[bool]) {
        for (m, &x) in self.next_members.iter_mut().zip(members) {
            *m = x;
        }
    }

    /// Where the nearest food lies from the agent (Manhattan distance, ties to the first
    /// in row-major order): `food_direction`, 3·(sign dy + 1) + (sign dx + 1) (0 up-left
    /// … 4 on it … 8 down-right), and `food_distance`; both −1 when no food is left.
    fn truth(&self, agent: usize) -> Vec<(&'static str, i64)> {
        if !self.members[agent] {
            return vec![("food_direction", -1), ("food_distance", -1)];
        }
        let (ax, ay) = self.grid.agent_pos(agent);
        let mut best: Option<(i32, i32, i32)> = None;
        for y in 0..self.grid.height() {
            for x in 0..self.grid.width() {
                if matches!(self.grid.tile(x, y), Tile::Food(_)) {
                    let d = (x - ax).abs() + (y - ay).abs();
                    if best.is_none_or(|b| d < b.2) {
                        best = Some((x - ax, y - ay, d));
                    }
                }
            }
        }
        match best {
            Some((dx, dy, d)) => vec![
                (
                    "food_direction",
                    (3 * (dy.signum() + 1) + dx.signum() + 1) as i64,
                ),
                ("food_distance", d as i64),
            ],
            None => vec![("food_direction", -1), ("food_distance", -1)],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::grid::ch;
    use crate::envs::test_util::{cell, hidden, obs, rng};
    use crate::envs::EnvName;

    fn cfg() -> EnvConfig {
        EnvConfig::new(EnvName::Lbf, None).unwrap()
    }

    const N: u8 = 1;
    const S: u8 = 2;
    const W: u8 = 3;
    const E: u8 = 4;

    /// Food at (2,2) and (5,5); agent 0 left of the first, agent 1 above it.
    fn fixed() -> Lbf {
        let mut e = Lbf::new(&cfg());
        e.grid.fill(Tile::Floor);
        e.grid.set_tile(2, 2, Tile::Food(2));
        e.grid.set_tile(5, 5, Tile::Food(2));
        e.grid.place_agent(0, 1, 2);
        e.grid.place_agent(1, 2, 1);
        e.food_left = 2;
        e
    }

    #[test]
    fn placement_follows_lbforaging() {
        let mut e = Lbf::new(&cfg());
        let mut r = rng(4);
        let mut food_cells = std::collections::HashSet::new();
        for _ in 0..500 {
            e.reset(&mut r);
            let mut food = vec![];
            for y in 0..8 {
                for x in 0..8 {
                    if let Tile::Food(l) = e.grid.tile(x, y) {
                        assert_eq!(l, 2);
                        assert!((1..7).contains(&x) && (1..7).contains(&y), "off the border");
                        assert!(e.grid.agent_at(x, y).is_none());
                        food.push((x, y));
                        food_cells.insert((x, y));
                    }
                }
            }
            assert_eq!(food.len(), 2);
            let (a, b) = (food[0], food[1]);
            let (ddx, ddy) = ((a.0 - b.0).abs(), (a.1 - b.1).abs());
            assert!(ddx.max(ddy) > 1, "not neighbours");
            let in_line = (ddx == 0 && ddy <= 2) || (ddy == 0 && ddx <= 2);
            assert!(!in_line, "spacing");
            assert_ne!(e.grid.agent_pos(0), e.grid.agent_pos(1));
            assert_eq!(e.food_left(), 2);
        }
        assert_eq!(food_cells.len(), 36, "every inner cell gets food sometimes");
    }

    #[test]
    fn a_player_without_a_body_is_off_the_field_from_the_next_episode() {
        let c = EnvConfig::new(EnvName::Lbf, Some(3)).unwrap();
        let mut e = Lbf::new(&c);
        let mut r = rng(7);
        e.reset(&mut r);
        e.set_members(&[true, false, true]);
        // The running episode keeps every body.
        assert_eq!(e.bodies(), 3);
        assert!(obs(&e, 1).contains(&1));
        e.reset(&mut r);
        assert_eq!(e.bodies(), 2);
        let on_field = |e: &Lbf, k: usize| {
            (0..e.size).any(|y| (0..e.size).any(|x| e.grid.agent_at(x, y) == Some(k)))
        };
        assert!(!on_field(&e, 1), "agent 1 has no body");
        assert!(on_field(&e, 0) && on_field(&e, 2));
        assert!(obs(&e, 1).iter().all(|&x| x == 0), "no body, nothing seen");
        assert!(obs(&e, 0).contains(&1));
        assert_eq!(e.truth(1), [("food_direction", -1), ("food_distance", -1)]);
        let before = e.grid.render();
        let mut rew = [9.0f32; 3];
        e.step(&[0, E, 0], &mut r, &mut rew);
        assert_eq!(e.grid.render(), before, "its actions move nothing");
        assert_eq!(rew, [-1.0 / 128.0, 0.0, -1.0 / 128.0]);
        // Back at the next episode start.
        e.set_members(&[true; 3]);
        e.reset(&mut r);
        assert_eq!(e.bodies(), 3);
        assert!(on_field(&e, 1));
    }

    #[test]
    fn one_agent_loading_alone_does_nothing() {
        let mut e = fixed();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let res = e.step(&[LOAD, 0], &mut r, &mut rew);
        assert!(!res.done);
        assert_eq!(e.grid.tile(2, 2), Tile::Food(2));
        assert_eq!(rew, [-1.0 / 128.0; 2]);
        // Both adjacent, only one loading: still nothing.
        let res = e.step(&[0, LOAD], &mut r, &mut rew);
        assert!(!res.done);
        assert_eq!(e.food_left(), 2);
    }

    #[test]
    fn both_loading_collects_and_pays_everyone_the_share() {
        let mut e = fixed();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let res = e.step(&[LOAD, LOAD], &mut r, &mut rew);
        assert!(!res.done);
        assert_eq!(e.grid.tile(2, 2), Tile::Floor);
        assert_eq!(e.food_left(), 1);
        assert_eq!(rew, [0.5 - 1.0 / 128.0; 2]);
        // Walk to the second food: agent 0 to (4,5), agent 1 to (5,4).
        let walk: [[u8; 2]; 6] = [[E, E], [E, E], [S, E], [S, S], [S, S], [E, S]];
        for a in walk {
            assert!(!e.step(&a, &mut r, &mut rew).done);
        }
        assert_eq!(e.grid.agent_pos(0), (4, 5));
        assert_eq!(e.grid.agent_pos(1), (5, 4));
        let res = e.step(&[LOAD, LOAD], &mut r, &mut rew);
        assert_eq!(res, StepResult::terminated(true));
        assert_eq!(rew, [0.5 - 1.0 / 128.0; 2]);
        assert_eq!(e.steps(), 8);
    }

    /// A team of four on the scaled field: any two loading beside a food collect it,
    /// and the others keep their share of the reward.
    #[test]
    fn in_a_team_of_four_any_two_collect_a_food() {
        let cfg = EnvConfig::new(EnvName::Lbf, Some(4)).unwrap();
        let mut e = Lbf::new(&cfg);
        e.grid.fill(Tile::Floor);
        e.grid.clear_agents();
        e.grid.set_tile(3, 3, Tile::Food(FOOD_LEVEL));
        for (k, (x, y)) in [(2, 3), (9, 9), (3, 2), (9, 1)].into_iter().enumerate() {
            e.grid.place_agent(k, x, y);
        }
        e.food_left = 4;
        let mut r = rng(0);
        let mut rew = [0.0f32; 4];
        e.step(&[LOAD, LOAD, 0, 0], &mut r, &mut rew);
        assert_eq!(e.food_left(), 4, "agent 1 is far away");
        e.step(&[LOAD, 0, LOAD, 0], &mut r, &mut rew);
        assert_eq!(e.grid.tile(3, 3), Tile::Floor);
        assert_eq!(e.food_left(), 3);
        assert_eq!(
            rew,
            [0.25 - 1.0 / 128.0; 4],
            "one food of four, for everyone"
        );
        let mut fresh = Lbf::new(&cfg);
        fresh.reset(&mut r);
        assert_eq!(fresh.food_left(), 4);
        assert_eq!(fresh.grid().width(), 11);
    }

    #[test]
    fn loading_far_from_food_does_nothing() {
        let mut e = fixed();
        e.grid.place_agent(1, 6, 1);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        e.step(&[LOAD, LOAD], &mut r, &mut rew);
        assert_eq!(e.food_left(), 2);
    }

    #[test]
    fn food_blocks_movement_and_the_field_edge_too() {
        let mut e = fixed();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        e.step(&[E, S], &mut r, &mut rew);
        assert_eq!(e.grid.agent_pos(0), (1, 2));
        assert_eq!(e.grid.agent_pos(1), (2, 1));
        e.grid.place_agent(0, 0, 0);
        e.step(&[N, 0], &mut r, &mut rew);
        e.step(&[W, 0], &mut r, &mut rew);
        assert_eq!(e.grid.agent_pos(0), (0, 0));
    }

    #[test]
    fn episode_ends_at_max_steps_with_minus_one() {
        let mut e = fixed();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let mut ret = 0.0f32;
        for i in 1..=128 {
            let res = e.step(&[0, 0], &mut r, &mut rew);
            ret += rew[0];
            assert_eq!(res.done, i == 128);
            assert_eq!(res.truncated, i == 128, "the step limit truncates");
            assert!(!res.success);
        }
        assert!((ret + 1.0).abs() < 1e-5);
    }

    #[test]
    fn observation_shows_food_agents_and_the_edge_as_wall() {
        let e = fixed();
        let o = obs(&e, 0);
        // Agent 0 at (1,2): food at (+1,0), agent 1 at (+1,-1), the edge at x = -1.
        assert_eq!(cell(&o, 5, 1, 0, ch::FOOD), 1);
        assert_eq!(cell(&o, 5, 1, 0, ch::FLOOR), 0);
        assert_eq!(cell(&o, 5, 1, -1, ch::AGENT), 1);
        assert_eq!(cell(&o, 5, -2, 0, ch::WALL), 1);
        // Food does not hide what lies behind it.
        assert_eq!(cell(&o, 5, 2, 0, ch::FLOOR), 1);
        // Off the field, seen diagonally: a wall, not hidden (nothing opaque between).
        assert!(!hidden(&o, 5, -2, 2));
        assert_eq!(cell(&o, 5, -2, 2, ch::WALL), 1);
        assert_eq!(e.render_view(0), "#....\n#..1.\n#.0F.\n#....\n#....\n");
    }

    #[test]
    fn invalid_actions_are_noops() {
        let mut e = fixed();
        let before = e.render();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        e.step(&[6, 77], &mut r, &mut rew);
        e.step(&[], &mut r, &mut rew);
        assert_eq!(e.render(), before);
    }

    #[test]
    fn more_food_on_a_bigger_field() {
        let cfg = EnvConfig {
            lbf_size: 12,
            lbf_food: 4,
            ..cfg()
        };
        let mut e = Lbf::new(&cfg);
        let mut r = rng(1);
        for _ in 0..50 {
            e.reset(&mut r);
            assert_eq!(e.render().matches('F').count(), 4);
        }
        // A crowded field still places everything (rules relaxed).
        let cfg = EnvConfig {
            lbf_size: 4,
            lbf_food: 4,
            ..cfg
        };
        let mut e = Lbf::new(&cfg);
        for _ in 0..50 {
            e.reset(&mut r);
            assert_eq!(e.render().matches('F').count(), 4);
        }
    }
}

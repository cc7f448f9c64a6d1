//! RedBlueDoors: open the red door, then the blue one.
//!
//! ```text
//! ##########      a 10 × 10 map: an 8 × 8 room inside walls
//! #........#
//! #....0...#
//! R........#      the red door: left wall, random height y = 1..8
//! #........B      the blue door: right wall, random height y = 1..8
//! #..1.....#
//! #........#
//! #........#
//! #........#
//! ##########
//! ```
//!
//! As in gym-minigrid's and marlgrid's `RedBlueDoors`, the room is `size` × `size`
//! cells including its walls (size 10), with the doors in the left and right walls; the
//! two agents start on distinct random cells of the room.
//!
//! Actions: stay, right, down, left, up, toggle. Toggle opens a closed door or closes an
//! open one on any of the agent's four neighbours (an open door with an agent standing in
//! it does not close). Open doors are walkable; closed doors are opaque.
//!
//! Agents act one at a time in a random order. The episode ends
//! * in success when the blue door is opened while the red one is open: both agents get
//!   `1 − 0.9·t/max_steps` (t = steps taken, this one included);
//! * in failure, reward 0, when the blue door is opened while the red one is closed
//!   (including a red door opened later in the same step's turn order);
//! * at `max_steps` (512), reward 0.

use super::grid::{shuffle, DoorColor, Grid, Move, Tile, NEIGHBOURS};
use super::{action_of, Env, EnvConfig, EnvRng, EnvSpec, StepResult};
use rand::Rng;

/// Side of the map, walls included.
pub const SIZE: usize = 10;
/// The toggle action.
pub const TOGGLE: u8 = 5;

/// The RedBlueDoors environment; see the module documentation.
pub struct RedBlueDoors {
    spec: EnvSpec,
    grid: Grid,
    steps: u32,
    red: (i32, i32),
    blue: (i32, i32),
    order: Vec<usize>,
}

/// What a toggle did to the blue door.
enum Outcome {
    Success,
    Failure,
}

impl RedBlueDoors {
    /// A RedBlueDoors for a validated config.
    pub fn new(cfg: &EnvConfig) -> RedBlueDoors {
        let spec = cfg.spec();
        let mut env = RedBlueDoors {
            grid: Grid::new(SIZE, SIZE, spec.agents, cfg.view, cfg.see_through_walls),
            order: (0..spec.agents).collect(),
            spec,
            steps: 0,
            red: (0, 1),
            blue: (SIZE as i32 - 1, 1),
        };
        env.reset(&mut EnvRng::new(0));
        env
    }

    /// Position of the red door (in the left wall).
    pub fn red_door(&self) -> (i32, i32) {
        self.red
    }

    /// Position of the blue door (in the right wall).
    pub fn blue_door(&self) -> (i32, i32) {
        self.blue
    }

    /// Whether the door at `pos` is open.
    pub fn is_open(&self, pos: (i32, i32)) -> bool {
        matches!(self.grid.tile(pos.0, pos.1), Tile::Door { open: true, .. })
    }

    /// The underlying grid (for tests and tools).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Agent `k` toggles every door next to it.
    fn toggle(&mut self, k: usize) -> Option<Outcome> {
        let (x, y) = self.grid.agent_pos(k);
        for (dx, dy) in NEIGHBOURS {
            let (nx, ny) = (x + dx, y + dy);
            if let Tile::Door { color, open } = self.grid.tile(nx, ny) {
                if open {
                    if self.grid.agent_at(nx, ny).is_none() {
                        self.grid
                            .set_tile(nx, ny, Tile::Door { color, open: false });
                    }
                } else {
                    self.grid.set_tile(nx, ny, Tile::Door { color, open: true });
                    if color == DoorColor::Blue {
                        return Some(if self.is_open(self.red) {
                            Outcome::Success
                        } else {
                            Outcome::Failure
                        });
                    }
                }
            }
        }
        None
    }
}

impl Env for RedBlueDoors {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut EnvRng) {
        let s = SIZE as i32;
        let g = &mut self.grid;
        g.fill(Tile::Floor);
        g.wall_border();
        self.red = (0, rng.random_range(1..s - 1));
        self.blue = (s - 1, rng.random_range(1..s - 1));
        g.set_tile(
            self.red.0,
            self.red.1,
            Tile::Door {
                color: DoorColor::Red,
                open: false,
            },
        );
        g.set_tile(
            self.blue.0,
            self.blue.1,
            Tile::Door {
                color: DoorColor::Blue,
                open: false,
            },
        );
        for k in 0..self.spec.agents {
            let (x, y) = g
                .random_cell(rng, |_, _, t| t == Tile::Floor)
                .expect("the room has more cells than agents");
            g.place_agent(k, x, y);
        }
        self.steps = 0;
    }

    fn step(&mut self, actions: &[u8], rng: &mut EnvRng, rewards: &mut [f32]) -> StepResult {
        let n = self.spec.agents;
        self.steps += 1;
        shuffle(&mut self.order, rng);
        let mut outcome = None;
        for i in 0..n {
            let k = self.order[i];
            let a = action_of(actions, k, self.spec.actions);
            if a == TOGGLE {
                outcome = self.toggle(k);
                if outcome.is_some() {
                    break;
                }
            } else {
                self.grid.try_move(k, Move::from_action(a));
            }
        }
        let r = match outcome {
            Some(Outcome::Success) => 1.0 - 0.9 * self.steps as f32 / self.spec.max_steps as f32,
            _ => 0.0,
        };
        for x in rewards.iter_mut().take(n) {
            *x = r;
        }
        StepResult::new(
            outcome.is_some(),
            matches!(outcome, Some(Outcome::Success)),
            self.steps >= self.spec.max_steps,
        )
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

    /// `red_open`: whether the red door is open (1) or closed (0).
    fn truth(&self, _agent: usize) -> Vec<(&'static str, i64)> {
        vec![("red_open", self.is_open(self.red) as i64)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::grid::ch;
    use crate::envs::test_util::{cell, hidden, obs, rng};
    use crate::envs::EnvName;

    fn cfg() -> EnvConfig {
        EnvConfig::new(EnvName::RedBlueDoors, None).unwrap()
    }

    const R: u8 = 1;
    const L: u8 = 3;

    /// An env with agent 0 next to the red door and agent 1 next to the blue one.
    fn at_doors() -> RedBlueDoors {
        let mut e = RedBlueDoors::new(&cfg());
        let (red, blue) = (e.red, e.blue);
        e.grid.clear_agents();
        e.grid.place_agent(0, red.0 + 1, red.1);
        e.grid.place_agent(1, blue.0 - 1, blue.1);
        e
    }

    #[test]
    fn layout_doors_and_random_starts() {
        let mut e = RedBlueDoors::new(&cfg());
        let mut r = rng(2);
        let mut heights = std::collections::HashSet::new();
        let mut starts = std::collections::HashSet::new();
        for _ in 0..200 {
            e.reset(&mut r);
            let s = SIZE as i32;
            assert_eq!(e.red.0, 0);
            assert_eq!(e.blue.0, s - 1);
            assert!((1..s - 1).contains(&e.red.1) && (1..s - 1).contains(&e.blue.1));
            heights.insert((e.red.1, e.blue.1));
            let text = e.render();
            assert_eq!(text.matches('R').count(), 1);
            assert_eq!(text.matches('B').count(), 1);
            assert_eq!(text.matches('#').count(), 4 * (SIZE - 1) - 2);
            let (p0, p1) = (e.grid.agent_pos(0), e.grid.agent_pos(1));
            assert_ne!(p0, p1);
            for (x, y) in [p0, p1] {
                assert!((1..s - 1).contains(&x) && (1..s - 1).contains(&y));
            }
            starts.insert((p0, p1));
            assert!(!e.is_open(e.red) && !e.is_open(e.blue));
        }
        assert!(heights.len() > 30);
        assert!(starts.len() > 150);
    }

    #[test]
    fn red_then_blue_succeeds_with_the_time_discounted_reward() {
        let mut e = at_doors();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let res = e.step(&[TOGGLE, 0], &mut r, &mut rew);
        assert!(!res.done);
        assert!(e.is_open(e.red));
        assert_eq!(rew, [0.0, 0.0]);
        e.step(&[0, 0], &mut r, &mut rew);
        let res = e.step(&[0, TOGGLE], &mut r, &mut rew);
        assert_eq!(res, StepResult::terminated(true));
        let want = 1.0 - 0.9 * 3.0 / 512.0;
        assert_eq!(rew, [want, want]);
    }

    #[test]
    fn blue_first_fails_with_zero() {
        let mut e = at_doors();
        let mut r = rng(0);
        let mut rew = [1.0f32; 2];
        let res = e.step(&[0, TOGGLE], &mut r, &mut rew);
        assert_eq!(res, StepResult::terminated(false));
        assert_eq!(rew, [0.0, 0.0]);
    }

    #[test]
    fn red_closed_again_then_blue_fails() {
        let mut e = at_doors();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        e.step(&[TOGGLE, 0], &mut r, &mut rew);
        e.step(&[TOGGLE, 0], &mut r, &mut rew);
        assert!(!e.is_open(e.red));
        let res = e.step(&[0, TOGGLE], &mut r, &mut rew);
        assert_eq!(res, StepResult::terminated(false));
    }

    #[test]
    fn both_toggling_in_one_step_follows_the_turn_order() {
        let mut outcomes = [0; 2];
        for seed in 0..64 {
            let mut e = at_doors();
            let mut r = rng(seed);
            let mut rew = [0.0f32; 2];
            let res = e.step(&[TOGGLE, TOGGLE], &mut r, &mut rew);
            assert!(res.done);
            outcomes[res.success as usize] += 1;
        }
        assert!(outcomes[0] > 0 && outcomes[1] > 0, "{outcomes:?}");
    }

    #[test]
    fn open_doors_can_be_walked_into_and_seen_through() {
        let mut e = at_doors();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let red = e.red;
        let o = obs(&e, 0);
        assert_eq!(cell(&o, 5, -1, 0, ch::DOOR_CLOSED), 1);
        assert_eq!(cell(&o, 5, -1, 0, ch::RED), 1);
        assert!(!e.step(&[L, 0], &mut r, &mut rew).done);
        assert_eq!(
            e.grid.agent_pos(0),
            (red.0 + 1, red.1),
            "closed door blocks"
        );
        e.step(&[TOGGLE, 0], &mut r, &mut rew);
        e.step(&[L, 0], &mut r, &mut rew);
        assert_eq!(e.grid.agent_pos(0), red, "standing in the open door");
        let o = obs(&e, 0);
        assert_eq!(cell(&o, 5, 0, 0, ch::DOOR_OPEN), 1);
        assert_eq!(cell(&o, 5, 0, 0, ch::SELF), 1);
        // Outside the map, next to the doorway: a wall.
        assert_eq!(cell(&o, 5, -1, 0, ch::WALL), 1);
        assert!(hidden(&o, 5, -2, 0));
        e.step(&[R, 0], &mut r, &mut rew);
        assert_eq!(e.grid.agent_pos(0), (red.0 + 1, red.1));
    }

    #[test]
    fn an_open_door_with_an_agent_in_it_does_not_close() {
        let mut e = at_doors();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let red = e.red;
        e.step(&[TOGGLE, 0], &mut r, &mut rew);
        e.step(&[L, 0], &mut r, &mut rew);
        // Agent 0 stands in the doorway; agent 1 tries to close the door on it.
        e.grid.place_agent(1, red.0 + 1, red.1);
        e.step(&[0, TOGGLE], &mut r, &mut rew);
        assert!(e.is_open(red));
    }

    #[test]
    fn closed_doors_hide_the_room_behind_a_door_from_outside() {
        // See-through off: an agent next to a closed door sees the door, not beyond.
        let e = at_doors();
        let o = obs(&e, 1);
        assert_eq!(cell(&o, 5, 1, 0, ch::DOOR_CLOSED), 1);
        assert_eq!(cell(&o, 5, 1, 0, ch::BLUE), 1);
        assert!(hidden(&o, 5, 2, 0));
    }

    #[test]
    fn episode_ends_at_max_steps() {
        let cfg = EnvConfig {
            max_steps: Some(20),
            ..cfg()
        };
        let mut e = RedBlueDoors::new(&cfg);
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        for i in 1..=20 {
            let res = e.step(&[0, 0], &mut r, &mut rew);
            assert_eq!(res.done, i == 20);
            assert!(!res.success);
        }
    }

    #[test]
    fn invalid_actions_are_noops() {
        let mut e = at_doors();
        let before = e.render();
        let mut r = rng(0);
        let mut rew = [0.0f32; 2];
        let res = e.step(&[6, 255], &mut r, &mut rew);
        assert!(!res.done);
        assert_eq!(e.render(), before);
    }
}

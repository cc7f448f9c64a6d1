//! The gridworld engine shared by every environment.
//!
//! A [`Grid`] holds one [`Tile`] per cell (walls, floor, doors, goals, food), at most one
//! agent per cell, and the agents' positions. Agents move one cell per step
//! ([`Move`]); environments resolve their agents' actions one agent at a time in a
//! random order ([`shuffle`]), so an agent moving into a cell that is occupied at its
//! turn stays where it is.
//!
//! Observations ([`Grid::observe`]) are a `view` × `view` square centred on the agent,
//! never rotated, row-major from the top-left cell: cell `(row, col)` covers map cell
//! `(x + col - r, y + row - r)` with `r = view / 2`, and its channels are
//! `out[(row * view + col) * CHANNELS + c]` for `c` in [`ch`]. A cell is visible when the
//! straight segment from the agent's cell centre to the cell's centre crosses the
//! interior of no opaque cell (a wall or a closed door); a hidden cell is all zeros.
//! The cells each segment crosses are computed once per grid ([`line_cells`]), so an
//! observation costs a few table look-ups per cell. Cells outside the map read as walls
//! (the map is stored with a wall margin as wide as the view radius, so no look-up is
//! bounds-checked against the map edges).

use rand::Rng;

use super::EnvRng;

/// Number of observation channels per view cell.
pub const CHANNELS: usize = 11;

/// The observation channels of one view cell (indices into its `CHANNELS` values).
pub mod ch {
    use super::CHANNELS;
    /// A wall, or a cell outside the map.
    pub const WALL: usize = 0;
    /// Walkable ground: floor and goal tiles.
    pub const FLOOR: usize = 1;
    /// A goal tile of the observing agent.
    pub const OWN_GOAL: usize = 2;
    /// A goal tile of some other agent (set together with `OWN_GOAL` on shared goals).
    pub const OTHER_GOAL: usize = 3;
    /// The observing agent itself (always the centre cell).
    pub const SELF: usize = 4;
    /// Another agent.
    pub const AGENT: usize = 5;
    /// A closed door (opaque, not walkable).
    pub const DOOR_CLOSED: usize = 6;
    /// An open door (transparent, walkable).
    pub const DOOR_OPEN: usize = 7;
    /// The door is red.
    pub const RED: usize = 8;
    /// The door is blue.
    pub const BLUE: usize = 9;
    /// A food item (not walkable).
    pub const FOOD: usize = 10;
    /// Channel names, by index.
    pub const NAMES: [&str; CHANNELS] = [
        "wall",
        "floor",
        "own_goal",
        "other_goal",
        "self",
        "agent",
        "door_closed",
        "door_open",
        "red",
        "blue",
        "food",
    ];
}

/// The colour of a door.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DoorColor {
    /// Red.
    Red,
    /// Blue.
    Blue,
}

/// What lies on one cell (agents are kept apart, see [`Grid::agent_at`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tile {
    /// Opaque and not walkable.
    Wall,
    /// Empty ground.
    Floor,
    /// A goal tile; bit `k` of the mask is set when it is a goal of agent `k`.
    Goal(u8),
    /// A door: opaque and blocking while closed, transparent and walkable while open.
    Door {
        /// Its colour.
        color: DoorColor,
        /// Whether it is open.
        open: bool,
    },
    /// A food item of the given level; not walkable, not opaque.
    Food(u8),
}

impl Tile {
    /// Whether the tile blocks the line of sight.
    #[inline]
    pub fn is_opaque(self) -> bool {
        matches!(self, Tile::Wall | Tile::Door { open: false, .. })
    }

    /// Whether an agent may stand on the tile.
    #[inline]
    pub fn is_walkable(self) -> bool {
        matches!(
            self,
            Tile::Floor | Tile::Goal(_) | Tile::Door { open: true, .. }
        )
    }

    /// The character of the tile in renders: `#` wall, `.` floor, `G` goal, `R`/`B`
    /// closed red/blue door, `r`/`b` open ones, `F` food. Agents are drawn as digits.
    pub fn glyph(self) -> char {
        match self {
            Tile::Wall => '#',
            Tile::Floor => '.',
            Tile::Goal(_) => 'G',
            Tile::Door {
                color: DoorColor::Red,
                open: false,
            } => 'R',
            Tile::Door {
                color: DoorColor::Red,
                open: true,
            } => 'r',
            Tile::Door {
                color: DoorColor::Blue,
                open: false,
            } => 'B',
            Tile::Door {
                color: DoorColor::Blue,
                open: true,
            } => 'b',
            Tile::Food(_) => 'F',
        }
    }

    /// Sets this tile's channels (for an observer whose goal bit is `own_bit`).
    #[inline]
    fn encode(self, own_bit: u8, cell: &mut [u8]) {
        match self {
            Tile::Wall => cell[ch::WALL] = 1,
            Tile::Floor => cell[ch::FLOOR] = 1,
            Tile::Goal(mask) => {
                cell[ch::FLOOR] = 1;
                if mask & own_bit != 0 {
                    cell[ch::OWN_GOAL] = 1;
                }
                if mask & !own_bit != 0 {
                    cell[ch::OTHER_GOAL] = 1;
                }
            }
            Tile::Door { color, open } => {
                cell[if open { ch::DOOR_OPEN } else { ch::DOOR_CLOSED }] = 1;
                cell[match color {
                    DoorColor::Red => ch::RED,
                    DoorColor::Blue => ch::BLUE,
                }] = 1;
            }
            Tile::Food(_) => cell[ch::FOOD] = 1,
        }
    }
}

/// One step of one agent on the grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Move {
    /// Stay in place.
    Stay,
    /// x + 1.
    Right,
    /// y + 1.
    Down,
    /// x − 1.
    Left,
    /// y − 1.
    Up,
}

impl Move {
    /// The move of action values 0..=4 of the move environments (stay, right, down,
    /// left, up); anything else stays.
    #[inline]
    pub fn from_action(a: u8) -> Move {
        match a {
            1 => Move::Right,
            2 => Move::Down,
            3 => Move::Left,
            4 => Move::Up,
            _ => Move::Stay,
        }
    }

    /// The (dx, dy) of the move; y grows downwards.
    #[inline]
    pub fn delta(self) -> (i32, i32) {
        match self {
            Move::Stay => (0, 0),
            Move::Right => (1, 0),
            Move::Down => (0, 1),
            Move::Left => (-1, 0),
            Move::Up => (0, -1),
        }
    }
}

/// The four neighbours' offsets (right, down, left, up).
pub const NEIGHBOURS: [(i32, i32); 4] = [(1, 0), (0, 1), (-1, 0), (0, -1)];

/// Shuffles `order` in place (Fisher–Yates), the random turn order of one step.
#[inline]
pub fn shuffle(order: &mut [usize], rng: &mut EnvRng) {
    for i in (1..order.len()).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
}

/// The cells, other than both ends, whose interior the segment from the centre of
/// cell (0, 0) to the centre of cell (dx, dy) crosses. A segment through a grid corner
/// touches the two cells beside the corner only at that point and does not count them;
/// a segment along a cell border counts the cells on both sides.
pub fn line_cells(dx: i32, dy: i32) -> Vec<(i32, i32)> {
    const EPS: f64 = 1e-9;
    // The open parameter interval in which the segment is strictly inside column/row i.
    fn interval(d: i32, i: i32) -> (f64, f64) {
        if d == 0 {
            if i == 0 {
                (f64::NEG_INFINITY, f64::INFINITY)
            } else {
                (1.0, 0.0)
            }
        } else {
            let a = (i as f64 - 0.5) / d as f64;
            let b = (i as f64 + 0.5) / d as f64;
            (a.min(b), a.max(b))
        }
    }
    let mut cells = Vec::new();
    for j in dy.min(0)..=dy.max(0) {
        for i in dx.min(0)..=dx.max(0) {
            if (i, j) == (0, 0) || (i, j) == (dx, dy) {
                continue;
            }
            let (xa, xb) = interval(dx, i);
            let (ya, yb) = interval(dy, j);
            let lo = xa.max(ya).max(0.0);
            let hi = xb.min(yb).min(1.0);
            if hi - lo > EPS {
                cells.push((i, j));
            }
        }
    }
    cells
}

/// The precomputed view geometry of one grid: per view cell, the padded-index offset of
/// the cell and the offsets of the cells its line of sight crosses.
#[derive(Clone, Debug)]
struct View {
    side: usize,
    see_through: bool,
    targets: Vec<isize>,
    ranges: Vec<(usize, usize)>,
    between: Vec<isize>,
}

impl View {
    fn new(side: usize, see_through: bool, stride: usize) -> View {
        let r = (side / 2) as i32;
        let off = |dx: i32, dy: i32| dy as isize * stride as isize + dx as isize;
        let mut targets = Vec::with_capacity(side * side);
        let mut ranges = Vec::with_capacity(side * side);
        let mut between = Vec::new();
        for dy in -r..=r {
            for dx in -r..=r {
                targets.push(off(dx, dy));
                let start = between.len();
                between.extend(line_cells(dx, dy).into_iter().map(|(i, j)| off(i, j)));
                ranges.push((start, between.len()));
            }
        }
        View {
            side,
            see_through,
            targets,
            ranges,
            between,
        }
    }
}

/// A rectangular map of tiles with agents on it; see the module documentation.
#[derive(Clone, Debug)]
pub struct Grid {
    width: i32,
    height: i32,
    pad: i32,
    stride: usize,
    tiles: Vec<Tile>,
    /// Per padded cell: 0, or the index + 1 of the agent on it.
    occ: Vec<u8>,
    agents: Vec<(i32, i32)>,
    view: View,
}

impl Grid {
    /// A `width` × `height` map of floor with room for `agents` agents (not yet placed:
    /// place every agent with [`Grid::place_agent`] before observing), seen through a
    /// `view` × `view` window (odd, at least 3).
    pub fn new(width: usize, height: usize, agents: usize, view: usize, see_through: bool) -> Grid {
        debug_assert!(view % 2 == 1 && view >= 3);
        // An agent on a cell is its index + 1 in one byte.
        debug_assert!(agents < 255);
        let pad = (view / 2) as i32;
        let stride = width + 2 * pad as usize;
        let rows = height + 2 * pad as usize;
        let mut g = Grid {
            width: width as i32,
            height: height as i32,
            pad,
            stride,
            tiles: vec![Tile::Wall; stride * rows],
            occ: vec![0; stride * rows],
            agents: vec![(0, 0); agents],
            view: View::new(view, see_through, stride),
        };
        g.fill(Tile::Floor);
        g
    }

    /// Map width in cells.
    pub fn width(&self) -> i32 {
        self.width
    }

    /// Map height in cells.
    pub fn height(&self) -> i32 {
        self.height
    }

    /// Number of agents.
    pub fn agents(&self) -> usize {
        self.agents.len()
    }

    /// Side of the view window.
    pub fn view_side(&self) -> usize {
        self.view.side
    }

    /// Whether (x, y) lies on the map.
    #[inline]
    pub fn in_map(&self, x: i32, y: i32) -> bool {
        x >= 0 && y >= 0 && x < self.width && y < self.height
    }

    /// The padded index of (x, y); valid for cells up to the view radius off the map.
    #[inline]
    fn idx(&self, x: i32, y: i32) -> usize {
        debug_assert!(x >= -self.pad && y >= -self.pad);
        debug_assert!(x < self.width + self.pad && y < self.height + self.pad);
        (y + self.pad) as usize * self.stride + (x + self.pad) as usize
    }

    /// The tile at (x, y); [`Tile::Wall`] off the map.
    #[inline]
    pub fn tile(&self, x: i32, y: i32) -> Tile {
        if self.in_map(x, y) {
            self.tiles[self.idx(x, y)]
        } else {
            Tile::Wall
        }
    }

    /// Sets the tile at (x, y) (ignored off the map).
    #[inline]
    pub fn set_tile(&mut self, x: i32, y: i32, t: Tile) {
        if self.in_map(x, y) {
            let i = self.idx(x, y);
            self.tiles[i] = t;
        }
    }

    /// Sets every map cell to `t` and removes every agent from the map.
    pub fn fill(&mut self, t: Tile) {
        for y in 0..self.height {
            for x in 0..self.width {
                self.set_tile(x, y, t);
            }
        }
        self.occ.fill(0);
    }

    /// Walls on the outer ring of the map.
    pub fn wall_border(&mut self) {
        for x in 0..self.width {
            self.set_tile(x, 0, Tile::Wall);
            self.set_tile(x, self.height - 1, Tile::Wall);
        }
        for y in 0..self.height {
            self.set_tile(0, y, Tile::Wall);
            self.set_tile(self.width - 1, y, Tile::Wall);
        }
    }

    /// Removes every agent from the map (tiles stay).
    pub fn clear_agents(&mut self) {
        self.occ.fill(0);
    }

    /// Puts agent `k` on (x, y), which must be on the map and free of agents; removes it
    /// from where it was if it was on this cell's occupancy map.
    pub fn place_agent(&mut self, k: usize, x: i32, y: i32) {
        debug_assert!(self.in_map(x, y));
        let old = self.agents[k];
        let old_i = self.idx(old.0, old.1);
        if self.occ[old_i] == k as u8 + 1 {
            self.occ[old_i] = 0;
        }
        let i = self.idx(x, y);
        debug_assert!(self.occ[i] == 0, "cell ({x}, {y}) is occupied");
        self.occ[i] = k as u8 + 1;
        self.agents[k] = (x, y);
    }

    /// The position of agent `k`.
    #[inline]
    pub fn agent_pos(&self, k: usize) -> (i32, i32) {
        self.agents[k]
    }

    /// The agent on (x, y), if any.
    #[inline]
    pub fn agent_at(&self, x: i32, y: i32) -> Option<usize> {
        if !self.in_map(x, y) {
            return None;
        }
        match self.occ[self.idx(x, y)] {
            0 => None,
            k => Some(k as usize - 1),
        }
    }

    /// Moves agent `k` one cell if the target is walkable and free; returns whether it
    /// moved.
    #[inline]
    pub fn try_move(&mut self, k: usize, mv: Move) -> bool {
        let (dx, dy) = mv.delta();
        if (dx, dy) == (0, 0) {
            return false;
        }
        let (x, y) = self.agents[k];
        let (nx, ny) = (x + dx, y + dy);
        let to = self.idx(nx, ny);
        if !self.tiles[to].is_walkable() || self.occ[to] != 0 {
            return false;
        }
        let from = self.idx(x, y);
        self.occ[from] = 0;
        self.occ[to] = k as u8 + 1;
        self.agents[k] = (nx, ny);
        true
    }

    /// A uniformly random map cell for which `ok(x, y, tile)` holds and no agent stands,
    /// or `None` when there is none.
    pub fn random_cell(
        &self,
        rng: &mut EnvRng,
        ok: impl Fn(i32, i32, Tile) -> bool,
    ) -> Option<(i32, i32)> {
        let fits = |x: i32, y: i32| self.agent_at(x, y).is_none() && ok(x, y, self.tile(x, y));
        let mut count = 0usize;
        for y in 0..self.height {
            for x in 0..self.width {
                count += fits(x, y) as usize;
            }
        }
        if count == 0 {
            return None;
        }
        let mut pick = rng.random_range(0..count);
        for y in 0..self.height {
            for x in 0..self.width {
                if fits(x, y) {
                    if pick == 0 {
                        return Some((x, y));
                    }
                    pick -= 1;
                }
            }
        }
        None
    }

    /// Whether agent `k` sees the cell at offset (dx, dy) from itself (within the view).
    pub fn visible(&self, k: usize, dx: i32, dy: i32) -> bool {
        let r = self.pad;
        if dx.abs() > r || dy.abs() > r {
            return false;
        }
        let (x, y) = self.agents[k];
        let o = (dy + r) as usize * self.view.side + (dx + r) as usize;
        self.view.see_through || self.clear_line(self.idx(x, y) as isize, o)
    }

    /// Whether no opaque cell lies between the agent at padded index `base` and view
    /// cell `o`.
    #[inline]
    fn clear_line(&self, base: isize, o: usize) -> bool {
        let (s, e) = self.view.ranges[o];
        self.view.between[s..e]
            .iter()
            .all(|&d| !self.tiles[(base + d) as usize].is_opaque())
    }

    /// Writes agent `k`'s observation (`view * view * CHANNELS` values) into `out`.
    pub fn observe(&self, k: usize, out: &mut [u8]) {
        let n = self.view.side * self.view.side;
        let out = &mut out[..n * CHANNELS];
        out.fill(0);
        let (x, y) = self.agents[k];
        let base = self.idx(x, y) as isize;
        let me = k as u8 + 1;
        // Goal masks name agents 0..8 (the envs with goals have at most 4); no bit beyond.
        let own_bit = 1u8.checked_shl(k as u32).unwrap_or(0);
        for (o, cell) in out.chunks_exact_mut(CHANNELS).enumerate() {
            if !self.view.see_through && !self.clear_line(base, o) {
                continue;
            }
            let t = (base + self.view.targets[o]) as usize;
            self.tiles[t].encode(own_bit, cell);
            match self.occ[t] {
                0 => {}
                a if a == me => cell[ch::SELF] = 1,
                _ => cell[ch::AGENT] = 1,
            }
        }
    }

    /// The glyph of the cell at padded index `i`: the agent's digit, else the tile's.
    fn glyph_at(&self, i: usize) -> char {
        match self.occ[i] {
            0 => self.tiles[i].glyph(),
            a => char::from_digit((a - 1) as u32, 10).unwrap_or('A'),
        }
    }

    /// The map as text: one line per row, one character per cell (see
    /// [`Tile::glyph`]), agents as their index digit.
    pub fn render(&self) -> String {
        let mut s = String::with_capacity(((self.width + 1) * self.height) as usize);
        for y in 0..self.height {
            for x in 0..self.width {
                s.push(self.glyph_at(self.idx(x, y)));
            }
            s.push('\n');
        }
        s
    }

    /// Agent `k`'s view as text, like [`Grid::render`], hidden cells as `?`.
    pub fn render_view(&self, k: usize) -> String {
        let r = self.pad;
        let (x, y) = self.agents[k];
        let mut s = String::with_capacity(self.view.side * (self.view.side + 1));
        for dy in -r..=r {
            for dx in -r..=r {
                if self.visible(k, dx, dy) {
                    s.push(self.glyph_at(self.idx(x + dx, y + dy)));
                } else {
                    s.push('?');
                }
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::test_util::{cell, hidden, rng};

    #[test]
    fn line_cells_of_straight_diagonal_and_knight_lines() {
        assert_eq!(line_cells(0, 0), vec![]);
        assert_eq!(line_cells(1, 0), vec![]);
        assert_eq!(line_cells(1, 1), vec![]);
        assert_eq!(line_cells(2, 0), vec![(1, 0)]);
        assert_eq!(line_cells(0, -2), vec![(0, -1)]);
        assert_eq!(line_cells(2, 2), vec![(1, 1)]);
        // Along the border between two cells: both count.
        assert_eq!(line_cells(2, 1), vec![(1, 0), (1, 1)]);
        assert_eq!(line_cells(-1, 2), vec![(-1, 1), (0, 1)]);
        let mut l = line_cells(1, -2);
        l.sort();
        assert_eq!(l, vec![(0, -1), (1, -1)]);
    }

    /// A 7×7 room with a one-cell wall stub right of agent 0 and agent 1 behind it:
    ///
    /// ```text
    /// #######
    /// #.....#
    /// #.....#
    /// #..0#1#
    /// #.....#
    /// #.....#
    /// #######
    /// ```
    #[test]
    fn walls_hide_what_is_behind_them() {
        let mut g = Grid::new(7, 7, 2, 5, false);
        g.wall_border();
        g.set_tile(4, 3, Tile::Wall);
        g.place_agent(0, 3, 3);
        g.place_agent(1, 5, 3);
        let mut o = vec![0u8; 25 * CHANNELS];
        g.observe(0, &mut o);
        // The wall itself is visible, the agent behind it is not.
        assert_eq!(cell(&o, 5, 1, 0, ch::WALL), 1);
        assert!(hidden(&o, 5, 2, 0));
        // (5,2) and (5,4): their lines run along the stub's edge, which hides them;
        // (5,1) and (5,5) are seen past its corners.
        assert!(hidden(&o, 5, 2, -1));
        assert!(hidden(&o, 5, 2, 1));
        assert_eq!(cell(&o, 5, 2, -2, ch::FLOOR), 1);
        assert_eq!(cell(&o, 5, 2, 2, ch::FLOOR), 1);
        // Self in the centre, on floor; nothing else is marked there.
        assert_eq!(cell(&o, 5, 0, 0, ch::SELF), 1);
        assert_eq!(cell(&o, 5, 0, 0, ch::FLOOR), 1);
        assert_eq!(
            o[12 * CHANNELS..13 * CHANNELS]
                .iter()
                .map(|&v| v as u32)
                .sum::<u32>(),
            2
        );
        assert_eq!(g.render_view(0), ".....\n....?\n..0#?\n....?\n.....\n");
        // Without the wall agent 1 is seen, as another agent.
        g.set_tile(4, 3, Tile::Floor);
        g.observe(0, &mut o);
        assert_eq!(cell(&o, 5, 2, 0, ch::AGENT), 1);
        assert_eq!(cell(&o, 5, 2, 0, ch::SELF), 0);
        // Agent 1 sees agent 0 as another agent, itself as self, the border as wall.
        g.observe(1, &mut o);
        assert_eq!(cell(&o, 5, -2, 0, ch::AGENT), 1);
        assert_eq!(cell(&o, 5, 0, 0, ch::SELF), 1);
        assert_eq!(cell(&o, 5, 1, 0, ch::WALL), 1);
        assert!(hidden(&o, 5, 2, 0), "outside, behind the border wall");
    }

    #[test]
    fn closed_doors_hide_open_doors_do_not() {
        let mut g = Grid::new(5, 1, 1, 5, false);
        g.place_agent(0, 0, 0);
        g.set_tile(
            1,
            0,
            Tile::Door {
                color: DoorColor::Red,
                open: false,
            },
        );
        let mut o = vec![0u8; 25 * CHANNELS];
        g.observe(0, &mut o);
        assert_eq!(cell(&o, 5, 1, 0, ch::DOOR_CLOSED), 1);
        assert_eq!(cell(&o, 5, 1, 0, ch::RED), 1);
        assert!(hidden(&o, 5, 2, 0));
        g.set_tile(
            1,
            0,
            Tile::Door {
                color: DoorColor::Red,
                open: true,
            },
        );
        g.observe(0, &mut o);
        assert_eq!(cell(&o, 5, 1, 0, ch::DOOR_OPEN), 1);
        assert_eq!(cell(&o, 5, 1, 0, ch::DOOR_CLOSED), 0);
        assert_eq!(cell(&o, 5, 2, 0, ch::FLOOR), 1);
    }

    #[test]
    fn cells_outside_the_map_read_as_wall() {
        // A 1×1 map: everything around the agent is outside. Adjacent outside cells are
        // visible walls; with line of sight the ones behind them are hidden.
        let mut g = Grid::new(1, 1, 1, 5, false);
        g.place_agent(0, 0, 0);
        let mut o = vec![0u8; 25 * CHANNELS];
        g.observe(0, &mut o);
        for (dx, dy) in NEIGHBOURS.iter().copied().chain([(1, 1), (-1, -1)]) {
            assert_eq!(cell(&o, 5, dx, dy, ch::WALL), 1, "({dx},{dy})");
        }
        assert!(hidden(&o, 5, 2, 0));
        assert_eq!(g.tile(-1, 0), Tile::Wall);
        assert_eq!(g.tile(0, 7), Tile::Wall);
        let mut g = Grid::new(1, 1, 1, 5, true);
        g.place_agent(0, 0, 0);
        g.observe(0, &mut o);
        for dy in -2..=2 {
            for dx in -2..=2 {
                let want = if (dx, dy) == (0, 0) { 0 } else { 1 };
                assert_eq!(cell(&o, 5, dx, dy, ch::WALL), want, "({dx},{dy})");
            }
        }
    }

    #[test]
    fn goals_encode_own_and_other() {
        let mut g = Grid::new(3, 1, 2, 3, false);
        g.set_tile(0, 0, Tile::Goal(0b01));
        g.set_tile(2, 0, Tile::Goal(0b11));
        g.place_agent(1, 1, 0);
        g.place_agent(0, 0, 0);
        let mut o = vec![0u8; 9 * CHANNELS];
        g.observe(1, &mut o);
        assert_eq!(cell(&o, 3, -1, 0, ch::OTHER_GOAL), 1);
        assert_eq!(cell(&o, 3, -1, 0, ch::OWN_GOAL), 0);
        assert_eq!(cell(&o, 3, -1, 0, ch::AGENT), 1);
        assert_eq!(cell(&o, 3, 1, 0, ch::OWN_GOAL), 1);
        assert_eq!(cell(&o, 3, 1, 0, ch::OTHER_GOAL), 1);
        g.observe(0, &mut o);
        assert_eq!(cell(&o, 3, 0, 0, ch::OWN_GOAL), 1);
        assert_eq!(cell(&o, 3, 0, 0, ch::SELF), 1);
        assert_eq!(g.render(), "01G\n");
    }

    #[test]
    fn one_agent_per_cell_and_no_walking_into_walls() {
        let mut g = Grid::new(3, 1, 2, 3, false);
        g.place_agent(0, 0, 0);
        g.place_agent(1, 2, 0);
        assert!(g.try_move(0, Move::Right));
        assert!(!g.try_move(1, Move::Left), "cell taken by agent 0");
        assert_eq!(g.agent_pos(1), (2, 0));
        assert!(!g.try_move(1, Move::Right), "off the map");
        assert!(!g.try_move(0, Move::Up));
        assert_eq!(g.agent_at(1, 0), Some(0));
        assert_eq!(g.agent_at(0, 0), None);
        g.set_tile(0, 0, Tile::Wall);
        assert!(!g.try_move(0, Move::Left));
        assert_eq!(g.render(), "#01\n");
    }

    #[test]
    fn shuffle_is_a_permutation_and_varies() {
        let mut r = rng(1);
        let mut seen = std::collections::HashSet::new();
        for _ in 0..200 {
            let mut o = [0, 1, 2, 3];
            shuffle(&mut o, &mut r);
            let mut s = o;
            s.sort();
            assert_eq!(s, [0, 1, 2, 3]);
            seen.insert(o);
        }
        assert_eq!(seen.len(), 24);
    }

    #[test]
    fn random_cell_respects_the_filter() {
        let mut g = Grid::new(4, 4, 1, 3, false);
        g.wall_border();
        g.place_agent(0, 1, 1);
        let mut r = rng(3);
        for _ in 0..100 {
            let (x, y) = g.random_cell(&mut r, |_, _, t| t == Tile::Floor).unwrap();
            assert_eq!(g.tile(x, y), Tile::Floor);
            assert_ne!((x, y), (1, 1));
        }
        assert_eq!(g.random_cell(&mut r, |_, _, t| t == Tile::Goal(1)), None);
    }
}

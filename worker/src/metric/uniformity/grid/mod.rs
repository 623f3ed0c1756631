//! All nearest neighbours in the plane with a grid of square cells whose
//! size is chosen from the data.
//!
//! A grid sized for uniform density (about one point per cell) is the
//! textbook answer and the wrong one here: attractors are fractal and
//! curve-like, so most cells of such a grid are empty while the occupied
//! ones are crowded, and periodic orbits pile 10^5 copies of a point into
//! one cell. The grid is therefore built in three steps.
//!
//! 1. **Quantise and sort once.** Every point gets integer cell coordinates
//!    at the finest level (cells of side `rho / 2` when that fits in 32 bits
//!    per axis, so two points sharing a finest cell are closer than the
//!    resolution) and is sorted by the Morton key of those coordinates with
//!    a radix sort. In Morton order every cell of every coarser level
//!    (side doubled per level) is a contiguous run.
//! 2. **Measure every level in one pass and pick one.** From the split
//!    level of consecutive keys (the finest level at which they share a
//!    cell) come, for all 33 levels at once: the number of occupied cells,
//!    the number of point pairs sharing a cell (a monotonic-stack count of
//!    subarray maxima), and at which level each isolated point first gets a
//!    cell-mate. A cost model turns these into the time for cell overhead,
//!    distance evaluations and outward searches at each level, and the
//!    cheapest level wins; if even that is dearer than a k-d tree, the k-d
//!    tree is used instead.
//! 3. **Search per cell, not per point.** The occupied cells of the chosen
//!    level are laid out row by row and their points copied into that order
//!    (structure of arrays), so the 3x3 block around a cell is three
//!    contiguous runs of points, found by three pointers that only move
//!    forward. Each point takes the minimum over the block; if that is not
//!    closer than the edge of the block, the cell's unfinished points search
//!    outward together, row by row (empty rows cost nothing, each row is
//!    scanned outward from the cell's column), until the guaranteed
//!    distance of the next row or cell exceeds the best found.
//!
//! Points that share a finest cell with another point are *coincident*:
//! their M is 0 by the resolution rule, so they are never queried and only
//! serve as candidates for other points. A period-2 orbit of 10^6 points
//! thus costs a sort and one pass. Distances are computed from the
//! untouched coordinates in the same order as the brute-force oracle, so the
//! results agree bit for bit; the integer grid only decides which pairs are
//! looked at, and every geometric bound built from it is widened by a few
//! rounding units.

use super::Bounds;
use super::radix::{self, Keyed};
use super::{Nearest, kdtree};

mod census;
use census::{Census, compact, interleave};

/// Levels `0..=32`: level `j` has cells of `2^j` finest cells per side;
/// level 32 is one cell holding everything.
const LEVELS: usize = 33;

/// Cost-model constants, in nanoseconds on the reference machine (fitted
/// to measured times; see `docs/BENCHMARKS.md`). Only their ratios matter
/// for the choice of level; the absolute values matter for the choice
/// between the grid and the k-d tree.
mod cost {
    /// Per point, whatever the level: keys, sort, census, layout, sum.
    pub(super) const PER_POINT: f64 = 95.0;
    /// Per occupied cell: finding its block, laying out its points.
    pub(super) const PER_CELL: f64 = 80.0;
    /// Per pair of the estimate `Census::level_cost` makes; most of them are
    /// pruned by the cell-side test, hence the small value.
    pub(super) const PER_PAIR: f64 = 0.07;
    /// Per row visited by an outward search.
    pub(super) const PER_ROW: f64 = 45.0;
    /// Per point and binary digit of the point count, for the k-d tree.
    pub(super) const KD_PER_POINT_LOG: f64 = 26.0;
}

/// What the search did; read by the unit tests that check the planner.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Report {
    /// The level searched, or `None` when the k-d tree was used.
    pub(super) level: Option<u32>,
    /// Points found coincident from the finest cells alone.
    pub(super) coincident: usize,
    /// Points that searched beyond their 3x3 block.
    pub(super) outward: usize,
}

/// Squared distance from every point to its nearest neighbour. `coords`
/// holds at least two points as `x, y` pairs, within `bounds`. A distance
/// below `rho` may be reported as 0. With `fallback`, the k-d tree is used
/// when the cost model prefers it. Without `with_order` the distances come
/// in an unspecified order (enough for sums), which saves carrying the
/// points' indices through the sort.
pub(super) fn nearest_squared(
    coords: &[f64],
    bounds: &Bounds,
    rho: f64,
    fallback: bool,
    with_order: bool,
) -> (Nearest, Report) {
    if with_order {
        search_with::<Indexed>(coords, bounds, rho, fallback)
    } else {
        search_with::<Bare>(coords, bounds, rho, fallback)
    }
}

fn search_with<R: Located>(
    coords: &[f64],
    bounds: &Bounds,
    rho: f64,
    fallback: bool,
) -> (Nearest, Report) {
    let k = coords.len() / 2;
    let Some(frame) = Frame::new(bounds, rho) else {
        // Every point is the same point.
        let report = Report {
            level: Some(0),
            coincident: k,
            outward: 0,
        };
        let nearest = Nearest {
            squared: vec![0.0; k],
            order: None,
        };
        return (nearest, report);
    };
    let mut keyed: Vec<R> = coords
        .chunks_exact(2)
        .enumerate()
        .map(|(i, p)| {
            let (qx, qy) = frame.quantise(p[0], p[1]);
            R::new(interleave(qx, qy), p[0], p[1], i as u32)
        })
        .collect();
    radix::sort_keyed(&mut keyed);
    let census = Census::take(&keyed, frame.resolution_cells);
    let plan = census.plan();
    if fallback && plan.kd_cost < plan.grid_cost {
        let report = Report {
            level: None,
            coincident: 0,
            outward: 0,
        };
        return (kdtree::nearest_squared(coords, 2, rho), report);
    }
    let grid = Grid::build(&frame, &keyed, &census.coincident, plan.level);
    drop(keyed);
    let (squared, outward) = grid.search();
    let report = Report {
        level: Some(plan.level),
        coincident: census.coincident.iter().filter(|&&c| c).count(),
        outward,
    };
    let nearest = Nearest {
        squared,
        order: R::INDEXED.then_some(grid.order),
    };
    (nearest, report)
}

/// The map from coordinates to finest cells.
#[derive(Debug)]
struct Frame {
    min: [f64; 2],
    /// Side of a finest cell.
    cell: f64,
    inverse_cell: f64,
    /// Largest finest-cell index on each axis.
    max_index: [u32; 2],
    /// Finest cells are small enough that two points sharing one are closer
    /// than the resolution.
    resolution_cells: bool,
    /// Absolute rounding allowance for geometric bounds.
    slack: f64,
}

impl Frame {
    /// `None` when all points coincide exactly.
    fn new(bounds: &Bounds, rho: f64) -> Option<Self> {
        let min = [bounds.lower[0], bounds.lower[1]];
        let max = [bounds.upper[0], bounds.upper[1]];
        let extent = (max[0] - min[0]).max(max[1] - min[1]);
        if extent == 0.0 {
            return None;
        }
        // Below 2^32 with room for rounding in the quantisation.
        const MOST_CELLS: f64 = 4.0e9;
        // Side rho / 2 has diagonal rho / sqrt(2) < rho.
        let resolution_cell = rho * 0.5;
        let (cell, resolution_cells) =
            if resolution_cell > 0.0 && extent / resolution_cell < MOST_CELLS {
                (resolution_cell, true)
            } else {
                (extent / MOST_CELLS, false)
            };
        let magnitude = min
            .iter()
            .chain(&max)
            .fold(0.0f64, |acc, &x| acc.max(x.abs()));
        let mut frame = Self {
            min,
            cell,
            inverse_cell: 1.0 / cell,
            max_index: [0; 2],
            resolution_cells,
            slack: 64.0 * f64::EPSILON * (magnitude + extent),
        };
        let top = frame.quantise(max[0], max[1]);
        frame.max_index = [top.0, top.1];
        Some(frame)
    }

    fn quantise(&self, x: f64, y: f64) -> (u32, u32) {
        // `as` saturates, and the operands are non-negative and below 2^32.
        (
            ((x - self.min[0]) * self.inverse_cell) as u32,
            ((y - self.min[1]) * self.inverse_cell) as u32,
        )
    }
}

/// A point with its Morton key, as sorted: the coordinates travel with the
/// key so that the sort leaves them in Morton order, and so does the
/// caller's index when the caller needs distances in its own order.
trait Located: Keyed {
    const INDEXED: bool;
    fn new(key: u64, x: f64, y: f64, index: u32) -> Self;
    fn x(&self) -> f64;
    fn y(&self) -> f64;
    fn index(&self) -> Option<u32>;
}

/// 24 bytes: enough for L.
#[derive(Debug, Clone, Copy)]
struct Bare {
    key: u64,
    x: f64,
    y: f64,
}

/// 32 bytes: for distances in the caller's order.
#[derive(Debug, Clone, Copy)]
struct Indexed {
    key: u64,
    x: f64,
    y: f64,
    index: u32,
}

impl Keyed for Bare {
    fn key(&self) -> u64 {
        self.key
    }
}

impl Keyed for Indexed {
    fn key(&self) -> u64 {
        self.key
    }
}

impl Located for Bare {
    const INDEXED: bool = false;
    fn new(key: u64, x: f64, y: f64, _: u32) -> Self {
        Self { key, x, y }
    }
    fn x(&self) -> f64 {
        self.x
    }
    fn y(&self) -> f64 {
        self.y
    }
    fn index(&self) -> Option<u32> {
        None
    }
}

impl Located for Indexed {
    const INDEXED: bool = true;
    fn new(key: u64, x: f64, y: f64, index: u32) -> Self {
        Self { key, x, y, index }
    }
    fn x(&self) -> f64 {
        self.x
    }
    fn y(&self) -> f64 {
        self.y
    }
    fn index(&self) -> Option<u32> {
        Some(self.index)
    }
}

/// The occupied cells of one level, row by row, with their points.
#[derive(Debug)]
struct Grid<'a> {
    frame: &'a Frame,
    /// Side of a cell of this level.
    side: f64,
    level: u32,
    /// Per point, in cell order: coordinates and (if indexed) the caller's
    /// index.
    xs: Vec<f64>,
    ys: Vec<f64>,
    order: Vec<u32>,
    /// Per cell, in row order: its column, its first point and its first
    /// coincident point; the next cell's first point ends it.
    column: Vec<u32>,
    start: Vec<u32>,
    coincident_start: Vec<u32>,
    /// Per occupied row: its index and its first cell; a sentinel closes.
    row: Vec<u32>,
    row_start: Vec<u32>,
}

impl<'a> Grid<'a> {
    fn build<R: Located>(frame: &'a Frame, keyed: &[R], coincident: &[bool], level: u32) -> Self {
        let k = keyed.len();
        let shift = 2 * level;
        let cell_of = |key: u64| key.checked_shr(shift).unwrap_or(0);
        // Morton runs as (row-major key, run number), and where runs start.
        let mut runs: Vec<(u64, u32)> = Vec::new();
        let mut bounds: Vec<u32> = Vec::new();
        let mut previous = None;
        for (m, record) in keyed.iter().enumerate() {
            let cell = cell_of(record.key());
            if previous != Some(cell) {
                let (cx, cy) = (compact(cell), compact(cell >> 1));
                runs.push(((u64::from(cy) << 32) | u64::from(cx), runs.len() as u32));
                bounds.push(m as u32);
                previous = Some(cell);
            }
        }
        bounds.push(k as u32);
        radix::sort_keyed(&mut runs);
        let cells = runs.len();
        let mut grid = Self {
            frame,
            side: frame.cell * f64::powi(2.0, level as i32),
            level,
            xs: Vec::with_capacity(k),
            ys: Vec::with_capacity(k),
            order: Vec::with_capacity(if R::INDEXED { k } else { 0 }),
            column: Vec::with_capacity(cells),
            start: Vec::with_capacity(cells + 1),
            coincident_start: Vec::with_capacity(cells),
            row: Vec::new(),
            row_start: Vec::new(),
        };
        for &(key, run) in &runs {
            let (cx, cy) = (key as u32, (key >> 32) as u32);
            if grid.row.last() != Some(&cy) {
                grid.row.push(cy);
                grid.row_start.push(grid.column.len() as u32);
            }
            grid.column.push(cx);
            grid.start.push(grid.xs.len() as u32);
            let members = bounds[run as usize] as usize..bounds[run as usize + 1] as usize;
            let mixed = coincident[members.clone()].contains(&true);
            for pass in [false, true] {
                if pass {
                    grid.coincident_start.push(grid.xs.len() as u32);
                    if !mixed {
                        break;
                    }
                }
                for m in members.clone().filter(|&m| !mixed || coincident[m] == pass) {
                    let record = &keyed[m];
                    grid.xs.push(record.x());
                    grid.ys.push(record.y());
                    grid.order.extend(record.index());
                }
            }
        }
        grid.start.push(k as u32);
        grid.row_start.push(cells as u32);
        grid
    }

    /// Points of cell `c`: `a..b` not coincident, `b..e` coincident.
    fn points_of(&self, c: usize) -> (usize, usize, usize) {
        (
            self.start[c] as usize,
            self.coincident_start[c] as usize,
            self.start[c + 1] as usize,
        )
    }

    /// The cells of row `r`.
    fn cells_of(&self, r: usize) -> std::ops::Range<usize> {
        self.row_start[r] as usize..self.row_start[r + 1] as usize
    }

    /// The squared nearest distance of every point, in cell order, and the
    /// number of points that searched beyond their 3x3 block.
    fn search(&self) -> (Vec<f64>, usize) {
        let mut best = vec![0.0; self.xs.len()];
        let mut group: Vec<usize> = Vec::new();
        let mut outward = 0;
        let rows = self.row.len();
        for r in 0..rows {
            let cy = i64::from(self.row[r]);
            let neighbour = |s: usize| {
                (s < rows && (i64::from(self.row[s]) - cy).abs() == 1).then(|| BlockRow {
                    cells: self.cells_of(s),
                    next: self.row_start[s] as usize,
                })
            };
            let mut below = r.checked_sub(1).and_then(neighbour);
            let mut above = neighbour(r + 1);
            let mut own = BlockRow {
                cells: self.cells_of(r),
                next: self.row_start[r] as usize,
            };
            for c in self.cells_of(r) {
                let cx = i64::from(self.column[c]);
                let (a, b, e) = self.points_of(c);
                if a == b {
                    continue;
                }
                let own_run = own.run(self, cx);
                let runs = [
                    (b..e, Side::Inside),
                    (own_run.start..a, Side::Left),
                    (e..own_run.end, Side::Right),
                    (
                        below.as_mut().map_or(0..0, |row| row.run(self, cx)),
                        Side::Below,
                    ),
                    (
                        above.as_mut().map_or(0..0, |row| row.run(self, cx)),
                        Side::Above,
                    ),
                ];
                let (lo, hi) = (self.corner(cx, cy), self.corner(cx + 1, cy + 1));
                self.nearest_for_cell(a..b, [lo.0, hi.0, lo.1, hi.1], &runs, &mut best);
                group.clear();
                group.extend((a..b).filter(|&p| {
                    let g = self.block_guarantee(self.xs[p], self.ys[p], cx, cy);
                    !(g > 0.0 && best[p] <= g * g)
                }));
                if !group.is_empty() {
                    outward += group.len();
                    self.walk_rows(r, cx, &group, &mut best);
                }
            }
        }
        (best, outward)
    }

    /// The nearest distance of the points `queries` (the non-coincident
    /// points of one cell, whose bounds are `[x_lo, x_hi, y_lo, y_hi]`) over
    /// each other and the points of `runs` (the rest of their 3x3 block, by
    /// side). Queries go four at a time, so every candidate is loaded once
    /// per four queries and the four running minima are independent. A run
    /// beyond a side of the cell is skipped when that side is already
    /// farther than every query's best.
    fn nearest_for_cell(
        &self,
        queries: std::ops::Range<usize>,
        bounds: [f64; 4],
        runs: &[(std::ops::Range<usize>, Side)],
        best: &mut [f64],
    ) {
        let slack = self.frame.slack;
        let (xs, ys) = (&self.xs, &self.ys);
        let last = queries.end - 1;
        for first in queries.clone().step_by(4) {
            // A short last block repeats its last query; the repeats are
            // written back with the same value.
            let lanes: [usize; 4] = std::array::from_fn(|l| (first + l).min(last));
            let qx = lanes.map(|p| xs[p]);
            let qy = lanes.map(|p| ys[p]);
            let mut b = [f64::INFINITY; 4];
            for (l, &p) in lanes.iter().enumerate() {
                for &q in &lanes {
                    if q != p {
                        let (dx, dy) = (xs[p] - xs[q], ys[p] - ys[q]);
                        let d = dx * dx + dy * dy;
                        b[l] = if d < b[l] { d } else { b[l] };
                    }
                }
            }
            let block_end = (first + 4).min(queries.end);
            for run in [queries.start..first, block_end..queries.end] {
                nearest_block(&qx, &qy, &xs[run.clone()], &ys[run], &mut b);
            }
            for (run, side) in runs {
                if run.is_empty() {
                    continue;
                }
                let beyond = |l: usize| {
                    let gap = match side {
                        Side::Inside => return false,
                        Side::Left => qx[l] - bounds[0],
                        Side::Right => bounds[1] - qx[l],
                        Side::Below => qy[l] - bounds[2],
                        Side::Above => bounds[3] - qy[l],
                    } - slack;
                    gap > 0.0 && gap * gap >= b[l]
                };
                if !(beyond(0) && beyond(1) && beyond(2) && beyond(3)) {
                    nearest_block(&qx, &qy, &xs[run.clone()], &ys[run.clone()], &mut b);
                }
            }
            for (&p, &d) in lanes.iter().zip(&b) {
                best[p] = d;
            }
        }
    }

    /// Lower corner of cell `(cx, cy)` of this level.
    fn corner(&self, cx: i64, cy: i64) -> (f64, f64) {
        (
            self.frame.min[0] + cx as f64 * self.side,
            self.frame.min[1] + cy as f64 * self.side,
        )
    }

    /// Distance from `(x, y)` in cell `(cx, cy)` within which the 3x3 block
    /// around the cell holds every point, less the rounding allowance.
    fn block_guarantee(&self, x: f64, y: f64, cx: i64, cy: i64) -> f64 {
        let last_x = i64::from(self.frame.max_index[0].checked_shr(self.level).unwrap_or(0));
        let last_y = i64::from(self.frame.max_index[1].checked_shr(self.level).unwrap_or(0));
        let (lo_x, lo_y) = self.corner(cx - 1, cy - 1);
        let (hi_x, hi_y) = self.corner(cx + 2, cy + 2);
        let mut g = f64::INFINITY;
        if cx >= 2 {
            g = g.min(x - lo_x);
        }
        if cx + 1 < last_x {
            g = g.min(hi_x - x);
        }
        if cy >= 2 {
            g = g.min(y - lo_y);
        }
        if cy + 1 < last_y {
            g = g.min(hi_y - y);
        }
        g - self.frame.slack
    }

    /// Searches the rows outward from row `r` for the points of `group`
    /// (all in the cell at column `cx` of that row), skipping the 3x3 block
    /// already searched, until the next row is farther than every point's
    /// best.
    fn walk_rows(&self, r: usize, cx: i64, group: &[usize], best: &mut [f64]) {
        let cy = i64::from(self.row[r]);
        let mut bound = group.iter().fold(0.0f64, |w, &p| w.max(best[p]));
        self.walk_row(r, cx, 0, group, best, &mut bound);
        let (mut up, mut down) = (r + 1, r);
        loop {
            let dy_up = (up < self.row.len()).then(|| i64::from(self.row[up]) - cy);
            let dy_down = (down > 0).then(|| cy - i64::from(self.row[down - 1]));
            let (dy, target) = match (dy_up, dy_down) {
                (Some(u), Some(d)) if u <= d => (u, up),
                (Some(u), None) => (u, up),
                (_, Some(d)) => (d, down - 1),
                (None, None) => break,
            };
            let gap = (dy - 1) as f64 * self.side - self.frame.slack;
            if gap > 0.0 && gap * gap >= bound {
                break;
            }
            if target == up {
                up += 1;
            } else {
                down -= 1;
            }
            self.walk_row(target, cx, dy, group, best, &mut bound);
        }
    }

    /// Scans row `r`, `dy` rows from the group's, outward from column `cx`,
    /// skipping the cells of the 3x3 block, while a cell could still hold a
    /// point closer than `bound` (the largest best of the group).
    fn walk_row(
        &self,
        r: usize,
        cx: i64,
        dy: i64,
        group: &[usize],
        best: &mut [f64],
        bound: &mut f64,
    ) {
        let cells = self.cells_of(r);
        let columns = &self.column[cells.clone()];
        let split = columns.partition_point(|&c| i64::from(c) < cx);
        let gap_y = (dy - 1).max(0) as f64 * self.side;
        let (mut left, mut right) = (split, split);
        loop {
            let dx_left = (left > 0).then(|| cx - i64::from(columns[left - 1]));
            let dx_right = (right < columns.len()).then(|| i64::from(columns[right]) - cx);
            let (dx, c) = match (dx_left, dx_right) {
                (Some(l), Some(r)) if r <= l => (r, right),
                (None, Some(r)) => (r, right),
                (Some(l), _) => (l, left - 1),
                (None, None) => break,
            };
            let gap_x = (dx - 1).max(0) as f64 * self.side;
            let gap = (gap_x * gap_x + gap_y * gap_y).sqrt() - self.frame.slack;
            if gap > 0.0 && gap * gap >= *bound {
                break;
            }
            if c == right {
                right += 1;
            } else {
                left -= 1;
            }
            if dy <= 1 && dx <= 1 {
                continue;
            }
            let (f, _, h) = self.points_of(cells.start + c);
            let mut worst = 0.0f64;
            for &p in group {
                best[p] = nearest_in(
                    self.xs[p],
                    self.ys[p],
                    &self.xs[f..h],
                    &self.ys[f..h],
                    best[p],
                );
                worst = worst.max(best[p]);
            }
            *bound = worst;
        }
    }
}

/// Where a run of candidate points lies relative to the query cell.
#[derive(Debug, Clone, Copy)]
enum Side {
    Inside,
    Left,
    Right,
    Below,
    Above,
}

/// A forward-only cursor over the cells of one row of the 3x3 blocks.
#[derive(Debug)]
struct BlockRow {
    cells: std::ops::Range<usize>,
    /// First cell whose column may be at least the current column - 1.
    next: usize,
}

impl BlockRow {
    /// The points of the cells at columns `cx - 1 ..= cx + 1`; they are
    /// contiguous. `cx` never decreases between calls.
    fn run(&mut self, grid: &Grid<'_>, cx: i64) -> std::ops::Range<usize> {
        let column = |c: usize| i64::from(grid.column[c]);
        while self.next < self.cells.end && column(self.next) < cx - 1 {
            self.next += 1;
        }
        let mut end = self.next;
        while end < self.cells.end && column(end) <= cx + 1 {
            end += 1;
        }
        grid.start[self.next] as usize..grid.start[end] as usize
    }
}

/// Lowers each of four running minima `best` to the squared distances from
/// its query `(qx, qy)` to the points `xs, ys`.
#[inline]
fn nearest_block(qx: &[f64; 4], qy: &[f64; 4], xs: &[f64], ys: &[f64], best: &mut [f64; 4]) {
    for (&u, &v) in xs.iter().zip(ys) {
        for l in 0..4 {
            let (dx, dy) = (qx[l] - u, qy[l] - v);
            let d = dx * dx + dy * dy;
            best[l] = if d < best[l] { d } else { best[l] };
        }
    }
}

/// The smaller of `best` and the squared distances from `(x, y)` to the
/// points `xs, ys`. Four running minima break the dependency chain of one
/// (the loop is latency-bound otherwise); the minimum is exact either way.
#[inline]
fn nearest_in(x: f64, y: f64, xs: &[f64], ys: &[f64], best: f64) -> f64 {
    let min = |a: f64, b: f64| if b < a { b } else { a };
    let squared = |u: f64, v: f64| {
        let (dx, dy) = (x - u, y - v);
        dx * dx + dy * dy
    };
    let mut b = [best; 4];
    let (xs4, ys4) = (xs.chunks_exact(4), ys.chunks_exact(4));
    let (x_rest, y_rest) = (xs4.remainder(), ys4.remainder());
    for (u, v) in xs4.zip(ys4) {
        for lane in 0..4 {
            b[lane] = min(b[lane], squared(u[lane], v[lane]));
        }
    }
    for (&u, &v) in x_rest.iter().zip(y_rest) {
        b[0] = min(b[0], squared(u, v));
    }
    min(min(b[0], b[1]), min(b[2], b[3]))
}

#[cfg(test)]
mod tests {
    use super::census::{PairCounter, split};
    use super::*;

    #[test]
    fn interleave_round_trips() {
        for (x, y) in [
            (0u32, 0u32),
            (1, 0),
            (0, 1),
            (u32::MAX, 0),
            (12345, 987_654_321),
            (u32::MAX, u32::MAX),
        ] {
            let key = interleave(x, y);
            assert_eq!((compact(key), compact(key >> 1)), (x, y));
        }
    }

    #[test]
    fn split_is_the_first_shared_level() {
        let a = interleave(4, 4);
        assert_eq!(split(a, a), 0);
        assert_eq!(split(a, interleave(5, 4)), 1);
        assert_eq!(split(a, interleave(3, 4)), 3);
        assert_eq!(split(interleave(0, 0), interleave(0, u32::MAX)), 32);
    }

    #[test]
    fn pair_counter_matches_counting_runs() {
        let splits = [0u8, 2, 1, 1, 3, 0, 0, 2, 2, 1, 3, 3, 0];
        let mut counter = PairCounter::new();
        for &s in &splits {
            counter.push(s);
        }
        let counts = counter.finish();
        let k = splits.len() + 1;
        for j in 0..LEVELS {
            let mut same = 0u64;
            for i in 0..k {
                for l in i + 1..k {
                    if splits[i..l].iter().all(|&s| usize::from(s) <= j) {
                        same += 1;
                    }
                }
            }
            let counted: u64 = counts[..=j].iter().sum();
            assert_eq!(counted, same, "level {j}");
        }
    }
}

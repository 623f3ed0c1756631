//! Step 2 of the grid: every level measured in one pass over the sorted
//! Morton keys (occupied cells, point pairs sharing a cell, where isolated
//! points first find a cell-mate), and the cheapest level chosen by the
//! cost model. It is its own file because it reads only the sorted keys,
//! never the grid built from its choice.

use super::*;

/// Spreads the bits of `v` to the even bit positions.
pub(super) fn spread(v: u32) -> u64 {
    let mut x = u64::from(v);
    x = (x | (x << 16)) & 0x0000_FFFF_0000_FFFF;
    x = (x | (x << 8)) & 0x00FF_00FF_00FF_00FF;
    x = (x | (x << 4)) & 0x0F0F_0F0F_0F0F_0F0F;
    x = (x | (x << 2)) & 0x3333_3333_3333_3333;
    (x | (x << 1)) & 0x5555_5555_5555_5555
}

/// Gathers the even bits of `x`: the inverse of [`spread`].
pub(super) fn compact(x: u64) -> u32 {
    let mut x = x & 0x5555_5555_5555_5555;
    x = (x | (x >> 1)) & 0x3333_3333_3333_3333;
    x = (x | (x >> 2)) & 0x0F0F_0F0F_0F0F_0F0F;
    x = (x | (x >> 4)) & 0x00FF_00FF_00FF_00FF;
    x = (x | (x >> 8)) & 0x0000_FFFF_0000_FFFF;
    ((x | (x >> 16)) & 0xFFFF_FFFF) as u32
}

/// The Morton key: x in the even bits, y in the odd bits.
pub(super) fn interleave(x: u32, y: u32) -> u64 {
    spread(x) | (spread(y) << 1)
}

/// The finest level at which Morton keys `a` and `b` share a cell: they
/// share a cell at level `j` exactly when `split(a, b) <= j`.
pub(super) fn split(a: u64, b: u64) -> u8 {
    let bits = 64 - (a ^ b).leading_zeros();
    bits.div_ceil(2) as u8
}

/// Per-level occupancy of the Morton-sorted points.
#[derive(Debug)]
pub(super) struct Census {
    pub(super) points: usize,
    /// Occupied cells per level.
    pub(super) cells: [f64; LEVELS],
    /// Pairs sharing a cell at each level with at least one of the two not
    /// coincident (the pairs a search inside the cell evaluates).
    pub(super) pairs: [f64; LEVELS],
    /// `alone[u]`: non-coincident points that first share a cell with
    /// another point at level `u`.
    pub(super) alone: [f64; LEVELS],
    /// Per sorted point: it shares a finest cell with another point.
    pub(super) coincident: Vec<bool>,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Plan {
    pub(super) level: u32,
    pub(super) grid_cost: f64,
    pub(super) kd_cost: f64,
}

impl Census {
    pub(super) fn take<R: Located>(keyed: &[R], resolution_cells: bool) -> Self {
        let k = keyed.len();
        let mut split_counts = [0usize; LEVELS];
        let mut alone = [0.0; LEVELS];
        let mut coincident = vec![false; k];
        let mut all_pairs = PairCounter::new();
        let mut coincident_pairs = PairCounter::new();
        let mut last_coincident: Option<u64> = None;
        // `left` is the split with the previous point; none for the first.
        let mut left = LEVELS as u8;
        for m in 0..k {
            let key = keyed[m].key();
            let right = if m + 1 < k {
                let s = split(key, keyed[m + 1].key());
                split_counts[usize::from(s)] += 1;
                all_pairs.push(s);
                s
            } else {
                LEVELS as u8
            };
            if resolution_cells && (left == 0 || right == 0) {
                coincident[m] = true;
                if let Some(previous) = last_coincident {
                    coincident_pairs.push(split(previous, key));
                }
                last_coincident = Some(key);
            } else {
                // k >= 2, so every point has a cell-mate by level 32.
                alone[usize::from(left.min(right))] += 1.0;
            }
            left = right;
        }
        let all_pairs = all_pairs.finish();
        let coincident_pairs = coincident_pairs.finish();
        let mut cells = [1.0; LEVELS];
        let mut pairs = [0.0; LEVELS];
        // A cell boundary at level j is a consecutive pair splitting above j.
        let mut above = 0;
        for j in (0..LEVELS).rev() {
            cells[j] += above as f64;
            above += split_counts[j];
        }
        let (mut all, mut both) = (0u64, 0u64);
        for j in 0..LEVELS {
            all += all_pairs[j];
            both += coincident_pairs[j];
            pairs[j] = (all - both) as f64;
        }
        Self {
            points: k,
            cells,
            pairs,
            alone,
            coincident,
        }
    }

    /// The estimated cost of searching at level `j`, in nanoseconds.
    pub(super) fn level_cost(&self, j: usize) -> f64 {
        // A point is compared with the points of its 3x3 block, which has
        // 9/4 the area of a cell one level up: about 2 * 9/4 times the pairs
        // sharing such a cell.
        let block_pairs = 4.5 * self.pairs[(j + 1).min(LEVELS - 1)];
        // A point first joined by a cell-mate at level u > j + 1 searches
        // about 3 * 2^(u - j) rows outward.
        let outward_rows: f64 = (j + 2..LEVELS)
            .map(|u| self.alone[u] * 3.0 * f64::powi(2.0, (u - j) as i32))
            .sum();
        cost::PER_CELL * self.cells[j] + cost::PER_PAIR * block_pairs + cost::PER_ROW * outward_rows
    }

    pub(super) fn plan(&self) -> Plan {
        let (level, cost) =
            (0..LEVELS)
                .map(|j| (j, self.level_cost(j)))
                .fold(
                    (0, f64::INFINITY),
                    |best, c| if c.1 < best.1 { c } else { best },
                );
        let k = self.points as f64;
        Plan {
            level: level as u32,
            grid_cost: cost::PER_POINT * k + cost,
            kd_cost: cost::KD_PER_POINT_LOG * k * k.log2(),
        }
    }
}

/// Counts, from the splits of consecutive sorted points, the index pairs
/// `i < l` by the largest split over `splits[i..l]`: the level at which the
/// two points first share a cell. Each pair is charged to the leftmost
/// maximum of its range, found with one monotonic stack in O(k).
#[derive(Debug)]
pub(super) struct PairCounter {
    pub(super) counts: [u64; LEVELS],
    /// `(position, split, first position whose range it is the maximum of)`.
    pub(super) stack: Vec<(u64, u8, u64)>,
    pub(super) len: u64,
}

impl PairCounter {
    pub(super) fn new() -> Self {
        Self {
            counts: [0; LEVELS],
            stack: Vec::new(),
            len: 0,
        }
    }

    pub(super) fn push(&mut self, split: u8) {
        let p = self.len;
        while let Some(&(m, s, first)) = self.stack.last() {
            if s >= split {
                break;
            }
            self.counts[usize::from(s)] += (m - first + 1) * (p - m);
            self.stack.pop();
        }
        let first = self.stack.last().map_or(0, |&(m, _, _)| m + 1);
        self.stack.push((p, split, first));
        self.len += 1;
    }

    pub(super) fn finish(mut self) -> [u64; LEVELS] {
        let end = self.len;
        for &(m, s, first) in &self.stack {
            self.counts[usize::from(s)] += (m - first + 1) * (end - m);
        }
        self.stack.clear();
        self.counts
    }
}

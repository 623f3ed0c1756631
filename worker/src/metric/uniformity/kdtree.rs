//! A k-d tree for all nearest neighbours in any dimension.
//!
//! This is the search for three and more dimensions and the fallback for
//! 2-D sets whose density varies too much for one grid. It is shaped for
//! the all-points query rather than for general use:
//!
//! - the points are copied into leaf order, so a leaf is a contiguous block
//!   of rows and a query streams through memory;
//! - leaves are buckets of up to [`LEAF_SIZE`] points and every node keeps
//!   the tight bounding box of its points, so pruning uses the true gap to
//!   the points rather than to a splitting plane;
//! - a node whose points all coincide is never split: it becomes a leaf
//!   flagged `identical`, its members are each other's neighbours at
//!   distance 0, and a query from outside looks at one of them only. Without
//!   this, 10^5 repeated points would make one leaf and a quadratic scan;
//! - a query stops as soon as it finds a neighbour closer than the
//!   resolution, because such a point scores M = 0 whatever the exact
//!   distance. Clusters of near-coincident points (a converged periodic
//!   orbit) therefore cost one leaf scan per point.
//!
//! Splits are at the median of the widest axis of the node's box, found with
//! the standard library's linear-time selection, so the build is
//! O(k log k) for any input, including many equal coordinates.

use super::Nearest;

/// Most points in a leaf.
const LEAF_SIZE: usize = 8;

/// Marks a node without children.
const NO_CHILDREN: u32 = u32::MAX;

#[derive(Debug, Clone, Copy)]
struct Node {
    /// Rows `start..end` of the leaf-ordered points.
    start: u32,
    end: u32,
    /// Index of the left child; the right child follows it.
    left: u32,
    /// Every point of the node is the same point.
    identical: bool,
}

#[derive(Debug)]
struct Tree {
    dim: usize,
    /// Coordinates in leaf order, row-major.
    points: Vec<f64>,
    /// The caller's index of each leaf-ordered row.
    order: Vec<u32>,
    nodes: Vec<Node>,
    /// Per node: `dim` lower bounds, then `dim` upper bounds.
    bounds: Vec<f64>,
}

/// Squared distance from every point to its nearest neighbour, in leaf
/// order. A distance below `rho` may be reported as any value below `rho`
/// (see the module docs). `coords` is row-major with `dim` columns and
/// holds at least two points.
pub(super) fn nearest_squared(coords: &[f64], dim: usize, rho: f64) -> Nearest {
    let tree = Tree::build(coords, dim);
    let squared = tree.query_all(rho);
    Nearest {
        squared,
        order: Some(tree.order),
    }
}

impl Tree {
    fn build(coords: &[f64], dim: usize) -> Self {
        let k = coords.len() / dim;
        let mut tree = Self {
            dim,
            points: coords.to_vec(),
            order: (0..k as u32).collect(),
            nodes: Vec::with_capacity(2 * k / LEAF_SIZE + 1),
            bounds: Vec::with_capacity((2 * k / LEAF_SIZE + 1) * 2 * dim),
        };
        tree.push_node(0, k);
        let mut pending = vec![0usize];
        let mut keys: Vec<(f64, u32)> = Vec::new();
        let mut rows: Vec<f64> = Vec::new();
        let mut order: Vec<u32> = Vec::new();
        while let Some(n) = pending.pop() {
            let Node { start, end, .. } = tree.nodes[n];
            let (start, end) = (start as usize, end as usize);
            let (axis, width) = tree.widest_axis(n);
            if width == 0.0 {
                tree.nodes[n].identical = true;
                continue;
            }
            if end - start <= LEAF_SIZE {
                continue;
            }
            let mid = start + (end - start) / 2;
            tree.partition(start, end, mid, axis, &mut keys, &mut rows, &mut order);
            let left = tree.nodes.len();
            tree.nodes[n].left = left as u32;
            tree.push_node(start, mid);
            tree.push_node(mid, end);
            pending.push(left);
            pending.push(left + 1);
        }
        tree
    }

    fn push_node(&mut self, start: usize, end: usize) {
        let dim = self.dim;
        let first = &self.points[start * dim..(start + 1) * dim];
        let mut lo = first.to_vec();
        let mut hi = first.to_vec();
        for row in self.points[start * dim..end * dim].chunks_exact(dim) {
            for ((l, h), &x) in lo.iter_mut().zip(hi.iter_mut()).zip(row) {
                *l = l.min(x);
                *h = h.max(x);
            }
        }
        self.bounds.extend_from_slice(&lo);
        self.bounds.extend_from_slice(&hi);
        self.nodes.push(Node {
            start: start as u32,
            end: end as u32,
            left: NO_CHILDREN,
            identical: false,
        });
    }

    fn lower(&self, n: usize) -> &[f64] {
        &self.bounds[2 * n * self.dim..(2 * n + 1) * self.dim]
    }

    fn upper(&self, n: usize) -> &[f64] {
        &self.bounds[(2 * n + 1) * self.dim..(2 * n + 2) * self.dim]
    }

    fn widest_axis(&self, n: usize) -> (usize, f64) {
        self.lower(n)
            .iter()
            .zip(self.upper(n))
            .map(|(lo, hi)| hi - lo)
            .enumerate()
            .fold(
                (0, -1.0),
                |best, (axis, width)| {
                    if width > best.1 { (axis, width) } else { best }
                },
            )
    }

    /// Reorders rows `start..end` so that rows before `mid` are no greater
    /// on `axis` than rows from `mid` on. The scratch vectors are reused
    /// between nodes.
    #[expect(
        clippy::too_many_arguments,
        reason = "scratch buffers reused across nodes"
    )]
    fn partition(
        &mut self,
        start: usize,
        end: usize,
        mid: usize,
        axis: usize,
        keys: &mut Vec<(f64, u32)>,
        rows: &mut Vec<f64>,
        order: &mut Vec<u32>,
    ) {
        let dim = self.dim;
        keys.clear();
        keys.extend((start..end).map(|r| (self.points[r * dim + axis], (r - start) as u32)));
        keys.select_nth_unstable_by(mid - start, |a, b| a.0.total_cmp(&b.0));
        rows.clear();
        order.clear();
        for &(_, local) in keys.iter() {
            let r = start + local as usize;
            rows.extend_from_slice(&self.points[r * dim..(r + 1) * dim]);
            order.push(self.order[r]);
        }
        self.points[start * dim..end * dim].copy_from_slice(rows);
        self.order[start..end].copy_from_slice(order);
    }

    /// Squared distance from `q` to the bounding box of node `n`.
    fn box_distance_squared(&self, n: usize, q: &[f64]) -> f64 {
        let mut sum = 0.0;
        for ((&lo, &hi), &x) in self.lower(n).iter().zip(self.upper(n)).zip(q) {
            let gap = if x < lo {
                lo - x
            } else if x > hi {
                x - hi
            } else {
                0.0
            };
            sum += gap * gap;
        }
        sum
    }

    fn row(&self, r: usize) -> &[f64] {
        &self.points[r * self.dim..(r + 1) * self.dim]
    }

    fn query_all(&self, rho: f64) -> Vec<f64> {
        let mut out = vec![0.0; self.order.len()];
        // Strictly inside the resolution ball, so stopping early never
        // changes whether a point scores M = 0.
        let stop_below = rho * rho * (1.0 - 4.0 * f64::EPSILON);
        let mut stack: Vec<(u32, f64)> = Vec::with_capacity(64);
        for (leaf, node) in self.nodes.iter().enumerate() {
            if node.left != NO_CHILDREN {
                continue;
            }
            let (start, end) = (node.start as usize, node.end as usize);
            if node.identical && end - start > 1 {
                // Each is the other's neighbour at distance 0: `out` is 0.
                continue;
            }
            for (r, slot) in out.iter_mut().enumerate().take(end).skip(start) {
                let q = self.row(r);
                let mut best = f64::INFINITY;
                for s in (start..end).filter(|&s| s != r) {
                    best = best.min(distance_squared(q, self.row(s)));
                }
                if best >= stop_below {
                    best = self.search(q, leaf, best, stop_below, &mut stack);
                }
                *slot = best;
            }
        }
        out
    }

    /// The nearest neighbour of `q` (a point of leaf `own`, whose points are
    /// already in `best`) over all other leaves.
    fn search(
        &self,
        q: &[f64],
        own: usize,
        mut best: f64,
        stop_below: f64,
        stack: &mut Vec<(u32, f64)>,
    ) -> f64 {
        stack.clear();
        stack.push((0, self.box_distance_squared(0, q)));
        while let Some((n, gap)) = stack.pop() {
            if gap >= best {
                continue;
            }
            let n = n as usize;
            let node = self.nodes[n];
            if node.left == NO_CHILDREN {
                if n == own {
                    continue;
                }
                let (start, end) = (node.start as usize, node.end as usize);
                let end = if node.identical { start + 1 } else { end };
                for s in start..end {
                    best = best.min(distance_squared(q, self.row(s)));
                }
                if best < stop_below {
                    break;
                }
                continue;
            }
            let left = node.left as usize;
            let (gap_left, gap_right) = (
                self.box_distance_squared(left, q),
                self.box_distance_squared(left + 1, q),
            );
            // Visit the nearer child first: it is pushed last.
            if gap_left <= gap_right {
                stack.push(((left + 1) as u32, gap_right));
                stack.push((left as u32, gap_left));
            } else {
                stack.push((left as u32, gap_left));
                stack.push(((left + 1) as u32, gap_right));
            }
        }
        best
    }
}

/// Squared Euclidean distance, summed axis by axis in order (the oracle
/// sums the same way, so every search returns bit-identical distances).
pub(super) fn distance_squared(a: &[f64], b: &[f64]) -> f64 {
    let mut sum = 0.0;
    for (&x, &y) in a.iter().zip(b) {
        let d = x - y;
        sum += d * d;
    }
    sum
}

//! The uniformity L of a point set (`docs/model.md` §1, Li et al. 2024 §2).
//!
//! For k points in R^n, M(x) is the distance from x to its nearest other
//! point, A_v the volume of the axis-aligned bounding box, and
//! L = sum M(x)^n / A_v. A lattice of m points a side scores (m/(m-1))^n
//! (above 1: L has no upper bound of 1, whatever the paper says), i.i.d.
//! uniform points about 1/V_n(1) (1/pi in the plane), a periodic orbit 0.
//!
//! The definition needs decisions the paper leaves open; they are made here
//! once, for every caller:
//!
//! - **Resolution.** Round-off makes a converged periodic orbit a cloud of
//!   distinct points in a box of round-off size, which by scale invariance
//!   would score like chaos. Each axis d therefore has a resolution rho_d:
//!   by default `1e-9` times the largest |x_d| of the set
//!   ([`Resolution::Relative`]), or a length in the points' raw units
//!   ([`Resolution::Absolute`]). Two points closer than
//!   rho = |(rho_1, ..., rho_n)| (Euclidean norm, taken after the scaling
//!   below when [`AxisScale::Unit`] is used) are the same point and both
//!   get M = 0; exact duplicates get M = 0 whatever the resolution. These
//!   points are counted in [`Uniformity::coincident`].
//! - **Degenerate boxes.** If the box's extent on some axis is 0 or below
//!   rho_d, the set has no spread there: L is 0 and
//!   [`Uniformity::degenerate`] is set. This is a result, not an error.
//!   The neighbour search still runs (in raw units) so that `coincident`
//!   means the same thing for every set.
//! - **Scaling.** [`AxisScale::Raw`] uses the paper's units, so L depends on
//!   the units of each axis; [`AxisScale::Unit`] divides each axis by its
//!   extent, making the box the unit cube, so L is unit-free.
//!   [`Uniformity::box_volume`] is always the raw box's volume.
//! - **Input errors.** Fewer than two points, a point with no coordinates,
//!   ragged rows and NaN or infinite coordinates are [`MetricError`]s, and
//!   L is never NaN. Coordinates so large or small that squared distances
//!   would overflow or underflow are first multiplied by a power of two,
//!   which is exact and leaves L unchanged.
//!
//! The all-nearest-neighbours search is the whole cost and is chosen by
//! dimension ([`NeighbourSearch::Auto`]): a sort in 1-D, a grid of cells
//! sized from the data in 2-D (with a k-d tree fallback when the density
//! varies too much for any one grid), a k-d tree above. Every search forms
//! each distance exactly as the O(k^2) oracle [`uniformity_brute_force`]
//! does and takes the same minimum, so all of them return bit-identical M
//! ([`nearest_neighbour_distances`]). L sums M in whatever order the search
//! leaves the points (putting them back in the caller's order would cost a
//! random scatter); compensated summation keeps the difference to the
//! oracle's L at rounding level.

mod grid;
mod kdtree;
mod radix;
mod sorted;

use std::borrow::Cow;

use serde::{Deserialize, Serialize};

/// The default relative resolution: `1e-9` of each axis's largest
/// coordinate magnitude, well above the round-off of any integrator and
/// well below any physical length of the mechanisms studied.
pub const DEFAULT_RELATIVE_RESOLUTION: f64 = 1e-9;

/// Why L could not be computed. Point and axis indices are 0-based.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    /// L needs at least two points.
    #[error("L needs at least 2 points, got {points}")]
    TooFewPoints { points: usize },
    /// A coordinate is NaN or infinite.
    #[error("coordinate {axis} of point {point} is not a finite number")]
    NonFinite { point: usize, axis: usize },
    /// Points must have at least one coordinate.
    #[error("points must have at least one coordinate")]
    ZeroDimension,
    /// A row has a different number of coordinates from the first.
    #[error("point {row} has {found} coordinates, expected {expected}")]
    Ragged {
        row: usize,
        expected: usize,
        found: usize,
    },
    /// A resolution that is negative, NaN or infinite.
    #[error("the resolution must be a finite, non-negative number, got {value}")]
    InvalidResolution { value: f64 },
    /// L itself is past the largest double (a box astronomically thin on
    /// one axis for the spread on the others): refused rather than reported
    /// as infinity, which JSON cannot carry.
    #[error(
        "L is too large to represent: the box is far thinner on some axis than the points are \
         spread on the others (try \"scale\": \"unit\")"
    )]
    Unrepresentable,
}

/// k points of dimension n, stored row-major. Every coordinate is finite.
///
/// Serialises as a list of rows, `[[x, y], ...]`, and is validated when
/// deserialised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<Vec<f64>>", into = "Vec<Vec<f64>>")]
pub struct PointSet {
    dimension: usize,
    coords: Vec<f64>,
}

impl PointSet {
    /// Points of `dimension` coordinates each, row after row in `coords`.
    ///
    /// # Errors
    /// [`MetricError::ZeroDimension`]; [`MetricError::Ragged`] when `coords`
    /// does not divide into whole rows (the partial last row is reported);
    /// [`MetricError::NonFinite`] for the first NaN or infinite coordinate.
    pub fn new(dimension: usize, coords: Vec<f64>) -> Result<Self, MetricError> {
        if dimension == 0 {
            return Err(MetricError::ZeroDimension);
        }
        if !coords.len().is_multiple_of(dimension) {
            return Err(MetricError::Ragged {
                row: coords.len() / dimension,
                expected: dimension,
                found: coords.len() % dimension,
            });
        }
        if let Some(at) = coords.iter().position(|x| !x.is_finite()) {
            return Err(MetricError::NonFinite {
                point: at / dimension,
                axis: at % dimension,
            });
        }
        Ok(Self { dimension, coords })
    }

    /// Points from rows; the first row fixes the dimension.
    ///
    /// # Errors
    /// As [`PointSet::new`], with [`MetricError::Ragged`] naming the first
    /// row of the wrong length, and [`MetricError::TooFewPoints`] for no rows
    /// at all (an empty set has no dimension).
    pub fn from_rows<I>(rows: I) -> Result<Self, MetricError>
    where
        I: IntoIterator,
        I::Item: AsRef<[f64]>,
    {
        let mut rows = rows.into_iter();
        let Some(first) = rows.next() else {
            return Err(MetricError::TooFewPoints { points: 0 });
        };
        let first = first.as_ref();
        let dimension = first.len();
        if dimension == 0 {
            return Err(MetricError::ZeroDimension);
        }
        let mut coords = first.to_vec();
        for (row, values) in rows.enumerate() {
            let values = values.as_ref();
            if values.len() != dimension {
                return Err(MetricError::Ragged {
                    row: row + 1,
                    expected: dimension,
                    found: values.len(),
                });
            }
            coords.extend_from_slice(values);
        }
        Self::new(dimension, coords)
    }

    /// The number of coordinates of each point, n.
    pub fn dimension(&self) -> usize {
        self.dimension
    }

    /// The number of points, k.
    pub fn len(&self) -> usize {
        self.coords.len() / self.dimension
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// All coordinates, row-major.
    pub fn coords(&self) -> &[f64] {
        &self.coords
    }

    /// Point `i`, if there is one.
    pub fn point(&self, i: usize) -> Option<&[f64]> {
        self.coords
            .get(i * self.dimension..(i + 1) * self.dimension)
    }

    /// The points in order.
    pub fn points(&self) -> impl ExactSizeIterator<Item = &[f64]> {
        self.coords.chunks_exact(self.dimension)
    }

    /// The coordinates, row-major.
    pub fn into_coords(self) -> Vec<f64> {
        self.coords
    }
}

impl TryFrom<Vec<Vec<f64>>> for PointSet {
    type Error = MetricError;

    fn try_from(rows: Vec<Vec<f64>>) -> Result<Self, Self::Error> {
        Self::from_rows(&rows)
    }
}

impl From<PointSet> for Vec<Vec<f64>> {
    fn from(points: PointSet) -> Self {
        points.points().map(<[f64]>::to_vec).collect()
    }
}

/// The units L is computed in.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum AxisScale {
    /// The points' own units, as the paper does: L depends on them.
    #[default]
    Raw,
    /// Each axis divided by its extent, so the box is the unit cube and L
    /// is unit-free.
    Unit,
}

/// The resolution rho_d of each axis d: points closer than the norm of the
/// rho_d vector are the same point, and a box thinner than rho_d on some
/// axis is degenerate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resolution {
    /// rho_d = factor * max_i |x_id|: follows the magnitude of the data.
    Relative(f64),
    /// rho_d = this length on every axis, in the points' raw units.
    Absolute(f64),
}

impl Default for Resolution {
    fn default() -> Self {
        Self::Relative(DEFAULT_RELATIVE_RESOLUTION)
    }
}

/// How to compute L. Missing fields take their defaults when deserialised.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct UniformityOptions {
    pub scale: AxisScale,
    pub resolution: Resolution,
}

/// The uniformity L of a point set and what it was computed from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Uniformity {
    /// L = sum M^n / A_v; 0 for a degenerate set; never NaN.
    #[serde(rename = "L")]
    pub l: f64,
    /// k, the number of points.
    pub points: usize,
    /// n, the number of coordinates per point.
    pub dimension: usize,
    /// The volume of the raw bounding box, in raw units to the power n.
    pub box_volume: f64,
    /// The box has no spread on some axis, so L is 0 by definition.
    pub degenerate: bool,
    /// Points with M = 0: a duplicate or a point closer than the
    /// resolution exists.
    pub coincident: usize,
    /// The units L was computed in.
    pub scale: AxisScale,
    /// rho_d per axis, in raw units.
    pub resolution: Vec<f64>,
}

/// Which all-nearest-neighbours algorithm to run. Every choice returns the
/// same distances; the choice only changes the time taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NeighbourSearch {
    /// A sort in 1-D, the data-sized grid (with its k-d tree fallback) in
    /// 2-D, the k-d tree above: O(k log k).
    #[default]
    Auto,
    /// The 2-D grid without the fallback; other dimensions as `Auto`.
    Grid,
    /// The k-d tree in every dimension.
    KdTree,
    /// Every pair: O(k^2), the test oracle.
    BruteForce,
}

/// The uniformity L of `points`, with the fastest exact search.
///
/// # Errors
/// [`MetricError::TooFewPoints`] for fewer than two points,
/// [`MetricError::InvalidResolution`] for a negative or non-finite
/// resolution.
pub fn uniformity(
    points: &PointSet,
    options: &UniformityOptions,
) -> Result<Uniformity, MetricError> {
    uniformity_with(points, options, NeighbourSearch::Auto)
}

/// L computed by comparing every pair of points, O(k^2): the reference the
/// fast searches are tested against. Same result as [`uniformity`].
///
/// # Errors
/// As [`uniformity`].
pub fn uniformity_brute_force(
    points: &PointSet,
    options: &UniformityOptions,
) -> Result<Uniformity, MetricError> {
    uniformity_with(points, options, NeighbourSearch::BruteForce)
}

/// L with a chosen neighbour search.
///
/// # Errors
/// As [`uniformity`].
pub fn uniformity_with(
    points: &PointSet,
    options: &UniformityOptions,
    search: NeighbourSearch,
) -> Result<Uniformity, MetricError> {
    let prepared = Prepared::new(points, options)?;
    let nearest = prepared.nearest_squared(search, false);
    let m = nearest.squared.iter().map(|&d| prepared.distance(d));
    let coincident = m.clone().filter(|&d| d == 0.0).count();
    let l = if prepared.degenerate {
        0.0
    } else {
        sum_of_powers(m, &prepared.extents)
    };
    if !l.is_finite() {
        return Err(MetricError::Unrepresentable);
    }
    Ok(Uniformity {
        l,
        points: points.len(),
        dimension: points.dimension(),
        box_volume: prepared.box_volume,
        degenerate: prepared.degenerate,
        coincident,
        scale: options.scale,
        resolution: prepared.resolution,
    })
}

/// M for every point, in the units L is computed in: raw units, or the unit
/// box with [`AxisScale::Unit`] (raw units for a degenerate set). Points
/// closer than the resolution to another get 0.
///
/// # Errors
/// As [`uniformity`].
pub fn nearest_neighbour_distances(
    points: &PointSet,
    options: &UniformityOptions,
    search: NeighbourSearch,
) -> Result<Vec<f64>, MetricError> {
    let prepared = Prepared::new(points, options)?;
    let nearest = prepared.nearest_squared(search, true);
    let to_output = |d: f64| prepared.distance(d) * prepared.to_output;
    Ok(match nearest.order {
        None => nearest.squared.into_iter().map(to_output).collect(),
        Some(order) => {
            let mut m = vec![0.0; order.len()];
            for (&i, &d) in order.iter().zip(&nearest.squared) {
                m[i as usize] = to_output(d);
            }
            m
        }
    })
}

/// The bounding box of the working coordinates, per axis.
#[derive(Debug)]
struct Bounds {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

impl Bounds {
    fn of(coords: &[f64], dimension: usize) -> Self {
        let mut lower = coords[..dimension].to_vec();
        let mut upper = lower.clone();
        for row in coords.chunks_exact(dimension) {
            for ((lo, hi), &x) in lower.iter_mut().zip(upper.iter_mut()).zip(row) {
                // Plain comparisons: the coordinates are finite.
                if x < *lo {
                    *lo = x;
                }
                if x > *hi {
                    *hi = x;
                }
            }
        }
        Self { lower, upper }
    }

    fn extents(&self) -> Vec<f64> {
        self.lower
            .iter()
            .zip(&self.upper)
            .map(|(lo, hi)| hi - lo)
            .collect()
    }
}

/// The coordinates and lengths the search and the sum work with.
#[derive(Debug)]
struct Prepared<'a> {
    coords: Cow<'a, [f64]>,
    /// The box of `coords`.
    bounds: Bounds,
    dimension: usize,
    /// rho in working units.
    rho: f64,
    /// Box extents in working units; all positive unless degenerate.
    extents: Vec<f64>,
    /// Factor from working-unit distances to the units reported.
    to_output: f64,
    box_volume: f64,
    degenerate: bool,
    resolution: Vec<f64>,
}

impl<'a> Prepared<'a> {
    fn new(points: &'a PointSet, options: &UniformityOptions) -> Result<Self, MetricError> {
        let k = points.len();
        if k < 2 {
            return Err(MetricError::TooFewPoints { points: k });
        }
        let (factor, absolute) = match options.resolution {
            Resolution::Relative(f) => (f, false),
            Resolution::Absolute(a) => (a, true),
        };
        if !(factor.is_finite() && factor >= 0.0) {
            return Err(MetricError::InvalidResolution { value: factor });
        }
        let n = points.dimension();
        let Bounds {
            lower: min,
            upper: max,
        } = Bounds::of(&points.coords, n);
        let magnitude: Vec<f64> = min
            .iter()
            .zip(&max)
            .map(|(lo, hi)| lo.abs().max(hi.abs()))
            .collect();
        let resolution: Vec<f64> = magnitude
            .iter()
            .map(|&m| if absolute { factor } else { factor * m })
            .collect();
        let p = exact_prescale(magnitude.iter().fold(0.0, |a: f64, &m| a.max(m)));
        let extents: Vec<f64> = min
            .iter()
            .zip(&max)
            .map(|(lo, hi)| hi * p - lo * p)
            .collect();
        let degenerate = extents
            .iter()
            .zip(&resolution)
            .any(|(&e, &r)| e == 0.0 || e < r * p);
        let box_volume = extents.iter().map(|e| e / p).product();
        let scaled = |coords: &'a [f64]| -> Cow<'a, [f64]> {
            if p == 1.0 {
                Cow::Borrowed(coords)
            } else {
                Cow::Owned(coords.iter().map(|x| x * p).collect())
            }
        };
        let scaled_resolution: Vec<f64> = resolution.iter().map(|r| r * p).collect();
        let prepared = if degenerate || options.scale == AxisScale::Raw {
            Self {
                coords: scaled(&points.coords),
                bounds: Bounds {
                    lower: min.iter().map(|x| x * p).collect(),
                    upper: max.iter().map(|x| x * p).collect(),
                },
                dimension: n,
                rho: norm(&scaled_resolution),
                extents,
                to_output: 1.0 / p,
                box_volume,
                degenerate,
                resolution,
            }
        } else {
            // Sized first: a collected flat_map grows by doubling, to up to
            // twice the set (a million points: 24 MB more at the peak).
            let mut coords: Vec<f64> = Vec::with_capacity(points.coords.len());
            coords.extend(
                points
                    .points()
                    .flat_map(|row| row.iter().zip(&extents).map(|(x, e)| x * p / e)),
            );
            let bounds = Bounds::of(&coords, n);
            let unit_resolution: Vec<f64> = scaled_resolution
                .iter()
                .zip(&extents)
                .map(|(r, e)| r / e)
                .collect();
            Self {
                coords: Cow::Owned(coords),
                extents: bounds.extents(),
                bounds,
                dimension: n,
                rho: norm(&unit_resolution),
                to_output: 1.0,
                box_volume,
                degenerate,
                resolution,
            }
        };
        Ok(prepared)
    }

    /// The squared nearest-neighbour distances, in the search's order;
    /// `with_order` asks for that order to be reported.
    fn nearest_squared(&self, search: NeighbourSearch, with_order: bool) -> Nearest {
        let (coords, dimension, rho) = (&*self.coords, self.dimension, self.rho);
        let k = coords.len() / dimension;
        if rho == f64::INFINITY {
            return Nearest {
                squared: vec![0.0; k],
                order: None,
            };
        }
        match (search, dimension) {
            (NeighbourSearch::BruteForce, _) => brute_force_squared(coords, dimension),
            (NeighbourSearch::Auto | NeighbourSearch::Grid, 1) => sorted::nearest_squared(coords),
            (NeighbourSearch::Auto, 2) => {
                grid::nearest_squared(coords, &self.bounds, rho, true, with_order).0
            }
            (NeighbourSearch::Grid, 2) => {
                grid::nearest_squared(coords, &self.bounds, rho, false, with_order).0
            }
            _ => kdtree::nearest_squared(coords, dimension, rho),
        }
    }

    /// M from a squared nearest distance: 0 closer than the resolution.
    fn distance(&self, squared: f64) -> f64 {
        let m = squared.sqrt();
        if m < self.rho { 0.0 } else { m }
    }
}

/// Squared nearest-neighbour distances in the order a search produced
/// them: `squared[p]` belongs to point `order[p]`. Without an order they
/// are in the caller's order, unless the caller did not ask for one (then
/// only their multiset is known, enough for L). A true distance below the
/// resolution may be reported as any value below it, so searches may stop
/// early inside coincident clusters.
#[derive(Debug)]
struct Nearest {
    squared: Vec<f64>,
    order: Option<Vec<u32>>,
}

/// Every pair, as the definition reads.
fn brute_force_squared(coords: &[f64], dimension: usize) -> Nearest {
    let points = || coords.chunks_exact(dimension).enumerate();
    let squared = points()
        .map(|(i, a)| {
            points()
                .filter(|&(j, _)| j != i)
                .map(|(_, b)| kdtree::distance_squared(a, b))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    Nearest {
        squared,
        order: None,
    }
}

/// The power of two that brings `magnitude` near 1 when squared distances
/// of such coordinates could overflow or lose precision to underflow;
/// otherwise 1.
fn exact_prescale(magnitude: f64) -> f64 {
    const LIMIT: f64 = 1.0e120;
    if magnitude > LIMIT || (magnitude > 0.0 && magnitude < 1.0 / LIMIT) {
        f64::powi(2.0, -(magnitude.log2().floor() as i32))
    } else {
        1.0
    }
}

/// The Euclidean norm, without overflow for large components.
fn norm(v: &[f64]) -> f64 {
    let largest = v.iter().fold(0.0f64, |a, &x| a.max(x.abs()));
    if largest == 0.0 || largest == f64::INFINITY {
        return largest;
    }
    largest * v.iter().map(|x| (x / largest).powi(2)).sum::<f64>().sqrt()
}

/// sum M^n / prod(extents), as sum (M/g)^n / prod(extents/g) with g the
/// geometric mean extent, so that neither the box volume nor M^n has to be
/// representable on its own. Compensated (Neumaier) summation keeps 10^7
/// terms accurate to a few rounding units.
fn sum_of_powers(m: impl Iterator<Item = f64>, extents: &[f64]) -> f64 {
    let n = extents.len();
    let log_g = extents.iter().map(|e| e.ln()).sum::<f64>() / n as f64;
    let g = log_g.exp();
    let shape: f64 = extents.iter().map(|e| (e / g).ln()).sum::<f64>().exp();
    let (mut sum, mut compensation) = (0.0f64, 0.0f64);
    for d in m {
        let x = (d / g).powi(n as i32);
        let t = sum + x;
        compensation += if sum >= x {
            (sum - t) + x
        } else {
            (x - t) + sum
        };
        sum = t;
    }
    if sum.is_infinite() {
        return f64::INFINITY;
    }
    (sum + compensation) / shape
}

#[cfg(test)]
mod tests;

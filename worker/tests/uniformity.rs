//! The uniformity metric against what is known about it: exact values on
//! lattices, the Poisson limits of uniform points (with tolerances from the
//! measured spread over seeds), zero for repeated points and periodic
//! orbits, the degenerate and error cases of `docs/model.md` §1, and, as
//! properties, the invariances of L and the agreement of every fast search
//! with the O(k^2) oracle.

use chaoslab_worker::metric::uniformity::{
    AxisScale, MetricError, NeighbourSearch, PointSet, Resolution, Uniformity, UniformityOptions,
    nearest_neighbour_distances, uniformity, uniformity_brute_force, uniformity_with,
};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn l_of(points: &PointSet) -> Uniformity {
    uniformity(points, &UniformityOptions::default()).expect("a valid point set")
}

fn relative_difference(a: f64, b: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / a.abs().max(b.abs())
    }
}

fn uniform(k: usize, dim: usize, seed: u64) -> PointSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    PointSet::new(dim, (0..k * dim).map(|_| rng.random::<f64>()).collect()).expect("finite")
}

/// m points per side, spacing 0.1, in `dim` dimensions.
fn lattice(m: usize, dim: usize) -> PointSet {
    let k = m.pow(dim as u32);
    let coords = (0..k)
        .flat_map(|i| (0..dim).map(move |d| 0.1 * ((i / m.pow(d as u32)) % m) as f64))
        .collect();
    PointSet::new(dim, coords).expect("finite")
}

#[test]
fn lattice_gives_m_over_m_minus_one_to_the_n() {
    for (m, dim) in [(1000, 1), (40, 2), (9, 3)] {
        let u = l_of(&lattice(m, dim));
        let expected = (m as f64 / (m - 1) as f64).powi(dim as i32);
        assert!(
            relative_difference(u.l, expected) < 1e-12,
            "n = {dim}: L = {} expected {expected}",
            u.l
        );
        assert_eq!((u.points, u.dimension), (m.pow(dim as u32), dim));
        assert!(!u.degenerate);
        assert_eq!(u.coincident, 0);
        let side = 0.1 * (m - 1) as f64;
        assert!(relative_difference(u.box_volume, side.powi(dim as i32)) < 1e-12);
    }
}

#[test]
fn uniform_points_in_the_plane_give_one_over_pi() {
    // Measured once over 50 seeds (ChaCha8, seeds 1000..1050, k = 1e5):
    // mean 0.319234, standard deviation 0.000896 (range 0.3168..0.3220).
    // The mean sits 0.0009 above 1/pi from edge effects (docs/model.md section 1: 0.3196 at
    // 1e5). Bound: that bias plus 5 standard deviations.
    let u = l_of(&uniform(100_000, 2, 7));
    let bound = 0.0009 + 5.0 * 0.000896;
    assert!(
        (u.l - std::f64::consts::FRAC_1_PI).abs() < bound,
        "L = {} for 1e5 uniform points",
        u.l
    );
}

#[test]
fn uniform_points_on_a_line_give_one_half() {
    // Measured once over 50 seeds (ChaCha8, seeds 1000..1050, k = 1e5):
    // mean 0.499931, standard deviation 0.001178 (range 0.4974..0.5020).
    let u = l_of(&uniform(100_000, 1, 7));
    assert!((u.l - 0.5).abs() < 5.0 * 0.001178, "L = {}", u.l);
}

#[test]
fn repeated_points_give_zero() {
    let base = uniform(50, 3, 11);
    let rows: Vec<&[f64]> = base.points().flat_map(|p| [p, p, p]).collect();
    let u = l_of(&PointSet::from_rows(rows).expect("valid"));
    assert_eq!(u.l, 0.0);
    assert_eq!(u.coincident, 150);
    assert!(!u.degenerate, "the box has spread; only M is zero");
}

#[test]
fn periodic_orbit_sampled_at_its_period_gives_zero() {
    // Five points of a period-5 orbit, each visited 400 times with a
    // relative round-off error of about 1e-15, as an integrator leaves it.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let cycle = [
        (0.3, 0.1),
        (-0.7, 0.4),
        (0.2, -0.9),
        (1.1, 0.8),
        (-0.4, -0.2),
    ];
    let mut coords = Vec::new();
    for visit in 0..2000 {
        let (x, y): (f64, f64) = cycle[visit % 5];
        for v in [x, y] {
            coords.push(v * (1.0 + 2e-15 * (rng.random::<f64>() - 0.5)));
        }
    }
    let u = l_of(&PointSet::new(2, coords).expect("finite"));
    assert_eq!((u.l, u.coincident, u.degenerate), (0.0, 2000, false));

    // The logistic map in its period-4 window, sampled every iterate after
    // a transient: L = 0 on the iterates and on the delay embedding.
    let mut x: f64 = 0.1;
    let iterates: Vec<f64> = (0..6000)
        .map(|_| {
            x = 3.5 * x * (1.0 - x);
            x
        })
        .skip(4000)
        .collect();
    let line = PointSet::new(1, iterates.clone()).expect("finite");
    assert_eq!(l_of(&line).l, 0.0);
    let embedding: Vec<f64> = iterates.windows(2).flatten().copied().collect();
    let plane = PointSet::new(2, embedding).expect("finite");
    assert_eq!(l_of(&plane).l, 0.0);
}

#[test]
fn sets_without_spread_are_degenerate_with_zero() {
    let same = PointSet::from_rows(vec![vec![2.5, -1.0]; 1000]).expect("valid");
    let u = l_of(&same);
    assert_eq!(
        (u.l, u.degenerate, u.coincident, u.box_volume),
        (0.0, true, 1000, 0.0)
    );

    let line = PointSet::from_rows((0..500).map(|i| [0.01 * f64::from(i), 3.0])).expect("valid");
    for scale in [AxisScale::Raw, AxisScale::Unit] {
        let options = UniformityOptions {
            scale,
            ..UniformityOptions::default()
        };
        let u = uniformity(&line, &options).expect("valid");
        assert_eq!((u.l, u.degenerate), (0.0, true), "{scale:?}");
        assert_eq!(u.coincident, 0, "the points are distinct along the line");
    }

    // Thinner than the resolution (1e-9 of |y| = 3) is no spread either.
    let thin = PointSet::from_rows(
        (0..500).map(|i| [0.01 * f64::from(i), 3.0 + 1e-12 * f64::from(i % 2)]),
    )
    .expect("valid");
    assert!(l_of(&thin).degenerate);
}

#[test]
fn input_errors_carry_where_they_are() {
    let options = UniformityOptions::default();
    let one = PointSet::from_rows([[1.0, 2.0]]).expect("a valid set of one point");
    assert_eq!(
        uniformity(&one, &options),
        Err(MetricError::TooFewPoints { points: 1 })
    );
    assert_eq!(
        PointSet::from_rows(Vec::<Vec<f64>>::new()),
        Err(MetricError::TooFewPoints { points: 0 })
    );
    assert_eq!(
        PointSet::new(2, vec![0.0, 1.0, 2.0, f64::NAN]),
        Err(MetricError::NonFinite { point: 1, axis: 1 })
    );
    assert_eq!(
        PointSet::from_rows([vec![0.0, 1.0], vec![f64::INFINITY, 1.0]]),
        Err(MetricError::NonFinite { point: 1, axis: 0 })
    );
    assert_eq!(
        PointSet::from_rows([vec![0.0, 1.0], vec![1.0, 2.0], vec![3.0]]),
        Err(MetricError::Ragged {
            row: 2,
            expected: 2,
            found: 1
        })
    );
    assert_eq!(
        PointSet::new(3, vec![0.0; 7]),
        Err(MetricError::Ragged {
            row: 2,
            expected: 3,
            found: 1
        })
    );
    assert_eq!(PointSet::new(0, vec![]), Err(MetricError::ZeroDimension));
    assert_eq!(
        PointSet::from_rows([Vec::<f64>::new()]),
        Err(MetricError::ZeroDimension)
    );
    let two = uniform(2, 2, 1);
    for resolution in [
        Resolution::Absolute(-1e-3),
        Resolution::Relative(f64::NAN),
        Resolution::Absolute(f64::INFINITY),
    ] {
        let bad = UniformityOptions {
            resolution,
            ..UniformityOptions::default()
        };
        assert!(matches!(
            uniformity(&two, &bad),
            Err(MetricError::InvalidResolution { .. })
        ));
    }
}

#[test]
fn resolution_decides_which_points_coincide() {
    let points =
        PointSet::from_rows([[0.0, 0.0], [1e-4, 0.0], [1.0, 1.0], [0.0, 1.0]]).expect("valid");
    let at = |resolution| {
        let options = UniformityOptions {
            resolution,
            ..UniformityOptions::default()
        };
        uniformity(&points, &options).expect("valid").coincident
    };
    // rho = |(a, a)| = a sqrt(2): the pair 1e-4 apart merges from a = 1e-4 / sqrt(2).
    assert_eq!(at(Resolution::Absolute(7.0e-5)), 0);
    assert_eq!(at(Resolution::Absolute(7.1e-5)), 2);
    assert_eq!(at(Resolution::Relative(1e-9)), 0);
    assert_eq!(at(Resolution::Relative(7.1e-5)), 2);
}

#[test]
fn unit_scale_is_free_of_units() {
    let raw = uniform(3000, 2, 5);
    let stretched: Vec<f64> = raw
        .points()
        .flat_map(|p| [p[0] * 1.0e3 - 7.0, p[1] * 2.5e-2])
        .collect();
    let stretched = PointSet::new(2, stretched).expect("finite");
    let unit = UniformityOptions {
        scale: AxisScale::Unit,
        ..UniformityOptions::default()
    };
    let a = uniformity(&raw, &unit).expect("valid");
    let b = uniformity(&stretched, &unit).expect("valid");
    assert!(relative_difference(a.l, b.l) < 1e-12, "{} vs {}", a.l, b.l);
    // Raw units see the stretch; the box volume is always raw.
    assert!(relative_difference(l_of(&stretched).l, a.l) > 0.01);
    assert!(relative_difference(b.box_volume, a.box_volume * 25.0) < 1e-9);
}

#[test]
fn results_serialise_with_the_api_field_names() {
    let u = l_of(&lattice(5, 2));
    let json = serde_json::to_value(&u).expect("serialisable");
    for field in [
        "L",
        "points",
        "dimension",
        "box_volume",
        "degenerate",
        "coincident",
        "scale",
    ] {
        assert!(json.get(field).is_some(), "{field} missing from {json}");
    }
    assert_eq!(json["scale"], "raw");
    let back: Uniformity = serde_json::from_value(json).expect("round trip");
    assert_eq!(back, u);

    let options: UniformityOptions =
        serde_json::from_str(r#"{"scale": "unit", "resolution": {"absolute": 0.001}}"#)
            .expect("valid");
    assert_eq!(options.scale, AxisScale::Unit);
    assert_eq!(options.resolution, Resolution::Absolute(0.001));
    let defaults: UniformityOptions = serde_json::from_str("{}").expect("valid");
    assert_eq!(defaults, UniformityOptions::default());
    let points: PointSet = serde_json::from_str("[[0.1, 0.2], [0.3, 0.5]]").expect("valid");
    assert_eq!(points.len(), 2);
    assert!(serde_json::from_str::<PointSet>("[[0.1, 0.2], [0.3]]").is_err());
}

/// A point set of `dim` coordinates shaped to exercise the searches:
/// plain, with repeated points, with tight clusters (dense cells, fine grid
/// levels, outward searches for the points left outside) or mixed.
fn shaped_set(dim: usize) -> impl Strategy<Value = PointSet> {
    (
        prop::collection::vec(prop::collection::vec(-1.0f64..1.0, dim), 2..120),
        0usize..4,
        3i32..13,
        prop::collection::vec(any::<prop::sample::Index>(), 1..40),
    )
        .prop_map(move |(mut rows, shape, exponent, picks)| {
            let n = rows.len();
            if shape & 1 == 1 {
                // Tight cluster: pull some points into a speck 10^-e wide.
                let centre = rows[0].clone();
                let width = 10f64.powi(-exponent);
                for pick in &picks {
                    let row = &mut rows[pick.index(n)];
                    for (x, c) in row.iter_mut().zip(&centre) {
                        *x = c + width * *x;
                    }
                }
            }
            if shape & 2 == 2 {
                // Exact duplicates.
                for pick in &picks {
                    rows.push(rows[pick.index(n)].clone());
                }
            }
            PointSet::from_rows(&rows).expect("finite rows of one length")
        })
}

/// Points at least 0.05 apart in [-1, 1]^dim: far above any resolution, so
/// rounding in a translation or scaling moves L by rounding units only.
fn separated_set(dim: usize) -> impl Strategy<Value = PointSet> {
    prop::collection::vec(prop::collection::vec(-1.0f64..1.0, dim), 2..60)
        .prop_map(|candidates| {
            let mut kept: Vec<Vec<f64>> = Vec::new();
            for c in candidates {
                let far = kept.iter().all(|k| {
                    k.iter().zip(&c).map(|(a, b)| (a - b).powi(2)).sum::<f64>() >= 0.05f64.powi(2)
                });
                if far {
                    kept.push(c);
                }
            }
            kept
        })
        .prop_filter("at least two points", |kept| kept.len() >= 2)
        .prop_map(|kept| PointSet::from_rows(&kept).expect("finite"))
}

fn assert_matches_oracle(
    points: &PointSet,
    options: &UniformityOptions,
) -> Result<(), TestCaseError> {
    let oracle = uniformity_brute_force(points, options).expect("valid");
    let oracle_m =
        nearest_neighbour_distances(points, options, NeighbourSearch::BruteForce).expect("valid");
    for search in [
        NeighbourSearch::Auto,
        NeighbourSearch::Grid,
        NeighbourSearch::KdTree,
    ] {
        let fast = uniformity_with(points, options, search).expect("valid");
        prop_assert!(
            relative_difference(fast.l, oracle.l) <= 1e-12,
            "{search:?}: L = {} vs oracle {}",
            fast.l,
            oracle.l
        );
        prop_assert_eq!(
            (fast.coincident, fast.degenerate, fast.box_volume),
            (oracle.coincident, oracle.degenerate, oracle.box_volume)
        );
        // Every search forms each distance as the oracle does: M agrees
        // exactly, point by point.
        let m = nearest_neighbour_distances(points, options, search).expect("valid");
        prop_assert_eq!(&m, &oracle_m, "{:?}", search);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn fast_searches_match_the_oracle_in_1d(points in shaped_set(1)) {
        assert_matches_oracle(&points, &UniformityOptions::default())?;
    }

    #[test]
    fn fast_searches_match_the_oracle_in_2d(points in shaped_set(2), unit in any::<bool>()) {
        let scale = if unit { AxisScale::Unit } else { AxisScale::Raw };
        assert_matches_oracle(&points, &UniformityOptions { scale, ..UniformityOptions::default() })?;
        // No resolution at all: only exact duplicates coincide.
        let exact = UniformityOptions { resolution: Resolution::Absolute(0.0), ..UniformityOptions::default() };
        assert_matches_oracle(&points, &exact)?;
    }

    #[test]
    fn fast_searches_match_the_oracle_in_3d(points in shaped_set(3)) {
        assert_matches_oracle(&points, &UniformityOptions::default())?;
    }

    #[test]
    fn fast_searches_match_the_oracle_in_4d(points in shaped_set(4)) {
        assert_matches_oracle(&points, &UniformityOptions::default())?;
    }

    #[test]
    fn l_ignores_the_order_of_the_points(
        points in shaped_set(2),
        seed in any::<u64>(),
    ) {
        let mut rows: Vec<Vec<f64>> = points.points().map(<[f64]>::to_vec).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for i in (1..rows.len()).rev() {
            rows.swap(i, rng.random_range(0..=i));
        }
        let shuffled = PointSet::from_rows(&rows).expect("valid");
        let (a, b) = (l_of(&points), l_of(&shuffled));
        prop_assert!(relative_difference(a.l, b.l) <= 1e-12, "{} vs {}", a.l, b.l);
        prop_assert_eq!(a.coincident, b.coincident);
    }

    #[test]
    fn l_ignores_translation(
        (points, offset) in (1usize..=4).prop_flat_map(|dim| (separated_set(dim), prop::collection::vec(-10.0f64..10.0, dim))),
    ) {
        let moved: Vec<f64> = points
            .points()
            .flat_map(|p| p.iter().zip(&offset).map(|(x, t)| x + t).collect::<Vec<_>>())
            .collect();
        let moved = PointSet::new(points.dimension(), moved).expect("finite");
        let (a, b) = (l_of(&points), l_of(&moved));
        prop_assert!(relative_difference(a.l, b.l) <= 1e-12, "{} vs {}", a.l, b.l);
    }

    #[test]
    fn l_ignores_a_common_scaling_of_all_axes(
        points in (1usize..=4).prop_flat_map(separated_set),
        log_factor in -3.0f64..3.0,
    ) {
        let factor = 10f64.powf(log_factor);
        let scaled: Vec<f64> = points.coords().iter().map(|x| x * factor).collect();
        let scaled = PointSet::new(points.dimension(), scaled).expect("finite");
        let (a, b) = (l_of(&points), l_of(&scaled));
        prop_assert!(relative_difference(a.l, b.l) <= 1e-12, "{} vs {}", a.l, b.l);
    }
}

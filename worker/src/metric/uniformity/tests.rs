//! Unit tests of the internals: which path the 2-D planner takes, and that
//! each path agrees with the oracle on sets built to force it. The public
//! behaviour (known values of L, invariances, errors) is tested in
//! `worker/tests/uniformity.rs`.

use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The grid's report and its distances in the caller's order, checked
/// against the oracle point by point.
fn grid_report(points: &PointSet, options: &UniformityOptions, fallback: bool) -> grid::Report {
    let p = Prepared::new(points, options).expect("valid test set");
    let (nearest, report) = grid::nearest_squared(&p.coords, &p.bounds, p.rho, fallback, true);
    let order = nearest.order.expect("asked for the order");
    let mut fast = vec![0.0; order.len()];
    for (&i, &d) in order.iter().zip(&nearest.squared) {
        fast[i as usize] = p.distance(d);
    }
    let oracle = nearest_neighbour_distances(points, options, NeighbourSearch::BruteForce)
        .expect("valid test set");
    assert_eq!(fast, oracle, "grid and oracle disagree ({report:?})");
    report
}

fn henon(k: usize) -> PointSet {
    let (mut x, mut y) = (0.1, 0.1);
    let mut coords = Vec::with_capacity(2 * k);
    for step in 0..k + 1000 {
        (x, y) = (1.0 - 1.4 * x * x + y, 0.3 * x);
        if step >= 1000 {
            coords.extend([x, y]);
        }
    }
    PointSet::new(2, coords).expect("finite orbit")
}

fn uniform(k: usize, seed: u64) -> PointSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    PointSet::new(2, (0..2 * k).map(|_| rng.random::<f64>()).collect()).expect("finite")
}

#[test]
fn planner_uses_a_grid_for_an_attractor_and_for_uniform_points() {
    let options = UniformityOptions::default();
    let henon = grid_report(&henon(8_000), &options, true);
    let uniform = grid_report(&uniform(8_000, 1), &options, true);
    let (Some(h), Some(u)) = (henon.level, uniform.level) else {
        panic!("the grid should win: {henon:?} {uniform:?}");
    };
    // The attractor is curve-like: at the level chosen its cells are more
    // crowded than a uniform set's, i.e. the chosen cell is larger relative
    // to the point count. Both levels are far from the finest.
    assert!(h > 5 && u > 5, "{h} {u}");
}

#[test]
fn planner_falls_back_to_the_kd_tree_for_a_dense_cluster_in_a_sparse_set() {
    // 4000 points in a speck 1e-6 wide (distinct at the resolution used) and
    // 400 spread over the unit square: any one grid is either quadratic in
    // the speck or searches far outward for the spread points.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut coords = Vec::new();
    for _ in 0..4000 {
        coords.extend([
            0.5 + 1e-6 * rng.random::<f64>(),
            0.5 + 1e-6 * rng.random::<f64>(),
        ]);
    }
    for _ in 0..400 {
        coords.extend([rng.random::<f64>(), rng.random::<f64>()]);
    }
    let points = PointSet::new(2, coords).expect("finite");
    let options = UniformityOptions {
        resolution: Resolution::Absolute(1e-15),
        ..UniformityOptions::default()
    };
    let report = grid_report(&points, &options, true);
    assert_eq!(report.level, None, "{report:?}");
    // Forced onto the grid, the same set still gives the oracle's answer.
    let forced = grid_report(&points, &options, false);
    assert!(forced.level.is_some());
}

#[test]
fn points_far_from_their_block_search_outward() {
    // Two dense patches far apart and a few isolated points between them:
    // the patches set a fine level, so the isolated points find their
    // neighbours only beyond their 3x3 block.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut coords = Vec::new();
    for corner in [0.0, 0.9] {
        for _ in 0..3000 {
            coords.extend([
                corner + 0.1 * rng.random::<f64>(),
                corner + 0.1 * rng.random::<f64>(),
            ]);
        }
    }
    for t in [0.3, 0.45, 0.6, 0.62] {
        coords.extend([t, 1.0 - t]);
    }
    let points = PointSet::new(2, coords).expect("finite");
    let report = grid_report(&points, &UniformityOptions::default(), false);
    assert!(report.outward >= 4, "{report:?}");
}

#[test]
fn coincident_points_are_found_from_the_finest_cells() {
    // A period-2 orbit: 2 x 5000 copies with round-off jitter.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut coords = Vec::new();
    for i in 0..10_000 {
        let (x, y): (f64, f64) = if i % 2 == 0 { (0.3, 0.7) } else { (-0.9, 0.2) };
        let jitter = |rng: &mut ChaCha8Rng| 1.0 + 1e-15 * (rng.random::<f64>() - 0.5);
        coords.extend([x * jitter(&mut rng), y * jitter(&mut rng)]);
    }
    let points = PointSet::new(2, coords).expect("finite");
    let report = grid_report(&points, &UniformityOptions::default(), true);
    assert!(report.level.is_some());
    // A jittered copy can sit alone across a finest-cell boundary; it is
    // then found coincident by its search instead.
    assert!(report.coincident >= 9_990, "{report:?}");
    assert_eq!(report.outward, 0);
}

#[test]
fn kd_tree_handles_a_block_of_identical_points() {
    let mut coords = [1.0, 2.0, 3.0].repeat(300);
    coords.extend([1.5, 2.0, 3.0, 9.0, 9.0, 9.0]);
    let points = PointSet::new(3, coords).expect("finite");
    let options = UniformityOptions {
        resolution: Resolution::Absolute(0.0),
        ..UniformityOptions::default()
    };
    let fast = nearest_neighbour_distances(&points, &options, NeighbourSearch::KdTree);
    let oracle = nearest_neighbour_distances(&points, &options, NeighbourSearch::BruteForce);
    assert_eq!(fast, oracle);
    let m = fast.expect("valid");
    assert_eq!(m[..300], [0.0; 300]);
    assert_eq!(m[300], 0.5);
}

#[test]
fn extreme_magnitudes_are_prescaled_exactly() {
    let base = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.5, 0.25];
    let reference = uniformity(
        &PointSet::new(2, base.to_vec()).expect("finite"),
        &UniformityOptions::default(),
    )
    .expect("valid");
    for scale in [1e-300, 1e-200, 1e200, 1e300] {
        let scaled: Vec<f64> = base.iter().map(|x| x * scale).collect();
        let u = uniformity(
            &PointSet::new(2, scaled).expect("finite"),
            &UniformityOptions::default(),
        )
        .expect("valid");
        assert!(u.l.is_finite());
        assert!(
            (u.l - reference.l).abs() <= 1e-14 * reference.l,
            "{scale}: {} vs {}",
            u.l,
            reference.l
        );
    }
    assert_eq!(exact_prescale(1.0), 1.0);
    assert_eq!(exact_prescale(0.0), 1.0);
    let p = exact_prescale(3.0e200);
    assert_eq!(p.log2().fract(), 0.0, "a power of two");
    assert!((1.0..2.0).contains(&(3.0e200 * p)));
}

#[test]
fn sum_of_powers_survives_awkward_boxes() {
    // A box 1e-150 by 1e150: its volume is 1, but neither side squared is
    // representable next to the other.
    let extents = [1e-150, 1e150];
    let l = sum_of_powers([1e-150, 2e-150].into_iter(), &extents);
    assert!((l - 5e-300).abs() <= 1e-312, "{l}");
    assert_eq!(
        sum_of_powers([f64::MAX, f64::MAX].into_iter(), &[1.0, 1.0]),
        f64::INFINITY
    );
    assert_eq!(sum_of_powers([0.0, 0.0].into_iter(), &[2.0]), 0.0);
}

#[test]
fn norm_does_not_overflow() {
    assert_eq!(norm(&[3.0, 4.0]), 5.0);
    assert_eq!(norm(&[0.0, 0.0]), 0.0);
    assert!((norm(&[3e300, 4e300]) - 5e300).abs() <= 1e285);
}

#[test]
fn an_l_past_the_largest_double_is_refused_not_infinite() {
    // Found by the uniformity fuzzer: 4-D, one axis 1e-320 thick and
    // another spread over 1e154, raw units.
    let coords = vec![
        1.0000003278255463,
        1.1383e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        8.079e-320,
        6.953355807915794e-309,
        5.29462817e-315,
        5.29462817e-315,
        5.29462817e-315,
        5.29462817e-315,
        5.29462817e-315,
        5.29462817e-315,
        5.37751863e-315,
        3.0517578125e-05,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        -2.6815615859885194e+154,
        -2.681561585988557e+154,
    ];
    let points = PointSet::new(4, coords).expect("finite");
    let raw = UniformityOptions::default();
    assert_eq!(uniformity(&points, &raw), Err(MetricError::Unrepresentable));
    assert_eq!(
        uniformity_brute_force(&points, &raw),
        Err(MetricError::Unrepresentable)
    );
    let unit = UniformityOptions {
        scale: AxisScale::Unit,
        ..UniformityOptions::default()
    };
    let l = uniformity(&points, &unit)
        .expect("unit-free L is representable")
        .l;
    assert!(l.is_finite() && l >= 0.0, "{l}");
}

//! Axis ranges, tick positions and number labels.
//!
//! plotters picks its own tick positions and prints them with as many
//! digits as the float happens to have (`0.30000000000000004`). Figures here
//! choose the ticks themselves, at 1, 2 or 5 times a power of ten, and print
//! every tick of one axis with the same number of decimals, switching to a
//! shared scientific form for very small or very large magnitudes, so an
//! axis reads like one drawn by hand.

/// A closed data range widened for drawing: padded on both sides, and
/// given a width when all values are equal (a periodic orbit's L is 0 at
/// every point).
pub(crate) fn padded(lo: f64, hi: f64, fraction: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    let widened = if span > 0.0 && span > hi.abs().max(lo.abs()) * 1e-12 {
        (lo - span * fraction, hi + span * fraction)
    } else {
        let half = if lo == 0.0 { 0.5 } else { lo.abs() * 0.05 };
        (lo - half, hi + half)
    };
    // Near the ends of the f64 range, or below its normal numbers, there
    // is nothing sensible to draw; an arbitrary axis beats a panic.
    let usable = |x: f64| x.is_finite() && (x == 0.0 || x.abs() > 1e-290);
    if usable(widened.0) && usable(widened.1) && usable(widened.1 - widened.0) {
        widened
    } else {
        (0.0, 1.0)
    }
}

/// The bounds of the finite values, if any.
pub(crate) fn bounds(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// Ticks inside `[lo, hi]`, about `target` of them, and their labels.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Ticks {
    pub values: Vec<f64>,
    pub labels: Vec<String>,
}

impl Ticks {
    pub fn new(lo: f64, hi: f64, target: usize, integer: bool) -> Self {
        let target = target.max(2) as f64;
        let raw = (hi - lo) / target;
        if !(raw.is_normal() && raw > 0.0) {
            return Self {
                values: Vec::new(),
                labels: Vec::new(),
            };
        }
        let exponent = raw.log10().floor();
        let magnitude = 10f64.powf(exponent);
        // The step whose ticks inside the range come closest in number to
        // the target; on a tie, the finer one.
        let count = |m: f64| {
            let step = m * magnitude;
            ((hi / step + 1e-9).floor() - (lo / step - 1e-9).ceil() + 1.0).max(0.0)
        };
        let multiple = [1.0, 2.0, 5.0, 10.0]
            .into_iter()
            .min_by(|a, b| {
                (count(*a) - target)
                    .abs()
                    .total_cmp(&(count(*b) - target).abs())
            })
            .unwrap_or(1.0);
        let (mut step, mut k) = (multiple * magnitude, exponent as i32);
        if multiple == 10.0 {
            k += 1;
        }
        if integer && step < 1.0 {
            (step, k) = (1.0, 0);
        }
        let first = (lo / step - 1e-9).ceil() as i64;
        // The chosen step gives about `target` ticks; the cap only guards
        // against float trouble.
        let last = ((hi / step + 1e-9).floor() as i64).min(first + 100);
        let values: Vec<f64> = (first..=last)
            .map(|i| {
                let v = i as f64 * step;
                if v == 0.0 { 0.0 } else { v }
            })
            .collect();
        let biggest = values.iter().fold(0f64, |m, v| m.max(v.abs()));
        let scientific = biggest >= 1e5 || (biggest > 0.0 && biggest < 1e-3);
        let labels = values
            .iter()
            .map(|&v| {
                if scientific && v != 0.0 {
                    let top = biggest.log10().floor() as i32;
                    format!("{:.*e}", (top - k).max(0) as usize, v)
                } else if scientific {
                    "0".to_string()
                } else {
                    format!("{:.*}", (-k).max(0) as usize, v)
                }
            })
            .collect();
        Self { values, labels }
    }

    /// The label of a tick value (one of `values`).
    pub fn label(&self, value: f64) -> String {
        self.values
            .iter()
            .zip(&self.labels)
            .min_by(|a, b| (a.0 - value).abs().total_cmp(&(b.0 - value).abs()))
            .map(|(_, label)| label.clone())
            .unwrap_or_default()
    }
}

/// A number for a title or a legend: four significant digits.
pub(crate) fn significant(value: f64) -> String {
    if value == 0.0 {
        return "0".to_string();
    }
    let magnitude = value.abs().log10().floor() as i32;
    if !(-3..5).contains(&magnitude) {
        return format!("{value:.3e}");
    }
    let decimals = (3 - magnitude).max(0) as usize;
    let text = format!("{value:.decimals$}");
    if text.contains('.') {
        text.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        text
    }
}

/// An axis title: the name with its unit, the unit left out when the
/// quantity is dimensionless (unit `1`), as in the paper's figures.
pub(crate) fn quantity(name: &str, unit: &str) -> String {
    if unit.is_empty() || unit == "1" {
        name.to_string()
    } else {
        format!("{name} ({unit})")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_fall_on_round_numbers_with_one_format_per_axis() {
        let t = Ticks::new(-0.05, 1.05, 5, false);
        assert_eq!(t.labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        let t = Ticks::new(37.0, 403.0, 6, false);
        assert_eq!(
            t.labels,
            ["50", "100", "150", "200", "250", "300", "350", "400"]
        );
        let t = Ticks::new(0.0, 2.5e-6, 5, false);
        assert_eq!(t.labels[..3], ["0", "5.0e-7", "1.0e-6"]);
        let t = Ticks::new(-0.4, 9.4, 5, true);
        assert_eq!(t.labels, ["0", "2", "4", "6", "8"]);
        let t = Ticks::new(0.0, 3.0, 10, true);
        assert_eq!(t.values, [0.0, 1.0, 2.0, 3.0]);
    }

    #[test]
    fn degenerate_ranges_get_a_width() {
        assert_eq!(padded(0.0, 0.0, 0.05), (-0.5, 0.5));
        let (lo, hi) = padded(2.0, 2.0, 0.05);
        assert!(lo < 2.0 && hi > 2.0);
        assert_eq!(padded(0.0, 10.0, 0.1), (-1.0, 11.0));
        assert_eq!(padded(f64::MIN, f64::MAX, 0.1), (0.0, 1.0));
        assert!(Ticks::new(0.0, 0.0, 5, false).values.is_empty());
    }

    #[test]
    fn titles_use_four_significant_digits() {
        assert_eq!(significant(0.297_208_218_861_652_6), "0.2972");
        assert_eq!(significant(2.903_592_386_980_520_4e-6), "2.904e-6");
        assert_eq!(significant(0.0), "0");
        assert_eq!(significant(1200.0), "1200");
        assert_eq!(quantity("x4_dot", "m/s"), "x4_dot (m/s)");
        assert_eq!(quantity("r", "1"), "r");
    }
}

//! Arithmetic written once for one trajectory or for several in SIMD lanes.
//!
//! A sweep's points do the same arithmetic on different numbers, so the
//! five-bar's right-hand side is written once over a [`Real`]: `f64` for
//! one simulation, [`Lanes`] for `W` independent ones side by side. A lane
//! does exactly the operations the scalar path does, in the same order, so
//! its result is the scalar result bit for bit, whichever lane or batch a
//! point ran in. That rules out fused multiply-adds (Rust never contracts
//! `a * b + c` by itself, so neither path has them) and library functions
//! whose vector and scalar versions round differently: the sines and
//! cosines come from [`sin_cos`], one branch-free polynomial evaluation
//! that both paths call, rather than from the C library.
//!
//! [`Lanes`] is a plain array with element-wise operators, which LLVM turns
//! into SSE2 vector instructions on any x86-64, and into AVX2 ones in the
//! copy of the lane kernels that [`dispatch::vectorised`] runs where the
//! CPU has AVX2; every operator is `#[inline(always)]` so that it is
//! compiled into that copy. Since no operation is fused, the vector width
//! never changes a bit.
//!
//! Nothing here names a model or a solver: the traits written over
//! [`Real`] that the models implement (`integrate::lanes::LaneModel` for
//! flows, `integrate::LaneMap` for maps) sit in the solver layer, above
//! this arithmetic.

use std::ops::{Add, Div, Mul, Neg, Sub};

pub mod dispatch;

/// The number type the lane-generic models compute with.
pub trait Real:
    Copy
    + std::fmt::Debug
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// Lanes in one value.
    const WIDTH: usize;
    /// The same number in every lane.
    fn splat(value: f64) -> Self;
    /// Lane `lane`'s number.
    fn lane(self, lane: usize) -> f64;
    /// Lane i's number is `f(i)`.
    fn from_fn(f: impl Fn(usize) -> f64) -> Self;
    fn abs(self) -> Self;
    fn max(self, other: Self) -> Self;
    fn tanh(self) -> Self;
    /// [`sin_cos`] lane by lane.
    fn sin_cos(self) -> (Self, Self);
    /// Bit `i` set where lane `i` of `self` exceeds `other` (false for NaN).
    fn gt_mask(self, other: Self) -> u32;
    /// Bit `i` set where lane `i` is not zero.
    fn nonzero_mask(self) -> u32;
    /// Bit `i` set where |lane i| <= `limit` (clear for NaN).
    #[inline(always)]
    fn bounded_mask(self, limit: f64) -> u32 {
        Self::splat(limit.next_up()).gt_mask(self.abs())
    }
    /// Lane by lane: `when_set` where bit `i` of `mask` is set, else
    /// `otherwise`.
    fn select(mask: u32, when_set: Self, otherwise: Self) -> Self;
    /// The mask with every lane set.
    fn all_mask() -> u32 {
        if Self::WIDTH >= 32 {
            u32::MAX
        } else {
            (1u32 << Self::WIDTH) - 1
        }
    }
}

impl Real for f64 {
    const WIDTH: usize = 1;
    #[inline(always)]
    fn splat(value: f64) -> Self {
        value
    }
    #[inline(always)]
    fn lane(self, _lane: usize) -> f64 {
        self
    }
    #[inline(always)]
    fn from_fn(f: impl Fn(usize) -> f64) -> Self {
        f(0)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        f64::max(self, other)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    #[inline(always)]
    fn sin_cos(self) -> (Self, Self) {
        sin_cos(self)
    }
    #[inline(always)]
    fn gt_mask(self, other: Self) -> u32 {
        u32::from(self > other)
    }
    #[inline(always)]
    fn nonzero_mask(self) -> u32 {
        u32::from(self != 0.0)
    }
    #[inline(always)]
    fn select(mask: u32, when_set: Self, otherwise: Self) -> Self {
        if mask & 1 != 0 { when_set } else { otherwise }
    }
}

/// `W` independent numbers computed side by side (W <= 32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lanes<const W: usize>(pub [f64; W]);

macro_rules! lane_operator {
    ($trait:ident, $method:ident, $op_assign:tt) => {
        impl<const W: usize> $trait for Lanes<W> {
            type Output = Self;
            #[inline(always)]
            fn $method(self, rhs: Self) -> Self {
                let mut out = self.0;
                for (o, r) in out.iter_mut().zip(rhs.0) {
                    *o $op_assign r;
                }
                Lanes(out)
            }
        }
    };
}

lane_operator!(Add, add, +=);
lane_operator!(Sub, sub, -=);
lane_operator!(Mul, mul, *=);
lane_operator!(Div, div, /=);

impl<const W: usize> Neg for Lanes<W> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        Lanes(self.0.map(|v| -v))
    }
}

impl<const W: usize> Lanes<W> {
    #[inline(always)]
    fn map(self, f: impl Fn(f64) -> f64) -> Self {
        Lanes(self.0.map(f))
    }
}

impl<const W: usize> Real for Lanes<W> {
    const WIDTH: usize = W;
    #[inline(always)]
    fn splat(value: f64) -> Self {
        Lanes([value; W])
    }
    #[inline(always)]
    fn lane(self, lane: usize) -> f64 {
        self.0[lane]
    }
    #[inline(always)]
    fn from_fn(f: impl Fn(usize) -> f64) -> Self {
        Lanes(std::array::from_fn(f))
    }
    #[inline(always)]
    fn abs(self) -> Self {
        self.map(f64::abs)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        let mut out = self.0;
        for (o, r) in out.iter_mut().zip(other.0) {
            *o = o.max(r);
        }
        Lanes(out)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        self.map(f64::tanh)
    }
    #[inline(always)]
    fn sin_cos(self) -> (Self, Self) {
        let mut s = [0.0; W];
        let mut c = [0.0; W];
        if self.0.iter().all(|x| x.abs() <= REDUCTION_LIMIT) {
            // Branch-free per lane: this loop vectorises.
            for i in 0..W {
                (s[i], c[i]) = sin_cos_reduced(self.0[i]);
            }
        } else {
            for i in 0..W {
                (s[i], c[i]) = sin_cos(self.0[i]);
            }
        }
        (Lanes(s), Lanes(c))
    }
    #[inline(always)]
    fn gt_mask(self, other: Self) -> u32 {
        let mut mask = 0;
        for i in 0..W {
            mask |= u32::from(self.0[i] > other.0[i]) << i;
        }
        mask
    }
    #[inline(always)]
    fn nonzero_mask(self) -> u32 {
        let mut mask = 0;
        for i in 0..W {
            mask |= u32::from(self.0[i] != 0.0) << i;
        }
        mask
    }
    #[inline(always)]
    fn select(mask: u32, when_set: Self, otherwise: Self) -> Self {
        let mut out = otherwise.0;
        for (i, o) in out.iter_mut().enumerate() {
            if mask >> i & 1 != 0 {
                *o = when_set.0[i];
            }
        }
        Lanes(out)
    }
}

/// Arguments up to 2^20 pi/2 are reduced by the three-part Cody-Waite
/// reduction of [`sin_cos_reduced`]; beyond it (a crank angle after some
/// 50,000 revolutions), and for NaN and infinities, the C library's.
pub const REDUCTION_LIMIT: f64 = 1.6e6;

/// sin x and cos x, within one ulp of the correctly rounded values
/// (fdlibm's kernels after fdlibm's medium-range reduction, done to 151
/// bits without the branch that decides whether that is needed). Used by
/// the scalar and the lane paths alike, so that both round the same.
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    if x.abs() <= REDUCTION_LIMIT {
        sin_cos_reduced(x)
    } else {
        x.sin_cos()
    }
}

// fdlibm's (musl's __rem_pio2.c) split of pi/2 into 33-bit parts and tails.
const INV_PIO2: f64 = f64::from_bits(0x3FE4_5F30_6DC9_C883);
const PIO2_1: f64 = f64::from_bits(0x3FF9_21FB_5440_0000);
const PIO2_2: f64 = f64::from_bits(0x3DD0_B461_1A60_0000);
const PIO2_3: f64 = f64::from_bits(0x3BA3_198A_2E00_0000);
const PIO2_3T: f64 = f64::from_bits(0x397B_839A_2520_49C1);
/// 1.5 * 2^52: adding it rounds to an integer held in the low mantissa bits.
const TO_INT: f64 = 6_755_399_441_055_744.0;

// fdlibm's __kernel_sin and __kernel_cos on [-pi/4, pi/4].
const S1: f64 = f64::from_bits(0xBFC5_5555_5555_5549);
const S2: f64 = f64::from_bits(0x3F81_1111_1110_F8A6);
const S3: f64 = f64::from_bits(0xBF2A_01A0_19C1_61D5);
const S4: f64 = f64::from_bits(0x3EC7_1DE3_57B1_FE7D);
const S5: f64 = f64::from_bits(0xBE5A_E5E6_8A2B_9CEB);
const S6: f64 = f64::from_bits(0x3DE5_D93A_5ACF_D57C);
const C1: f64 = f64::from_bits(0x3FA5_5555_5555_554C);
const C2: f64 = f64::from_bits(0xBF56_C16C_16C1_5177);
const C3: f64 = f64::from_bits(0x3EFA_01A0_19CB_1590);
const C4: f64 = f64::from_bits(0xBE92_7E4F_809C_52AD);
const C5: f64 = f64::from_bits(0x3E21_EE9E_BDB4_B1C4);
const C6: f64 = f64::from_bits(0xBDA8_FAE9_BE88_38D4);

/// a - b as the rounded difference and its exact error (Knuth's two-sum).
#[inline(always)]
fn two_difference(a: f64, b: f64) -> (f64, f64) {
    let s = a - b;
    let a_part = s + b;
    let b_part = s - a_part;
    (s, (a - a_part) - (b + b_part))
}

/// [`sin_cos`] for |x| <= [`REDUCTION_LIMIT`], without a branch.
#[inline(always)]
fn sin_cos_reduced(x: f64) -> (f64, f64) {
    // n = round(x 2/pi); its low two bits pick the quadrant.
    let shifted = x * INV_PIO2 + TO_INT;
    let n = shifted - TO_INT;
    let quadrant = shifted.to_bits();
    // x - n pi/2 as y0 + y1, in three rounds: n (|n| < 2^20) times a
    // 33-bit part of pi/2 is exact, each subtraction's rounding error is
    // kept by a two-sum.
    let r1 = x - n * PIO2_1;
    let (r2, d2) = two_difference(r1, n * PIO2_2);
    let (r3, d3) = two_difference(r2, n * PIO2_3);
    let w = n * PIO2_3T - d3 - d2;
    let y0 = r3 - w;
    let y1 = (r3 - y0) - w;
    // Kernels, with the reduction's tail y1.
    let z = y0 * y0;
    let zz = z * z;
    let rs = S2 + z * (S3 + z * S4) + z * zz * (S5 + z * S6);
    let v = z * y0;
    let sin = y0 - ((z * (0.5 * y1 - v * rs) - y1) - v * S1);
    let rc = z * (C1 + z * (C2 + z * C3)) + zz * zz * (C4 + z * (C5 + z * C6));
    let hz = 0.5 * z;
    let one_minus = 1.0 - hz;
    let cos = one_minus + (((1.0 - one_minus) - hz) + (z * rc - y0 * y1));
    // Quadrant q: (sin, cos) = (s, c), (c, -s), (-s, -c), (-c, s).
    let swap = quadrant & 1 != 0;
    let (s, c) = if swap { (cos, sin) } else { (sin, cos) };
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = ((quadrant + 1) & 2) << 62;
    (
        f64::from_bits(s.to_bits() ^ sin_sign),
        f64::from_bits(c.to_bits() ^ cos_sign),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Distance in units in the last place (of the reference).
    fn ulps(value: f64, reference: f64) -> f64 {
        let ulp = f64::from_bits(reference.abs().to_bits() + 1) - reference.abs();
        (value - reference).abs() / ulp
    }

    fn check(x: f64) {
        let (s, c) = sin_cos(x);
        let (rs, rc) = x.sin_cos();
        assert!(ulps(s, rs) <= 1.0, "sin({x:e}) = {s:e}, libm {rs:e}");
        assert!(ulps(c, rc) <= 1.0, "cos({x:e}) = {c:e}, libm {rc:e}");
    }

    #[test]
    fn agrees_with_the_c_library_at_the_quadrant_edges() {
        for k in -40..=40 {
            let edge = k as f64 * std::f64::consts::FRAC_PI_4;
            for x in [edge, edge + 1e-9, edge - 1e-9, edge * (1.0 + 1e-15)] {
                check(x);
            }
        }
        for x in [0.0, -0.0, 1e-300, 1e-8, 0.5, 3.0, 1e3, 1e6, 1.5e6, -1.5e6] {
            check(x);
        }
        assert_eq!(sin_cos(-0.0).0.to_bits(), (-0.0f64).to_bits());
        assert!(sin_cos(f64::NAN).0.is_nan() && sin_cos(f64::INFINITY).1.is_nan());
        assert_eq!(sin_cos(1e7), 1e7f64.sin_cos());
    }

    proptest! {
        #[test]
        fn within_one_ulp_of_the_c_library(x in -1.6e6f64..1.6e6, small in -7.0f64..7.0) {
            check(x);
            check(small);
        }

        #[test]
        fn lanes_equal_the_scalar_function(xs in proptest::array::uniform4(-2e6f64..2e6)) {
            let (s, c) = Lanes(xs).sin_cos();
            for (i, x) in xs.iter().enumerate() {
                let (ss, sc) = sin_cos(*x);
                prop_assert_eq!(s.0[i].to_bits(), ss.to_bits());
                prop_assert_eq!(c.0[i].to_bits(), sc.to_bits());
            }
        }
    }
}

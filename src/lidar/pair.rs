//! Two `f64` lanes with lane-wise arithmetic, for the passes over the points of eqn 29 that
//! keep interleaved accumulators. With SSE2 (part of the x86_64 baseline) a pair is one
//! register and a pair of divisions costs what one scalar division does; the compiler does not
//! pair the lanes by itself (its cost model keeps the divisions scalar). Elsewhere a pair is two
//! scalars. Each lane is an ordinary IEEE operation either way (no fused multiply-add, no
//! reassociation), so results are those of the scalar code, bit for bit (tested below).

use std::ops::{Add, AddAssign, Div, Mul, Sub};

// SAFETY (every `unsafe` in `imp`): these SSE2 intrinsics require only that SSE2 be available,
// which the `cfg` guarantees at compile time; they take no pointers and touch no memory.
#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
mod imp {
    use std::arch::x86_64::*;

    #[derive(Debug, Clone, Copy)]
    pub struct F2(__m128d);

    impl F2 {
        #[inline(always)]
        pub fn new(l0: f64, l1: f64) -> Self {
            Self(unsafe { _mm_set_pd(l1, l0) })
        }
        #[inline(always)]
        pub fn lanes(self) -> [f64; 2] {
            unsafe {
                [
                    _mm_cvtsd_f64(self.0),
                    _mm_cvtsd_f64(_mm_unpackhi_pd(self.0, self.0)),
                ]
            }
        }
        #[inline(always)]
        pub fn add(self, o: Self) -> Self {
            Self(unsafe { _mm_add_pd(self.0, o.0) })
        }
        #[inline(always)]
        pub fn sub(self, o: Self) -> Self {
            Self(unsafe { _mm_sub_pd(self.0, o.0) })
        }
        #[inline(always)]
        pub fn mul(self, o: Self) -> Self {
            Self(unsafe { _mm_mul_pd(self.0, o.0) })
        }
        #[inline(always)]
        pub fn div(self, o: Self) -> Self {
            Self(unsafe { _mm_div_pd(self.0, o.0) })
        }
        /// Ordered `>` (false with a NaN), as the scalar `>`.
        #[inline(always)]
        pub fn gt_any(self, o: Self) -> bool {
            unsafe { _mm_movemask_pd(_mm_cmpgt_pd(self.0, o.0)) != 0 }
        }
    }
}

#[cfg(not(all(target_arch = "x86_64", target_feature = "sse2")))]
mod imp {
    #[derive(Debug, Clone, Copy)]
    pub struct F2([f64; 2]);

    impl F2 {
        #[inline(always)]
        pub fn new(l0: f64, l1: f64) -> Self {
            Self([l0, l1])
        }
        #[inline(always)]
        pub fn lanes(self) -> [f64; 2] {
            self.0
        }
        #[inline(always)]
        pub fn add(self, o: Self) -> Self {
            Self([self.0[0] + o.0[0], self.0[1] + o.0[1]])
        }
        #[inline(always)]
        pub fn sub(self, o: Self) -> Self {
            Self([self.0[0] - o.0[0], self.0[1] - o.0[1]])
        }
        #[inline(always)]
        pub fn mul(self, o: Self) -> Self {
            Self([self.0[0] * o.0[0], self.0[1] * o.0[1]])
        }
        #[inline(always)]
        pub fn div(self, o: Self) -> Self {
            Self([self.0[0] / o.0[0], self.0[1] / o.0[1]])
        }
        #[inline(always)]
        pub fn gt_any(self, o: Self) -> bool {
            self.0[0] > o.0[0] || self.0[1] > o.0[1]
        }
    }
}

/// Lanes `[0]`, `[1]`.
#[derive(Debug, Clone, Copy)]
pub struct F2(imp::F2);

impl F2 {
    #[inline(always)]
    pub fn splat(v: f64) -> Self {
        Self(imp::F2::new(v, v))
    }

    /// Lanes `v[2h]`, `v[2h + 1]`.
    #[inline(always)]
    pub fn at(v: &[f64], h: usize) -> Self {
        Self(imp::F2::new(v[2 * h], v[2 * h + 1]))
    }

    #[inline(always)]
    pub fn lanes(self) -> [f64; 2] {
        self.0.lanes()
    }

    /// Whether `self > o` in some lane (a NaN lane compares false, as with scalars).
    #[inline(always)]
    pub fn gt_any(self, o: F2) -> bool {
        self.0.gt_any(o.0)
    }
}

impl Default for F2 {
    fn default() -> Self {
        Self::splat(0.0)
    }
}

macro_rules! lanewise {
    ($tr:ident, $f:ident) => {
        impl $tr for F2 {
            type Output = F2;
            #[inline(always)]
            fn $f(self, o: F2) -> F2 {
                F2(self.0.$f(o.0))
            }
        }
    };
}

lanewise!(Add, add);
lanewise!(Sub, sub);
lanewise!(Mul, mul);
lanewise!(Div, div);

impl AddAssign for F2 {
    #[inline(always)]
    fn add_assign(&mut self, o: F2) {
        *self = *self + o;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_are_scalar_operations() {
        let (a, b) = (F2::at(&[0.1, -3.7], 0), F2::at(&[7.3, 1e-300], 0));
        assert_eq!((a + b).lanes(), [0.1 + 7.3, -3.7 + 1e-300]);
        assert_eq!((a - b).lanes(), [0.1 - 7.3, -3.7 - 1e-300]);
        assert_eq!((a * b).lanes(), [0.1 * 7.3, -3.7 * 1e-300]);
        assert_eq!((a / b).lanes(), [0.1 / 7.3, -3.7 / 1e-300]);
        assert_eq!(F2::at(&[1.0, 2.0, 3.0, 4.0], 1).lanes(), [3.0, 4.0]);
        assert_eq!(F2::splat(f64::NAN).lanes().map(f64::is_nan), [true, true]);
        let pair = |a: f64, b: f64| F2::at(&[a, b], 0);
        assert!(pair(1.0, 0.0).gt_any(pair(0.0, 0.0)) && pair(0.0, 1.0).gt_any(pair(0.0, 0.0)));
        assert!(!pair(0.0, 0.0).gt_any(pair(0.0, 0.0)));
        assert!(!pair(f64::NAN, f64::NAN).gt_any(pair(0.0, 0.0)));
        assert!(!pair(0.0, 0.0).gt_any(pair(f64::NAN, f64::NAN)));
    }
}

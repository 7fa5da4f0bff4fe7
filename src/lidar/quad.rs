//! Four `f64` lanes on AVX (x86_64, chosen at run time: the baseline target has only SSE2), for
//! the weighted sums of eqn 29 ([`super::fit`]): the four interleaved accumulators that
//! [`super::pair::F2`] holds as two pairs are one register here, so a group of four points is
//! one packed division and half the instructions, with no accumulator spilled. Each lane is an
//! ordinary IEEE operation (no fused multiply-add), so the sums are those of the two-pair code,
//! bit for bit (tested in `fit`).

use std::arch::x86_64::*;

/// Lanes `[0]` to `[3]`. Every method needs AVX: call them only from code compiled with it.
#[derive(Debug, Clone, Copy)]
pub struct F4(__m256d);

impl F4 {
    #[inline]
    #[target_feature(enable = "avx")]
    pub fn load(v: &[f64; 4]) -> Self {
        // SAFETY: `v` is four readable f64; AVX is enabled for this function
        Self(unsafe { _mm256_loadu_pd(v.as_ptr()) })
    }

    /// Four `f32` widened to `f64` (exact, as `as f64`).
    #[inline]
    #[target_feature(enable = "avx")]
    pub fn load_f32(v: &[f32; 4]) -> Self {
        // SAFETY: `v` is four readable f32; AVX (with the SSE it implies) is enabled here
        Self(_mm256_cvtps_pd(unsafe { _mm_loadu_ps(v.as_ptr()) }))
    }

    #[inline]
    #[target_feature(enable = "avx")]
    pub fn splat(v: f64) -> Self {
        Self(_mm256_set1_pd(v))
    }

    #[inline]
    #[target_feature(enable = "avx")]
    pub fn lanes(self) -> [f64; 4] {
        let mut out = [0.0; 4];
        // SAFETY: `out` is four writable f64; AVX is enabled for this function
        unsafe { _mm256_storeu_pd(out.as_mut_ptr(), self.0) };
        out
    }

    #[inline]
    #[target_feature(enable = "avx")]
    pub fn add(self, o: Self) -> Self {
        Self(_mm256_add_pd(self.0, o.0))
    }

    #[inline]
    #[target_feature(enable = "avx")]
    pub fn sub(self, o: Self) -> Self {
        Self(_mm256_sub_pd(self.0, o.0))
    }

    #[inline]
    #[target_feature(enable = "avx")]
    pub fn mul(self, o: Self) -> Self {
        Self(_mm256_mul_pd(self.0, o.0))
    }

    #[inline]
    #[target_feature(enable = "avx")]
    pub fn div(self, o: Self) -> Self {
        Self(_mm256_div_pd(self.0, o.0))
    }

    /// Bit `l` set where lane `l` of `self` is `< o` (ordered: a NaN lane compares false, as
    /// with scalars).
    #[inline]
    #[target_feature(enable = "avx")]
    pub fn lt_mask(self, o: Self) -> u32 {
        _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(self.0, o.0)) as u32
    }

    /// Bit `l` set where lane `l` of `self` is `<= o` (ordered, as [`Self::lt_mask`]).
    #[inline]
    #[target_feature(enable = "avx")]
    pub fn le_mask(self, o: Self) -> u32 {
        _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(self.0, o.0)) as u32
    }

    /// Whether `self > o` in some lane (ordered: a NaN lane compares false, as with scalars).
    #[inline]
    #[target_feature(enable = "avx")]
    pub fn gt_any(self, o: Self) -> bool {
        _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_GT_OQ>(self.0, o.0)) != 0
    }
}

/// A seeded generator for the tests comparing AVX code with the baseline's, `None` (with a
/// note) on a CPU without AVX.
#[cfg(test)]
pub fn rng_if_avx(seed: u64) -> Option<rand_chacha::ChaCha8Rng> {
    use rand::SeedableRng;
    if !std::arch::is_x86_feature_detected!("avx") {
        eprintln!("no AVX here: nothing to compare");
        return None;
    }
    Some(rand_chacha::ChaCha8Rng::seed_from_u64(seed))
}

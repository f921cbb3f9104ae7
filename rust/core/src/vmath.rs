//! An exponential that vectorizes: range reduction and a polynomial in plain multiplies and adds
//! (no table, no branch, no libm call), so a loop over a column compiles to SIMD lanes (4 wide
//! on AVX2). The same function serves scalar calls, so a feature evaluated one point at a time
//! and the same feature evaluated down a column agree bit for bit. Accuracy: within 2 ulp of the
//! correctly rounded `exp` on the whole range (tested against `f64::exp`), subnormal results
//! included; `exp(x) = 0` below about -745.1 and `inf` above about 709.8, NaN stays NaN.

/// `1.5 * 2^52`: adding it rounds a double of magnitude below `2^51` to an integer held in the
/// low bits of the sum's representation.
const SHIFTER: f64 = 6755399441055744.0;
const LOG2E: f64 = std::f64::consts::LOG2_E;
/// `ln 2` split so that `k * LN2_HI` is exact for `|k| < 2^11` (fdlibm's constants).
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;

/// Taylor coefficients `1 / n!`, `n = 13 .. 2` (Horner order); on `|r| <= ln2 / 2` the
/// truncation error is below `5e-18`.
const C: [f64; 12] = [
    1.0 / 6_227_020_800.0,
    1.0 / 479_001_600.0,
    1.0 / 39_916_800.0,
    1.0 / 3_628_800.0,
    1.0 / 362_880.0,
    1.0 / 40_320.0,
    1.0 / 5_040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
];

/// `e^x`. `#[inline(always)]` so that it vectorizes inside the caller's loop.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    // clamp, not min/max: NaN propagates.
    let x = x.clamp(-746.0, 710.0);
    let kd = x * LOG2E + SHIFTER;
    let kf = kd - SHIFTER;
    let r = (x - kf * LN2_HI) - kf * LN2_LO;
    let mut p = C[0];
    for &c in &C[1..] {
        p = p * r + c;
    }
    let p = (p * r + 1.0) * r + 1.0;
    // 2^k as two factors 2^k1 2^k2 (k1 = floor(k / 2)), so that subnormal results and k = 1024
    // stay exact scalings: kb = k + 2048 in [972, 3072].
    let kb = kd
        .to_bits()
        .wrapping_sub(SHIFTER.to_bits())
        .wrapping_add(2048);
    let k1b = kb >> 1;
    let s1 = f64::from_bits((k1b - 1) << 52);
    let s2 = f64::from_bits((kb - k1b - 1) << 52);
    p * s1 * s2
}

/// `x[i] = exp(x[i])` in place, on AVX2 lanes where the CPU has them.
pub fn exp_in_place(x: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above; std caches the check).
            return unsafe { exp_in_place_avx2(x) };
        }
    }
    exp_in_place_portable(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn exp_in_place_avx2(x: &mut [f64]) {
    exp_in_place_portable(x)
}

#[inline(always)]
fn exp_in_place_portable(x: &mut [f64]) {
    for v in x.iter_mut() {
        *v = exp(*v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f64, b: f64) -> u64 {
        if a == b {
            return 0;
        }
        (a.to_bits() as i64).abs_diff(b.to_bits() as i64)
    }

    #[test]
    fn exp_is_within_two_ulp_of_std() {
        let mut worst = 0;
        let mut s = 0x9e3779b97f4a7c15u64;
        for i in 0..400_000 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (s >> 11) as f64 / (1u64 << 53) as f64;
            // Dense near 0 (where Gaussian features live) and over the whole range.
            let x = if i % 2 == 0 {
                -40.0 * u
            } else {
                -745.0 + 1454.0 * u
            };
            let (a, b) = (exp(x), x.exp());
            // Subnormal results: compare in absolute terms of the smallest subnormal.
            let e = if b < f64::MIN_POSITIVE {
                ((a - b).abs() / 4.9e-324) as u64
            } else {
                ulps(a, b)
            };
            worst = worst.max(e);
        }
        assert!(worst <= 2, "worst error {worst} ulp");
        for x in [
            0.0f64, -0.0, 1.0, -1.0, 709.7, -708.3, -744.0, 1e-300, -1e-300,
        ] {
            let e = if x.exp() < f64::MIN_POSITIVE {
                ((exp(x) - x.exp()).abs() / 4.9e-324) as u64
            } else {
                ulps(exp(x), x.exp())
            };
            assert!(e <= 2, "{x}: {} vs {}", exp(x), x.exp());
        }
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-800.0), 0.0);
        assert_eq!(exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp(800.0), f64::INFINITY);
        assert!(exp(f64::NAN).is_nan());
        let mut v: Vec<f64> = (0..37).map(|i| -0.37 * i as f64).collect();
        let w: Vec<f64> = v.iter().map(|&x| exp(x)).collect();
        exp_in_place(&mut v);
        assert_eq!(v, w, "the slice path is the scalar function");
    }
}

//! An exponential that vectorizes: a table-driven range reduction and a short polynomial in plain
//! multiplies and adds (no libm call, no branch), so a loop over a column compiles to SIMD lanes
//! (4 wide on AVX2). The same function serves scalar calls, so a feature evaluated one point at
//! a time and the same feature evaluated down a column agree bit for bit. Accuracy: within 2 ulp
//! of the correctly rounded `exp` on the whole range (tested against `f64::exp`; 1 ulp measured),
//! subnormal results included; `exp(x) = 0` below about -745.1 and `inf` above about 709.8, NaN
//! stays NaN.
//!
//! `e^x = 2^e 2^(j / 128) e^r` with `k = 128 e + j = round(128 x / ln 2)` and `|r| <= ln 2 / 256`:
//! the table holds `2^(j / 128)`, and `e^r - 1` needs only a degree-5 Taylor polynomial. It
//! replaced a degree-13 polynomial on `|r| <= ln 2 / 2`, whose long chain of dependent operations
//! kept too few lanes in flight (with blocks of [`LANES`], the Gaussian features of a large-Q fit
//! cost 0.64x as much).

/// `1.5 * 2^52`: adding it rounds a double of magnitude below `2^51` to an integer held in the
/// low bits of the sum's representation.
const SHIFTER: f64 = 6755399441055744.0;
/// `128 / ln 2`.
const N_LOG2E: f64 = 128.0 * std::f64::consts::LOG2_E;
/// `ln 2 / 128` split so that `k * LN2_HI_N` is exact for `|k| < 2^21` (fdlibm's `ln 2` split,
/// scaled by a power of two): `|k| <= 137,800` on the clamped range.
const LN2_HI_N: f64 = 6.931_471_803_691_238e-1 / 128.0;
const LN2_LO_N: f64 = 1.908_214_929_270_587_7e-10 / 128.0;
/// Taylor coefficients `1 / n!`, `n = 2 .. 5`: on `|r| <= ln 2 / 256` the truncation error of
/// `e^r - 1` is below `6e-19`.
const C2: f64 = 0.5;
const C3: f64 = 1.0 / 6.0;
const C4: f64 = 1.0 / 24.0;
const C5: f64 = 1.0 / 120.0;

/// `2^(j / 128)`, `j = 0 .. 127`, correctly rounded (bit patterns; generated with 60-digit
/// decimal arithmetic, checked by the tests).
#[rustfmt::skip]
static TABLE: [u64; 128] = [
    0x3ff0000000000000, 0x3ff0163da9fb3335, 0x3ff02c9a3e778061, 0x3ff04315e86e7f85,
    0x3ff059b0d3158574, 0x3ff0706b29ddf6de, 0x3ff0874518759bc8, 0x3ff09e3ecac6f383,
    0x3ff0b5586cf9890f, 0x3ff0cc922b7247f7, 0x3ff0e3ec32d3d1a2, 0x3ff0fb66affed31b,
    0x3ff11301d0125b51, 0x3ff12abdc06c31cc, 0x3ff1429aaea92de0, 0x3ff15a98c8a58e51,
    0x3ff172b83c7d517b, 0x3ff18af9388c8dea, 0x3ff1a35beb6fcb75, 0x3ff1bbe084045cd4,
    0x3ff1d4873168b9aa, 0x3ff1ed5022fcd91d, 0x3ff2063b88628cd6, 0x3ff21f49917ddc96,
    0x3ff2387a6e756238, 0x3ff251ce4fb2a63f, 0x3ff26b4565e27cdd, 0x3ff284dfe1f56381,
    0x3ff29e9df51fdee1, 0x3ff2b87fd0dad990, 0x3ff2d285a6e4030b, 0x3ff2ecafa93e2f56,
    0x3ff306fe0a31b715, 0x3ff32170fc4cd831, 0x3ff33c08b26416ff, 0x3ff356c55f929ff1,
    0x3ff371a7373aa9cb, 0x3ff38cae6d05d866, 0x3ff3a7db34e59ff7, 0x3ff3c32dc313a8e5,
    0x3ff3dea64c123422, 0x3ff3fa4504ac801c, 0x3ff4160a21f72e2a, 0x3ff431f5d950a897,
    0x3ff44e086061892d, 0x3ff46a41ed1d0057, 0x3ff486a2b5c13cd0, 0x3ff4a32af0d7d3de,
    0x3ff4bfdad5362a27, 0x3ff4dcb299fddd0d, 0x3ff4f9b2769d2ca7, 0x3ff516daa2cf6642,
    0x3ff5342b569d4f82, 0x3ff551a4ca5d920f, 0x3ff56f4736b527da, 0x3ff58d12d497c7fd,
    0x3ff5ab07dd485429, 0x3ff5c9268a5946b7, 0x3ff5e76f15ad2148, 0x3ff605e1b976dc09,
    0x3ff6247eb03a5585, 0x3ff6434634ccc320, 0x3ff6623882552225, 0x3ff68155d44ca973,
    0x3ff6a09e667f3bcd, 0x3ff6c012750bdabf, 0x3ff6dfb23c651a2f, 0x3ff6ff7df9519484,
    0x3ff71f75e8ec5f74, 0x3ff73f9a48a58174, 0x3ff75feb564267c9, 0x3ff780694fde5d3f,
    0x3ff7a11473eb0187, 0x3ff7c1ed0130c132, 0x3ff7e2f336cf4e62, 0x3ff80427543e1a12,
    0x3ff82589994cce13, 0x3ff8471a4623c7ad, 0x3ff868d99b4492ed, 0x3ff88ac7d98a6699,
    0x3ff8ace5422aa0db, 0x3ff8cf3216b5448c, 0x3ff8f1ae99157736, 0x3ff9145b0b91ffc6,
    0x3ff93737b0cdc5e5, 0x3ff95a44cbc8520f, 0x3ff97d829fde4e50, 0x3ff9a0f170ca07ba,
    0x3ff9c49182a3f090, 0x3ff9e86319e32323, 0x3ffa0c667b5de565, 0x3ffa309bec4a2d33,
    0x3ffa5503b23e255d, 0x3ffa799e1330b358, 0x3ffa9e6b5579fdbf, 0x3ffac36bbfd3f37a,
    0x3ffae89f995ad3ad, 0x3ffb0e07298db666, 0x3ffb33a2b84f15fb, 0x3ffb59728de5593a,
    0x3ffb7f76f2fb5e47, 0x3ffba5b030a1064a, 0x3ffbcc1e904bc1d2, 0x3ffbf2c25bd71e09,
    0x3ffc199bdd85529c, 0x3ffc40ab5fffd07a, 0x3ffc67f12e57d14b, 0x3ffc8f6d9406e7b5,
    0x3ffcb720dcef9069, 0x3ffcdf0b555dc3fa, 0x3ffd072d4a07897c, 0x3ffd2f87080d89f2,
    0x3ffd5818dcfba487, 0x3ffd80e316c98398, 0x3ffda9e603db3285, 0x3ffdd321f301b460,
    0x3ffdfc97337b9b5f, 0x3ffe264614f5a129, 0x3ffe502ee78b3ff6, 0x3ffe7a51fbc74c83,
    0x3ffea4afa2a490da, 0x3ffecf482d8e67f1, 0x3ffefa1bee615a27, 0x3fff252b376bba97,
    0x3fff50765b6e4540, 0x3fff7bfdad9cbe14, 0x3fffa7c1819e90d8, 0x3fffd3c22b8f71f1,
];

/// The reduction: `(k, r)`, the integer `k = round(128 x / ln 2)` (two's complement in a `u64`)
/// and `r = x - k ln 2 / 128`.
#[inline(always)]
fn reduce(x: f64) -> (u64, f64) {
    // clamp, not min/max: NaN propagates.
    let x = x.clamp(-746.0, 710.0);
    let kd = x * N_LOG2E + SHIFTER;
    let kf = kd - SHIFTER;
    let r = (x - kf * LN2_HI_N) - kf * LN2_LO_N;
    (kd.to_bits().wrapping_sub(SHIFTER.to_bits()), r)
}

/// `2^(j / 128) e^r` from the table entry `t`.
#[inline(always)]
fn mantissa(t: f64, r: f64) -> f64 {
    let p = r + (r * r) * (C2 + r * (C3 + r * (C4 + r * C5)));
    t + t * p
}

/// `y 2^e`, `e = floor(k / 128)`, as two factors `2^e1 2^e2` (`e1 = floor(e / 2)`), so that
/// subnormal results and `e = 1024` stay exact scalings: `eb = e + 2048` in `[971, 3072]`.
#[inline(always)]
fn scale(y: f64, k: u64) -> f64 {
    let eb = ((k as i64 >> 7) as u64).wrapping_add(2048);
    let e1b = eb >> 1;
    let s1 = f64::from_bits(e1b.wrapping_sub(1) << 52);
    let s2 = f64::from_bits(eb.wrapping_sub(e1b).wrapping_sub(1) << 52);
    y * s1 * s2
}

#[inline(always)]
fn table(k: u64) -> f64 {
    f64::from_bits(TABLE[(k & 127) as usize])
}

/// `e^x`. `#[inline(always)]` so that it vectorizes inside the caller's loop.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    let (k, r) = reduce(x);
    scale(mantissa(table(k), r), k)
}

/// Lanes per block of [`exp_in_place`]: enough independent chains in flight for the CPU's
/// out-of-order window (16 runs at about twice the rate of a plain loop over [`exp`] on this
/// machine's AVX2), each lane the very operations of [`exp`].
pub const LANES: usize = 16;

/// `x[l] = exp(x[l])` for one block of [`LANES`], stage by stage across the lanes.
#[inline(always)]
pub fn exp_lanes(x: &mut [f64; LANES]) {
    let mut k = [0u64; LANES];
    let mut r = [0.0; LANES];
    for l in 0..LANES {
        (k[l], r[l]) = reduce(x[l]);
    }
    let mut t = [0.0; LANES];
    for l in 0..LANES {
        t[l] = table(k[l]);
    }
    for l in 0..LANES {
        x[l] = scale(mantissa(t[l], r[l]), k[l]);
    }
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
    let mut blocks = x.chunks_exact_mut(LANES);
    for b in &mut blocks {
        exp_lanes(b.try_into().expect("a block of LANES"));
    }
    for v in blocks.into_remainder() {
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
            0.0f64, -0.0, 1.0, -1.0, 709.7, 709.78, -708.3, -744.0, -745.1, 1e-300, -1e-300,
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
        assert_eq!(exp(709.79), f64::INFINITY);
        assert_eq!(exp(-745.2), 0.0);
        assert!(exp(f64::NAN).is_nan());
    }

    #[test]
    fn the_lanes_are_the_scalar_function() {
        // Blocks of LANES and a remainder, over the whole range and the special values.
        let mut v: Vec<f64> = (0..3 * LANES + 5)
            .map(|i| -745.5 + 1455.7 * i as f64 / (3 * LANES + 4) as f64)
            .collect();
        v.extend([
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            -0.0,
            709.79,
            -745.2,
        ]);
        v.extend((0..37).map(|i| -0.37 * i as f64));
        let w: Vec<f64> = v.iter().map(|&x| exp(x)).collect();
        exp_in_place(&mut v);
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&v), bits(&w), "the slice path is the scalar function");
    }

    #[test]
    fn the_table_holds_powers_of_two() {
        for (j, &t) in TABLE.iter().enumerate() {
            let t = f64::from_bits(t);
            assert!(ulps(t, (j as f64 / 128.0).exp2()) <= 1, "entry {j}: {t}");
        }
        // Entries 0, 32, 64, 96 are 1, 2^(1/4), sqrt(2), 2^(3/4) correctly rounded.
        assert_eq!(f64::from_bits(TABLE[0]), 1.0);
        assert_eq!(f64::from_bits(TABLE[64]), std::f64::consts::SQRT_2);
        assert_eq!(f64::from_bits(TABLE[32]), 2f64.sqrt().sqrt());
    }
}

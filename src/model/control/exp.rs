//! `e^x` for the RBF network's Gaussians: the same bits on every machine and in every build,
//! and several at a time.
//!
//! Why not `f64::exp`: it calls the platform's libm, one value at a time (16 calls per anPID
//! step were 6 % of a `sim` cycle), and glibc picks an FMA or a plain variant at run time, so a
//! log's torques could in principle depend on the CPU that recorded them. No crate offers a
//! vectorisable `exp` that is free of FMA and of lookup tables, which is what keeps the AVX2 and
//! the portable build equal bit for bit.
//!
//! The method is the classic one (Cody–Waite): `x = n ln 2 + r` with `|r| ≤ ln 2 / 2`, `e^r` by
//! its Taylor polynomial of degree 13 (truncation below 5e-18 relative), and the scaling by
//! `2ⁿ` in two exact halves, so that a result in the subnormal range is rounded only once.
//! Every operation is a plain IEEE multiplication, addition or bit move, in a fixed order: no
//! FMA, no branch, no table. Within 1 ulp of libm's value everywhere (test below; about 10 % of
//! random arguments differ by that ulp). Like most polynomial `exp`s it is not monotone to the
//! last bit: a review found 6 steps down by 1 ulp in 2·10⁸ random neighbours, all near −0.25,
//! which no use here depends on.

/// Adding it rounds a float below 2⁵¹ in magnitude to an integer, in the low mantissa bits.
const ROUNDING_SHIFTER: f64 = 6_755_399_441_055_744.0; // 1.5 · 2⁵²
/// [`ROUNDING_SHIFTER`] plus the exponent bias: the low 11 mantissa bits of `k + this` are the
/// biased exponent of `2ᵏ`.
const EXPONENT_SHIFTER: f64 = ROUNDING_SHIFTER + 1023.0;
const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// ln 2 in two parts (fdlibm's): the high part has 21 trailing zero bits, so `n · LN2_HIGH` is
/// exact for every `n` this function meets.
const LN2_HIGH: f64 = 6.931_471_803_691_238e-1;
const LN2_LOW: f64 = 1.908_214_929_270_587_7e-10;
/// Below it `e^x` rounds to 0, above it overflows: clamping there keeps `n` in range.
const ARGUMENT_MIN: f64 = -746.0;
const ARGUMENT_MAX: f64 = 710.0;
/// 1/k! for k = 13 down to 2.
const TAYLOR: [f64; 12] = [
    1.605_904_383_682_161_3e-10,
    2.087_675_698_786_81e-9,
    2.505_210_838_544_172e-8,
    2.755_731_922_398_589e-7,
    2.755_731_922_398_589_3e-6,
    2.480_158_730_158_73e-5,
    1.984_126_984_126_984e-4,
    1.388_888_888_888_889e-3,
    8.333_333_333_333_333e-3,
    4.166_666_666_666_666_4e-2,
    1.666_666_666_666_666_6e-1,
    0.5,
];

/// `2ᵏ` for an integer-valued `k` in [−1022, 1023].
#[inline(always)]
fn power_of_two(k: f64) -> f64 {
    f64::from_bits((k + EXPONENT_SHIFTER).to_bits() << 52)
}

/// `e^x`: `NaN` for `NaN`, 0 for `−∞`, `+∞` for `+∞`.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    // Written as comparisons so that NaN passes through untouched (`f64::clamp` would too, but
    // panics on nothing and vectorises less well).
    let x = if x < ARGUMENT_MIN { ARGUMENT_MIN } else { x };
    let x = if x > ARGUMENT_MAX { ARGUMENT_MAX } else { x };
    let n = (x * LOG2_E + ROUNDING_SHIFTER) - ROUNDING_SHIFTER;
    let r = (x - n * LN2_HIGH) - n * LN2_LOW;
    let mut polynomial = TAYLOR[0];
    for coefficient in &TAYLOR[1..] {
        polynomial = polynomial * r + coefficient;
    }
    let e_r = (polynomial * r + 1.0) * r + 1.0;
    // n ∈ [−1077, 1025]: each half is in [−539, 513], so both powers are normal numbers.
    let half = (n * 0.5 + ROUNDING_SHIFTER) - ROUNDING_SHIFTER;
    e_r * power_of_two(half) * power_of_two(n - half)
}

/// [`exp`] of every value in place, compiled for the caller's target features: a caller built
/// for AVX2 (the RBF activations) gets the AVX2 loop. Both builds compile the same [`exp`]
/// without FMA, so they give the same bits.
#[inline(always)]
pub fn exp_each(values: &mut [f64]) {
    for value in values {
        *value = exp(*value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`exp_each`] in an AVX2 build where the CPU has AVX2, as the activations call it.
    fn exp_all(values: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            #[target_feature(enable = "avx2")]
            fn exp_all_avx2(values: &mut [f64]) {
                exp_each(values);
            }
            // SAFETY: the only requirement of a `#[target_feature(enable = "avx2")]` function
            // is that the CPU has AVX2, which the line above checked.
            return unsafe { exp_all_avx2(values) };
        }
        exp_each(values);
    }

    /// The distance in representable doubles between two finite non-negative values.
    fn ulps(a: f64, b: f64) -> u64 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn within_one_ulp_of_libm_over_the_whole_range() {
        let mut worst = (0, 0.0);
        let steps = 2_000_000;
        for i in 0..=steps {
            let x = ARGUMENT_MIN + (ARGUMENT_MAX - ARGUMENT_MIN) * i as f64 / steps as f64;
            for x in [x, x * 1e-3, x * 1e-9] {
                let (ours, libm) = (exp(x), x.exp());
                if libm.is_infinite() {
                    assert_eq!(ours, libm, "{x}");
                    continue;
                }
                let distance = ulps(ours, libm);
                if distance > worst.0 {
                    worst = (distance, x);
                }
            }
        }
        assert!(worst.0 <= 1, "{} ulps at x = {:e}", worst.0, worst.1);
    }

    #[test]
    fn exact_where_exp_is_exact_and_defined_at_the_edges() {
        assert_eq!(exp(0.0).to_bits(), 1.0f64.to_bits());
        assert_eq!(exp(-0.0).to_bits(), 1.0f64.to_bits());
        assert_eq!(exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp(-1e300), 0.0);
        assert_eq!(exp(-746.0), 0.0);
        assert_eq!(exp(f64::INFINITY), f64::INFINITY);
        assert_eq!(exp(1e300), f64::INFINITY);
        assert!(exp(f64::NAN).is_nan());
        // The smallest subnormal results are rounded once, as libm rounds them.
        for x in [-745.0, -744.5, -740.0, -720.0, -708.5, -708.0] {
            assert!(
                ulps(exp(x), x.exp()) <= 1,
                "{x}: {:e} {:e}",
                exp(x),
                x.exp()
            );
        }
        assert!(exp(-745.2) <= f64::from_bits(1));
    }

    #[test]
    fn the_vector_build_equals_the_scalar_one_bit_for_bit() {
        let mut values: Vec<f64> = (0..4099)
            .map(|i| {
                let mixed = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                -((mixed >> 11) as f64 / (1u64 << 53) as f64) * 800.0
            })
            .chain([f64::NAN, f64::NEG_INFINITY, -0.0, 0.0, 3.0])
            .collect();
        let scalar: Vec<u64> = values.iter().map(|&x| exp(x).to_bits()).collect();
        exp_all(&mut values);
        let vector: Vec<u64> = values.iter().map(|x| x.to_bits()).collect();
        for (i, (v, s)) in vector.iter().zip(&scalar).enumerate() {
            // NaN payloads may differ; everything else must not.
            if f64::from_bits(*s).is_nan() {
                assert!(f64::from_bits(*v).is_nan());
            } else {
                assert_eq!(v, s, "value {i}");
            }
        }
    }
}

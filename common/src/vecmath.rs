//! Float32 exp, sigmoid and tanh written with adds, multiplies, selects and bit moves only, so
//! that a loop over a slice vectorises under whatever `target_feature` its caller enables (the
//! fused kernels of `hmf::scan` and `rulstm::cell`). No fused multiply-adds are formed (Rust
//! does not contract), so every vector width gives the same bits as the scalar loop.

/// exp(x) in float32 (Cephes' `expf`: round-to-nearest range reduction by ln 2 split in two,
/// a degree-6 polynomial on [-ln2 / 2, ln2 / 2]; within 2 ulp of the exact value on
/// [-87.3, 88.3], where the input is clamped: below, the result is 1e-38 instead of 0).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.3, 88.3);
    let shifted = x * std::f32::consts::LOG2_E + MAGIC;
    let k = shifted - MAGIC;
    let ki = shifted.to_bits() as i32 - MAGIC.to_bits() as i32;
    let r = x - k * 0.693_359_4 - k * -2.121_944_4e-4;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e = p * (r * r) + r + 1.0;
    e * f32::from_bits(((ki + 127) << 23) as u32)
}

/// The logistic sigmoid 1 / (1 + exp(-x)).
#[inline(always)]
pub fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// tanh(x) as Cephes' `tanhf`: an odd degree-11 polynomial below |x| = 0.625 (where
/// 1 - 2 / (e^2x + 1) would cancel), that form above; ±1 beyond |x| = 44.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let z = x.abs();
    let s = x * x;
    let small =
        ((((-5.704_988_7e-3 * s + 2.063_909e-2) * s - 5.373_971_6e-2) * s + 1.333_144_2e-1) * s
            - 3.333_328e-1)
            * s
            * x
            + x;
    let large = 1.0 - 2.0 / (exp_f32(z + z) + 1.0);
    let large = if x < 0.0 { -large } else { large };
    if z < 0.625 {
        small
    } else {
        large
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(got: f32, want: f64) -> f64 {
        let w = want as f32;
        let ulp = (w.abs().next_up() - w.abs()) as f64;
        (got as f64 - want).abs() / ulp.max(f32::MIN_POSITIVE as f64)
    }

    #[test]
    fn the_polynomial_exp_is_within_two_ulp() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f32 / 200_000.0;
            worst = worst.max(ulps(exp_f32(x), (x as f64).exp()));
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(exp_f32(0.0), 1.0);
        assert!(exp_f32(-1e4) < 1.3e-38 && exp_f32(-1e4) > 0.0);
    }

    #[test]
    fn sigmoid_and_tanh_are_within_a_few_ulp() {
        let (mut worst_sig, mut worst_tanh) = (0f64, 0f64);
        for i in 0..=400_000 {
            let x = -40.0 + 80.0 * i as f32 / 400_000.0;
            let xd = x as f64;
            worst_sig = worst_sig.max(ulps(sigmoid_f32(x), 1.0 / (1.0 + (-xd).exp())));
            worst_tanh = worst_tanh.max(ulps(tanh_f32(x), xd.tanh()));
        }
        assert!(worst_sig <= 4.0, "sigmoid {worst_sig} ulp");
        assert!(worst_tanh <= 4.0, "tanh {worst_tanh} ulp");
        assert_eq!(tanh_f32(0.0), 0.0);
        assert_eq!(tanh_f32(100.0), 1.0);
        assert_eq!(tanh_f32(-100.0), -1.0);
        assert!(tanh_f32(1e-20) == 1e-20);
    }
}

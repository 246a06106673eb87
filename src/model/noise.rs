//! White torque noise (spec §4): SplitMix64 draws made normal by Box–Muller.
//!
//! SplitMix64 advances its state by a constant, so draw n is a closed-form function of the seed.
//! The noise pair of sample k is therefore a pure function of `(seed, k)`: a replay can ask for
//! any cycle's noise without re-running the generator, and the plant carries no noise state.

use serde::{Deserialize, Serialize};

const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// One SplitMix64 output from the state *after* its increment.
fn splitmix64_mix(state: u64) -> u64 {
    let mut z = state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The sequential SplitMix64 generator, starting from `state = seed`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        splitmix64_mix(self.state)
    }

    /// Draw number `index` (0-based) of the generator seeded with `seed`.
    pub fn draw_at(seed: u64, index: u64) -> u64 {
        splitmix64_mix(seed.wrapping_add(GOLDEN_GAMMA.wrapping_mul(index.wrapping_add(1))))
    }
}

/// Box–Muller on two raw draws; `u1` is shifted into (0, 1] so that `ln u1` is finite.
pub fn box_muller(first: u64, second: u64) -> [f64; 2] {
    let scale = 2f64.powi(-53);
    let u1 = ((first >> 11) + 1) as f64 * scale;
    let u2 = (second >> 11) as f64 * scale;
    let radius = (-2.0 * u1.ln()).sqrt();
    let angle = std::f64::consts::TAU * u2;
    [radius * angle.cos(), radius * angle.sin()]
}

/// Noise settings: σ per joint per sample and the seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseParams {
    /// Standard deviation of the torque noise on each joint, per sample (N·m). 0 disables it.
    pub sigma: f64,
    /// Seed of the SplitMix64 generator.
    pub seed: u64,
}

impl Default for NoiseParams {
    fn default() -> Self {
        Self {
            sigma: 2.0,
            seed: 1,
        }
    }
}

impl NoiseParams {
    /// Standard-normal pair k: draws 2k and 2k+1.
    pub fn standard_pair(&self, k: u64) -> [f64; 2] {
        box_muller(
            SplitMix64::draw_at(self.seed, 2 * k),
            SplitMix64::draw_at(self.seed, 2 * k + 1),
        )
    }

    /// The torque noise `w_k = σ z_k` of sample k.
    pub fn torque_noise(&self, k: u64) -> [f64; 2] {
        if self.sigma == 0.0 {
            return [0.0, 0.0];
        }
        let [z1, z2] = self.standard_pair(k);
        [self.sigma * z1, self.sigma * z2]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_raw_outputs_match_the_spec() {
        let mut rng = SplitMix64::new(1);
        assert_eq!(rng.next_u64(), 0x910a_2dec_8902_5cc1);
        assert_eq!(rng.next_u64(), 0xbeeb_8da1_658e_ec67);
    }

    #[test]
    fn closed_form_draws_equal_the_sequential_generator() {
        let mut rng = SplitMix64::new(1);
        for index in 0..1000 {
            assert_eq!(rng.next_u64(), SplitMix64::draw_at(1, index));
        }
    }

    #[test]
    fn pairs_match_the_spec_check_values() {
        let noise = NoiseParams::default();
        assert_eq!(
            noise.standard_pair(0),
            [-0.028249746095854695, -1.065617648414326]
        );
        assert_eq!(
            noise.standard_pair(1),
            [-0.2279195228676347, 0.0830941684715009]
        );
    }

    #[test]
    fn sums_over_25000_pairs_match_the_spec() {
        let noise = NoiseParams::default();
        let (mut sum, mut sum_sq) = ([0.0f64; 2], 0.0f64);
        for k in 0..25000 {
            let pair = noise.standard_pair(k);
            sum[0] += pair[0];
            sum[1] += pair[1];
            sum_sq += pair[0] * pair[0];
            sum_sq += pair[1] * pair[1];
        }
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1.0);
        assert!(close(sum[0], 19.32390098525047), "{}", sum[0]);
        assert!(close(sum[1], 10.021379004972138), "{}", sum[1]);
        assert!(close(sum_sq, 50408.205654935315), "{sum_sq}");
    }

    #[test]
    fn torque_noise_scales_by_sigma() {
        let noise = NoiseParams::default();
        let z = noise.standard_pair(7);
        assert_eq!(noise.torque_noise(7), [2.0 * z[0], 2.0 * z[1]]);
        let silent = NoiseParams {
            sigma: 0.0,
            seed: 1,
        };
        assert_eq!(silent.torque_noise(7), [0.0, 0.0]);
    }
}

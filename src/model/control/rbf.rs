//! The RBF network of the anPID (paper eqs. 6, 8; spec §6): 4 inputs, 4 Gaussian centres per
//! input on a full grid, 256 neurons.
//!
//! Because the grid is a product, every neuron is a product of one Gaussian per input:
//! 16 exponentials instead of 256 (or 1024 taken literally). Both orders of evaluation multiply
//! the same factors in the same order, so they agree bit for bit.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use super::exp;

pub const RBF_INPUTS: usize = 4;
pub const CENTRES_PER_INPUT: usize = 4;
pub const RBF_NEURONS: usize = 256;

/// The neuron activations ξ.
pub type RbfActivations = SVector<f64, RBF_NEURONS>;

/// Centres (per input, in the order q1, q2, dq1, dq2) and widths b_i.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RbfParams {
    pub centers: [[f64; CENTRES_PER_INPUT]; RBF_INPUTS],
    pub widths: [f64; RBF_INPUTS],
}

impl Default for RbfParams {
    fn default() -> Self {
        Self {
            centers: [
                [-3.0, -2.0, -1.0, 0.0],
                [0.75, 1.5, 2.25, 3.0],
                [-6.0, -2.0, 2.0, 6.0],
                [-6.0, -2.0, 2.0, 6.0],
            ],
            widths: [1.0, 0.75, 6.0, 6.0],
        }
    }
}

/// The output rows `u_NN,i = W_i ξ` and, in the same pass over their weights, the forward-Euler
/// step of each row's learning law `W_i += Ts (decay_i W_i + drive_i ξ)` (paper eq. 9), where
/// `decay_i = −αw |e_i|/(1+|e_i|)` and `drive_i = βw e_v,i`. Both use the weights of sample k.
///
/// Each row's sum runs in 8 interleaved partial sums combined pairwise: a single running sum is
/// a 256-long dependency chain, eight lanes let the CPU overlap them. The order is fixed, so the
/// result is the same on every run, and the same whether rows are passed together or one at a
/// time. Passing both rows at once interleaves their chains, which halves the time the sums
/// wait on each other.
pub fn outputs_and_learn<const ROWS: usize>(
    weights: &mut [RbfActivations; ROWS],
    xi: &RbfActivations,
    decay: [f64; ROWS],
    drive: [f64; ROWS],
    ts: f64,
) -> [f64; ROWS] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the only requirement of a `#[target_feature(enable = "avx")]` function is
        // that the CPU has AVX, which the line above checked.
        return unsafe { outputs_and_learn_avx(weights, xi, decay, drive, ts) };
    }
    learn_rows(weights, xi, decay, drive, ts)
}

/// Lanes of the partial sums of one row (see [`outputs_and_learn`]).
const LANES: usize = 8;

/// [`learn_rows`] in 4-wide AVX vectors, the rows interleaved chunk by chunk: lanes 0–3 of a
/// row's sums in one register, 4–7 in another. AVX without FMA: every multiplication and
/// addition is rounded on its own, in the same order as in [`learn_rows`], so both give the
/// same bits. Written with intrinsics because the compiler's own vectorisation of the
/// interleaved loop shuffled lanes across rows and was slower than the scalar build.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn outputs_and_learn_avx<const ROWS: usize>(
    weights: &mut [RbfActivations; ROWS],
    xi: &RbfActivations,
    decay: [f64; ROWS],
    drive: [f64; ROWS],
    ts: f64,
) -> [f64; ROWS] {
    use std::arch::x86_64::{
        __m256d, _mm256_add_pd, _mm256_loadu_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
        _mm256_storeu_pd,
    };
    let keep = decay.map(|decay| _mm256_set1_pd(keep_factor(decay, ts)));
    let learn = drive.map(|drive| _mm256_set1_pd(learn_factor(drive, ts)));
    let mut sums: [[__m256d; 2]; ROWS] = [[_mm256_setzero_pd(); 2]; ROWS];
    let inputs = xi.as_slice().as_ptr();
    let rows = weights
        .each_mut()
        .map(|row| row.as_mut_slice().as_mut_ptr());
    for chunk in (0..RBF_NEURONS).step_by(LANES) {
        for (half, at) in [chunk, chunk + 4].into_iter().enumerate() {
            // SAFETY: `at + 3 < RBF_NEURONS`, the length of `xi` (`chunk` steps by 8 below
            // 256, `at` is `chunk` or `chunk + 4`); unaligned loads need no alignment.
            let x = unsafe { _mm256_loadu_pd(inputs.add(at)) };
            for ((row, row_sums), (keep, learn)) in
                rows.iter().zip(&mut sums).zip(keep.iter().zip(&learn))
            {
                // SAFETY: each row has RBF_NEURONS weights, so `at..at + 4` is in bounds, and
                // the rows are distinct `&mut` borrows, so nothing else reads or writes them.
                unsafe {
                    let w = _mm256_loadu_pd(row.add(at));
                    row_sums[half] = _mm256_add_pd(row_sums[half], _mm256_mul_pd(w, x));
                    let updated = _mm256_add_pd(_mm256_mul_pd(w, *keep), _mm256_mul_pd(*learn, x));
                    _mm256_storeu_pd(row.add(at), updated);
                }
            }
        }
    }
    sums.map(|[low, high]| {
        let mut lanes = [0.0; LANES];
        // SAFETY: `lanes` holds 8 f64, the two 4-wide stores fill it exactly.
        unsafe {
            _mm256_storeu_pd(lanes.as_mut_ptr(), low);
            _mm256_storeu_pd(lanes.as_mut_ptr().add(4), high);
        }
        combine_lanes(&lanes)
    })
}

/// The rows one after the other, each in 8 scalar lanes (which the compiler packs 2-wide).
#[inline(always)]
fn learn_rows<const ROWS: usize>(
    weights: &mut [RbfActivations; ROWS],
    xi: &RbfActivations,
    decay: [f64; ROWS],
    drive: [f64; ROWS],
    ts: f64,
) -> [f64; ROWS] {
    let mut outputs = [0.0; ROWS];
    for (row, (output, (decay, drive))) in weights
        .iter_mut()
        .zip(outputs.iter_mut().zip(decay.into_iter().zip(drive)))
    {
        let (keep, learn) = (keep_factor(decay, ts), learn_factor(drive, ts));
        let mut lanes = [0.0f64; LANES];
        for (w, x) in row
            .as_mut_slice()
            .chunks_exact_mut(LANES)
            .zip(xi.as_slice().chunks_exact(LANES))
        {
            for lane in 0..LANES {
                let weight = w[lane];
                lanes[lane] += weight * x[lane];
                w[lane] = weight * keep + learn * x[lane];
            }
        }
        *output = combine_lanes(&lanes);
    }
    outputs
}

/// W + Ts (decay W + drive ξ) = W (1 + Ts decay) + (Ts drive) ξ: the same Euler step with two
/// multiplications and one addition per weight instead of three and two. The factor of W.
#[inline(always)]
fn keep_factor(decay: f64, ts: f64) -> f64 {
    1.0 + ts * decay
}

/// The factor of ξ in the Euler step (see [`keep_factor`]).
#[inline(always)]
fn learn_factor(drive: f64, ts: f64) -> f64 {
    ts * drive
}

/// A row's output from its 8 partial sums, combined pairwise in a fixed order.
#[inline(always)]
fn combine_lanes(lanes: &[f64; LANES]) -> f64 {
    let quads = [
        lanes[0] + lanes[4],
        lanes[1] + lanes[5],
        lanes[2] + lanes[6],
        lanes[3] + lanes[7],
    ];
    (quads[0] + quads[2]) + (quads[1] + quads[3])
}

/// Neuron index `((j1·4 + j2)·4 + j3)·4 + j4`: the q1 centre varies slowest.
pub fn neuron_index(j: [usize; RBF_INPUTS]) -> usize {
    ((j[0] * CENTRES_PER_INPUT + j[1]) * CENTRES_PER_INPUT + j[2]) * CENTRES_PER_INPUT + j[3]
}

impl RbfParams {
    /// The argument `−(z − c)² / (2 b²)` of a Gaussian, with the division folded into a
    /// per-input factor.
    #[inline(always)]
    fn gaussian_argument(&self, input: usize, centre: usize, value: f64) -> f64 {
        let offset = value - self.centers[input][centre];
        let width = self.widths[input];
        let scale = -0.5 / (width * width);
        offset * offset * scale
    }

    /// `exp(−(z − c)² / (2 b²))`, one Gaussian on its own.
    fn gaussian(&self, input: usize, centre: usize, value: f64) -> f64 {
        exp::exp(self.gaussian_argument(input, centre, value))
    }

    /// ξ(z) from the 16 per-input Gaussians, 4 at a time with AVX2 where the CPU has it (the
    /// same operations in the same order, so the same bits; see [`exp::exp_each`]).
    pub fn activations(&self, z: &[f64; RBF_INPUTS], xi: &mut RbfActivations) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the only requirement of a `#[target_feature(enable = "avx2")]` function
            // is that the CPU has AVX2, which the line above checked.
            return unsafe { self.activations_avx2(z, xi) };
        }
        self.activations_portable(z, xi);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn activations_avx2(&self, z: &[f64; RBF_INPUTS], xi: &mut RbfActivations) {
        self.activations_portable(z, xi);
    }

    #[inline(always)]
    fn activations_portable(&self, z: &[f64; RBF_INPUTS], xi: &mut RbfActivations) {
        let mut factors = [[0.0; CENTRES_PER_INPUT]; RBF_INPUTS];
        for (input, row) in factors.iter_mut().enumerate() {
            for (centre, argument) in row.iter_mut().enumerate() {
                *argument = self.gaussian_argument(input, centre, z[input]);
            }
        }
        exp::exp_each(factors.as_flattened_mut());
        // 64 blocks of 4 neurons that share (j1, j2, j3): fixed-size blocks, so that the
        // compiler writes each block with packed multiplications and no bounds checks.
        let (blocks, _) = xi.as_mut_slice().as_chunks_mut::<CENTRES_PER_INPUT>();
        let mut block = 0;
        for f0 in factors[0] {
            for f1 in factors[1] {
                let p01 = f0 * f1;
                for f2 in factors[2] {
                    let p012 = p01 * f2;
                    blocks[block] = factors[3].map(|f3| p012 * f3);
                    block += 1;
                }
            }
        }
    }

    /// ξ(z) neuron by neuron, as eq. 6 reads: the reference for [`Self::activations`].
    pub fn activations_naive(&self, z: &[f64; RBF_INPUTS], xi: &mut RbfActivations) {
        for j0 in 0..CENTRES_PER_INPUT {
            for j1 in 0..CENTRES_PER_INPUT {
                for j2 in 0..CENTRES_PER_INPUT {
                    for j3 in 0..CENTRES_PER_INPUT {
                        xi[neuron_index([j0, j1, j2, j3])] = self.gaussian(0, j0, z[0])
                            * self.gaussian(1, j1, z[1])
                            * self.gaussian(2, j2, z[2])
                            * self.gaussian(3, j3, z[3]);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Activate = fn(&RbfParams, &[f64; RBF_INPUTS], &mut RbfActivations);

    /// Both ways of computing ξ give the same bits at every input of `inputs`.
    fn assert_same_activations(inputs: &[[f64; RBF_INPUTS]], first: Activate, second: Activate) {
        let rbf = RbfParams::default();
        let (mut a, mut b) = (RbfActivations::zeros(), RbfActivations::zeros());
        for z in inputs {
            first(&rbf, z, &mut a);
            second(&rbf, z, &mut b);
            assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits), "{z:?}");
        }
    }

    #[test]
    fn factorised_equals_naive_bit_for_bit() {
        assert_same_activations(
            &[
                [0.0, 1.0, 0.0, 0.0],
                [-1.3, 2.2, 4.0, -3.5],
                [-3.2, 0.1, -7.0, 9.0],
                [0.3, 2.9, 0.01, -0.02],
            ],
            RbfParams::activations,
            RbfParams::activations_naive,
        );
    }

    #[test]
    fn the_avx2_activations_equal_the_portable_build_bit_for_bit() {
        assert_same_activations(
            &[
                [0.0, 1.0, 0.0, 0.0],
                [-1.3, 2.2, 4.0, -3.5],
                [-3.2, 0.1, -7.0, 90.0],
                [f64::NAN, 2.9, 0.01, -0.02],
            ],
            RbfParams::activations,
            RbfParams::activations_portable,
        );
    }

    #[test]
    fn output_uses_the_old_weights_and_learning_updates_them() {
        let weights = RbfActivations::from_fn(|i, _| i as f64);
        let xi = RbfActivations::from_fn(|i, _| if i % 2 == 0 { 1.0 } else { 0.5 });
        let expected: f64 = (0..RBF_NEURONS)
            .map(|i| i as f64 * if i % 2 == 0 { 1.0 } else { 0.5 })
            .sum();
        let mut rows = [weights];
        assert_eq!(
            outputs_and_learn(&mut rows, &xi, [-0.5], [2.0], 0.1),
            [expected]
        );
        assert_eq!(rows[0][3], 3.0 * (1.0 + 0.1 * -0.5) + (0.1 * 2.0) * 0.5);
    }

    /// Weights and activations with bits in every position, so that any reordering of the
    /// arithmetic would show.
    fn scrambled(seed: u64) -> RbfActivations {
        RbfActivations::from_fn(|i, _| {
            let mixed = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
            (mixed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
    }

    #[test]
    fn rows_together_equal_rows_one_at_a_time_and_the_portable_build_bit_for_bit() {
        let xi = scrambled(7);
        let (decay, drive, ts) = ([-0.003, -0.0071], [0.37, -1.9], 1e-3);
        let mut together = [scrambled(1), scrambled(2)];
        let mut portable = together;
        let mut single = together;
        let outputs = outputs_and_learn(&mut together, &xi, decay, drive, ts);
        assert_eq!(
            outputs.map(f64::to_bits),
            learn_rows(&mut portable, &xi, decay, drive, ts).map(f64::to_bits)
        );
        for (row, weights) in single.iter_mut().enumerate() {
            let [output] = outputs_and_learn(
                std::array::from_mut(weights),
                &xi,
                [decay[row]],
                [drive[row]],
                ts,
            );
            assert_eq!(output.to_bits(), outputs[row].to_bits());
        }
        assert_eq!(together, portable);
        assert_eq!(together, single);
    }

    #[test]
    fn a_neuron_peaks_at_its_centre() {
        let rbf = RbfParams::default();
        let mut xi = RbfActivations::zeros();
        rbf.activations(&[-1.0, 2.25, 2.0, -6.0], &mut xi);
        assert_eq!(xi[neuron_index([2, 2, 2, 0])], 1.0);
        let (argmax, _) = xi.argmax();
        assert_eq!(argmax, neuron_index([2, 2, 2, 0]));
    }
}

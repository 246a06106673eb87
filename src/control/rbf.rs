//! The RBF network of the anPID (paper eqs. 6, 8; spec §6): 4 inputs, 4 Gaussian centres per
//! input on a full grid, 256 neurons.
//!
//! Because the grid is a product, every neuron is a product of one Gaussian per input:
//! 16 exponentials instead of 256 (or 1024 taken literally). Both orders of evaluation multiply
//! the same factors in the same order, so they agree bit for bit.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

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

/// One output row `u_NN,i = W_i ξ` and, in the same pass over the 256 weights, the forward-Euler
/// step of its learning law `W_i += Ts (decay W_i + drive ξ)` (paper eq. 9), where
/// `decay = −αw |e_i|/(1+|e_i|)` and `drive = βw e_v,i`. Both use the weights of sample k.
///
/// The sum runs in 8 interleaved partial sums combined pairwise: a single running sum is a
/// 256-long dependency chain, eight lanes let the CPU overlap them. The order is fixed, so the
/// result is the same on every run.
pub fn output_and_learn(
    weights: &mut RbfActivations,
    xi: &RbfActivations,
    decay: f64,
    drive: f64,
    ts: f64,
) -> f64 {
    const LANES: usize = 8;
    // W + Ts (decay W + drive ξ) = W (1 + Ts decay) + (Ts drive) ξ: the same Euler step with
    // two multiplications and one addition per weight instead of three and two.
    let keep = 1.0 + ts * decay;
    let learn = ts * drive;
    let mut lanes = [0.0f64; LANES];
    for (w, x) in weights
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
    /// `exp(−(z − c)² / (2 b²))`, with the division folded into a per-input factor that the
    /// factorised loop computes once per input.
    fn gaussian(&self, input: usize, centre: usize, value: f64) -> f64 {
        let offset = value - self.centers[input][centre];
        let width = self.widths[input];
        let scale = -0.5 / (width * width);
        (offset * offset * scale).exp()
    }

    /// ξ(z) from the 16 per-input Gaussians.
    pub fn activations(&self, z: &[f64; RBF_INPUTS], xi: &mut RbfActivations) {
        let mut factors = [[0.0; CENTRES_PER_INPUT]; RBF_INPUTS];
        for (input, row) in factors.iter_mut().enumerate() {
            for (centre, factor) in row.iter_mut().enumerate() {
                *factor = self.gaussian(input, centre, z[input]);
            }
        }
        let mut neurons = xi.as_mut_slice().chunks_exact_mut(CENTRES_PER_INPUT);
        for f0 in factors[0] {
            for f1 in factors[1] {
                let p01 = f0 * f1;
                for f2 in factors[2] {
                    let p012 = p01 * f2;
                    if let Some(block) = neurons.next() {
                        for (neuron, f3) in block.iter_mut().zip(factors[3]) {
                            *neuron = p012 * f3;
                        }
                    }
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

    #[test]
    fn factorised_equals_naive_bit_for_bit() {
        let rbf = RbfParams::default();
        let (mut fast, mut naive) = (RbfActivations::zeros(), RbfActivations::zeros());
        for z in [
            [0.0, 1.0, 0.0, 0.0],
            [-1.3, 2.2, 4.0, -3.5],
            [-3.2, 0.1, -7.0, 9.0],
            [0.3, 2.9, 0.01, -0.02],
        ] {
            rbf.activations(&z, &mut fast);
            rbf.activations_naive(&z, &mut naive);
            assert_eq!(fast, naive, "{z:?}");
        }
    }

    #[test]
    fn output_uses_the_old_weights_and_learning_updates_them() {
        let mut weights = RbfActivations::from_fn(|i, _| i as f64);
        let xi = RbfActivations::from_fn(|i, _| if i % 2 == 0 { 1.0 } else { 0.5 });
        let expected: f64 = (0..RBF_NEURONS)
            .map(|i| i as f64 * if i % 2 == 0 { 1.0 } else { 0.5 })
            .sum();
        assert_eq!(
            output_and_learn(&mut weights, &xi, -0.5, 2.0, 0.1),
            expected
        );
        assert_eq!(weights[3], 3.0 * (1.0 + 0.1 * -0.5) + (0.1 * 2.0) * 0.5);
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

//! Deterministic pseudo-random weights, independent of any backend's random generator, so that a
//! seed gives the same model on every machine and backend.

use burn::nn::{Linear, RmsNorm};
use burn::tensor::{Device, Tensor, TensorData};

use crate::nn::{linear_from, norm_from};

/// A seeded generator of model weights (SplitMix64 with Box–Muller normals).
#[derive(Debug, Clone)]
pub struct Init {
    state: u64,
}

impl Init {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Init {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform number in `(0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// `n` normal numbers with standard deviation `std`.
    pub fn normals(&mut self, n: usize, std: f64) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let (u1, u2) = (self.uniform(), self.uniform());
                ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos() * std) as f32
            })
            .collect()
    }

    /// A `[rows, cols]` tensor of normals.
    pub fn matrix(&mut self, rows: usize, cols: usize, std: f64, device: &Device) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(self.normals(rows * cols, std), [rows, cols]),
            device,
        )
    }

    /// A linear layer with weights `N(0, 1/d_in)` (variance-preserving) and zero bias.
    pub fn linear(&mut self, d_in: usize, d_out: usize, bias: bool, device: &Device) -> Linear {
        let weight = self.matrix(d_in, d_out, (1.0 / d_in as f64).sqrt(), device);
        let bias = bias.then(|| Tensor::zeros([d_out], device));
        linear_from(weight, bias)
    }

    /// An RMSNorm with unit scale.
    pub fn norm(&mut self, d: usize, eps: f64, device: &Device) -> RmsNorm {
        norm_from(Tensor::ones([d], device), eps)
    }
}

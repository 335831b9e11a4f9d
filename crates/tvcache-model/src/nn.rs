//! burn's modules built from given tensors: the one way weights enter a module, whether they
//! were drawn from a seed ([`crate::Init`]) or read from a checkpoint.

use burn::module::Param;
use burn::nn::{Linear, RmsNorm};
use burn::tensor::Tensor;

/// Builds a [`Linear`] from a `[d_in, d_out]` weight (burn's layout) and an optional bias.
pub(crate) fn linear_from(weight: Tensor<2>, bias: Option<Tensor<1>>) -> Linear {
    Linear {
        weight: Param::from_tensor(weight),
        bias: bias.map(Param::from_tensor),
    }
}

/// Builds an [`RmsNorm`] from its scale.
pub(crate) fn norm_from(gamma: Tensor<1>, eps: f64) -> RmsNorm {
    RmsNorm {
        gamma: Param::from_tensor(gamma),
        epsilon: eps,
    }
}

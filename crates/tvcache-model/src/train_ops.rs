//! Training's attention as one burn operation with a hand-written backward (burn's backend
//! extension API): the forward and the gradient run on the host ([`crate::grad`]), and autodiff
//! keeps one node per layer instead of the decomposed scores → mask → softmax → value product.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, TensorData};

use crate::grad::{self, HostAttention, Rotary};

/// What one attention call needs besides its three tensors.
#[derive(Debug, Clone)]
pub(crate) struct AttentionSpec {
    /// Query heads `N_H`.
    pub(crate) heads: usize,
    /// Key/value heads `N_KV`.
    pub(crate) kv_heads: usize,
    /// The rows' rotary tables.
    pub(crate) rope: Rotary,
    /// `[n, n]`, `true` where the query may not see the key.
    pub(crate) mask: Arc<[bool]>,
}

/// The operation, on every backend this build runs (the default body is the host kernel).
#[backend_extension(Flex, NdArray: cfg(feature = "ndarray"), Autodiff)]
pub(crate) trait AttentionOps: Backend {
    /// `softmax(q̃·k̃ᵀ/√hd + mask)·v`, heads concatenated, with `q̃` and `k̃` the queries and keys
    /// rotated by RoPE.
    ///
    /// # Shapes
    /// - q: `[B, n, N_H, hd]`; k, v: `[B, n, N_KV, hd]` (the projections, before RoPE)
    ///   → `[B, n, N_H·hd]`
    fn host_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        spec: AttentionSpec,
    ) -> FloatTensor<Self> {
        let device = q.device();
        let host = host_input::<Self>(q, k, v, &spec);
        let out = host.forward();
        Self::float_from_data(TensorData::new(out, host.out_shape()), &device)
    }

    /// The SwiGLU gate `silu(g) ⊙ u`, element by element (any shape, the same for both).
    fn host_swiglu(gate: FloatTensor<Self>, up: FloatTensor<Self>) -> FloatTensor<Self> {
        let (device, shape) = (gate.device(), gate.shape());
        let out = grad::swiglu(&read::<Self>(gate), &read::<Self>(up));
        Self::float_from_data(TensorData::new(out, shape), &device)
    }
}

impl AttentionOps for burn::backend::Flex {}

#[cfg(feature = "ndarray")]
#[allow(deprecated)]
impl AttentionOps for burn::backend::NdArray {}

impl<B: Backend + AttentionOps, C: CheckpointStrategy> AttentionOps for Autodiff<B, C> {
    fn host_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        spec: AttentionSpec,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct AttentionBackward;

        impl<B: Backend> Backward<B, 3> for AttentionBackward {
            type State = Arc<HostAttention>;

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node_q, node_k, node_v] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let device = grad.device();
                let host = ops.state;
                let g = host.backward(&read::<B>(grad));
                let [q_shape, kv_shape] = host.input_shapes();
                let tensor = |values: Vec<f32>, shape: [usize; 4]| {
                    B::float_from_data(TensorData::new(values, shape), &device)
                };
                if let Some(node) = node_q {
                    grads.register::<B>(node.id, tensor(g.dq, q_shape));
                }
                if let Some(node) = node_k {
                    grads.register::<B>(node.id, tensor(g.dk, kv_shape));
                }
                if let Some(node) = node_v {
                    grads.register::<B>(node.id, tensor(g.dv, kv_shape));
                }
            }
        }

        let (q, q_node) = q.into_parts();
        let (k, k_node) = k.into_parts();
        let (v, v_node) = v.into_parts();
        match AttentionBackward
            .prepare::<C>([q_node, k_node, v_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let device = q.device();
                let host = host_input::<B>(q, k, v, &spec);
                let out =
                    B::float_from_data(TensorData::new(host.forward(), host.out_shape()), &device);
                prep.finish(Arc::new(host), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::host_attention(q, k, v, spec)),
        }
    }

    fn host_swiglu(gate: FloatTensor<Self>, up: FloatTensor<Self>) -> FloatTensor<Self> {
        autodiff_swiglu::<B, C>(gate, up)
    }
}

/// [`AttentionOps::host_swiglu`] with its backward, for [`Autodiff`].
fn autodiff_swiglu<B: Backend + AttentionOps, C: CheckpointStrategy>(
    gate: FloatTensor<Autodiff<B, C>>,
    up: FloatTensor<Autodiff<B, C>>,
) -> FloatTensor<Autodiff<B, C>> {
    #[derive(Debug)]
    struct SwigluBackward;

    impl<B: Backend> Backward<B, 2> for SwigluBackward {
        /// The inputs' values and shape.
        type State = (Arc<[f32]>, Arc<[f32]>, burn::tensor::Shape);

        fn backward(
            self,
            ops: Ops<Self::State, 2>,
            grads: &mut Gradients,
            _checkpointer: &mut Checkpointer,
        ) {
            let [node_gate, node_up] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let device = grad.device();
            let (gate, up, shape) = ops.state;
            let (dg, du) = grad::swiglu_backward(&gate, &up, &read::<B>(grad));
            if let Some(node) = node_gate {
                let t = B::float_from_data(TensorData::new(dg, shape.clone()), &device);
                grads.register::<B>(node.id, t);
            }
            if let Some(node) = node_up {
                grads.register::<B>(
                    node.id,
                    B::float_from_data(TensorData::new(du, shape), &device),
                );
            }
        }
    }

    let (gate, gate_node) = gate.into_parts();
    let (up, up_node) = up.into_parts();
    match SwigluBackward
        .prepare::<C>([gate_node, up_node])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (device, shape) = (gate.device(), gate.shape());
            let (g, u): (Arc<[f32]>, Arc<[f32]>) = (read::<B>(gate).into(), read::<B>(up).into());
            let out = grad::swiglu(&g, &u);
            let out = B::float_from_data(TensorData::new(out, shape.clone()), &device);
            prep.finish((g, u, shape), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(B::host_swiglu(gate, up)),
    }
}

/// A float tensor's values on the host (every tensor of the backbone is `f32`).
fn read<B: Backend>(t: FloatTensor<B>) -> Vec<f32> {
    burn::tensor::read_sync(B::float_into_data(t))
        .expect("reading a tensor on the CPU")
        .try_into_vec::<f32>()
        .expect("the backbone computes in f32")
}

fn host_input<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    v: FloatTensor<B>,
    spec: &AttentionSpec,
) -> HostAttention {
    let [b, n, heads, hd] = dims4(&q.shape());
    let [_, _, kv_heads, _] = dims4(&k.shape());
    assert_eq!(heads, spec.heads, "query heads");
    assert_eq!(kv_heads, spec.kv_heads, "key/value heads");
    HostAttention::new(
        &read::<B>(q),
        &read::<B>(k),
        &read::<B>(v),
        &spec.rope,
        spec.mask.clone(),
        b,
        heads,
        kv_heads,
        n,
        hd,
    )
}

fn dims4(shape: &burn::tensor::Shape) -> [usize; 4] {
    let d = shape.dims::<4>();
    [d[0], d[1], d[2], d[3]]
}

/// [`AttentionOps::host_swiglu`] on burn's tensors.
pub(crate) fn swiglu(gate: Tensor<3>, up: Tensor<3>) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as AttentionOps>::host_swiglu(
        gate.into_dispatch(),
        up.into_dispatch(),
    ))
}

/// [`AttentionOps::host_attention`] on burn's tensors, on whichever backend they live.
///
/// # Shapes
/// - q: `[B, n, N_H, hd]`; k, v: `[B, n, N_KV, hd]` (before RoPE) → `[B, n, N_H·hd]`
pub(crate) fn attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    spec: AttentionSpec,
) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as AttentionOps>::host_attention(
        q.into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        spec,
    ))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};

    use crate::init::Init;
    use crate::llama::tests::small_config;
    use crate::llama::{Llama, OpsPath, host_f32};

    /// `a` within `tol` of `b` relative to `b`'s largest magnitude.
    fn close(a: Vec<f32>, b: Vec<f32>, tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = b.iter().fold(0.0f32, |m, x| m.max(x.abs())).max(1e-6);
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= tol * scale,
                "{what}[{i}]: {x} vs {y} (scale {scale})"
            );
        }
    }

    /// The host attention's and SwiGLU's forward and gradients against burn's decomposed ops
    /// through autodiff, on a whole backbone: grouped heads, biases, batch 2, positions with gaps, action
    /// rows that see everything and a row count that leaves a partial block of rows.
    #[test]
    fn host_ops_gradients_match_burns_ops() {
        let device = Device::flex().autodiff();
        let cfg = small_config();
        let model = Llama::random(cfg, &mut Init::new(5), &device);
        let normal = Distribution::Normal(0.0, 1.0);
        let positions: Vec<usize> = (0..40).filter(|p| p % 3 != 1).collect();
        let n = positions.len();
        assert_ne!(n % 4, 0, "a partial block of rows");
        let embeds = burn::tensor::Tensor::<3>::random([2, n, cfg.hidden], normal, &device);
        let weights = burn::tensor::Tensor::<3>::random([2, n, cfg.hidden], normal, &device);
        let run = |attention| {
            let x = embeds.clone().detach().require_grad();
            let out = model.forward_ops_with(x.clone(), &positions, 30, attention);
            let grads = (out.clone() * weights.clone()).sum().backward();
            let mut got = vec![("output".to_string(), host_f32(out.detach()))];
            got.push((
                "input".into(),
                host_f32(x.grad(&grads).expect("input gradient")),
            ));
            for (l, layer) in model.layers.iter().enumerate() {
                let attn = &layer.self_attn;
                for (name, p) in [
                    ("q", &attn.q_proj),
                    ("k", &attn.k_proj),
                    ("v", &attn.v_proj),
                    ("o", &attn.o_proj),
                    ("gate", &layer.mlp.gate_proj),
                    ("up", &layer.mlp.up_proj),
                    ("down", &layer.mlp.down_proj),
                ] {
                    let g = p.weight.grad(&grads).expect("weight gradient");
                    got.push((format!("layer {l} {name}_proj"), host_f32(g)));
                }
            }
            got
        };
        let host = run(OpsPath::Host);
        let burn = run(OpsPath::Burn);
        for ((what, h), (_, b)) in host.into_iter().zip(burn) {
            close(h, b, 1e-5, &what);
        }
    }
}

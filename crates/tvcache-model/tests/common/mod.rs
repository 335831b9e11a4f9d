//! The small backbone and sequence the model's integration tests share.

#![allow(dead_code)]

use tvcache_model::{Device, LlamaConfig, Tokenizer, Vla, VlaConfig};
use tvcache_types::{TokenLayout, VisualGrid};

/// 4 layers, d = 32, 4 query heads over 2 key/value heads (grouped-query attention).
pub fn config() -> LlamaConfig {
    LlamaConfig {
        hidden: 32,
        intermediate: 48,
        layers: 4,
        heads: 4,
        kv_heads: 2,
        head_dim: 8,
        rms_eps: 1e-5,
        rope_theta: 10_000.0,
        max_positions: 64,
        attention_bias: false,
        mlp_bias: false,
    }
}

/// BOS, 12 visual, 5 text, 1 proprio and 3 action tokens.
pub const LAYOUT: TokenLayout = TokenLayout {
    bos: 1,
    visual: 12,
    text: 5,
    proprio: 1,
    action: 3,
};

/// A policy on [`config`]'s backbone: two cameras of 2×3 patches of 4 px, 3 action dimensions
/// with bounds, chunks of 2, 2 proprio values, the vocabulary of `instructions`.
pub fn vla(instructions: &[&str], device: &Device) -> Vla {
    vla_with_aux(instructions, 0, device)
}

/// [`vla`] with an auxiliary head of `aux` outputs (bounds `[-1, 1]` each; none for 0).
pub fn vla_with_aux(instructions: &[&str], aux: usize, device: &Device) -> Vla {
    let grid = VisualGrid::new(2, 3, 4, 2).unwrap();
    let vla_config = VlaConfig {
        grid,
        action_dim: 3,
        chunk: 2,
        proprio_dim: 2,
        action_bounds: Some((vec![-1.0, 0.0, 10.0], vec![1.0, 2.0, 20.0])),
        gripper_dim: None,
        proprio_bounds: None,
        proprio_to_queries: false,
        aux_dim: aux,
        aux_bounds: (aux > 0).then(|| (vec![-1.0; aux], vec![1.0; aux])),
    };
    let tok = Tokenizer::from_instructions(instructions.iter().copied());
    Vla::random(config(), vla_config, tok, 5, device)
}

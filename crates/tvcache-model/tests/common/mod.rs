//! The small backbone and sequence the model's integration tests share.

#![allow(dead_code)]

use tvcache_model::LlamaConfig;
use tvcache_types::TokenLayout;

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

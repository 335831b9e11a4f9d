//! FLOP accounting, two ways side by side.
//!
//! - **Exact**: every matrix multiply the forward executes adds `2·m·n·k` (one multiply and one
//!   add per term), counted at the call site from the shapes actually used. Element-wise work
//!   (norms, RoPE, softmax, SiLU, residual adds, biases, masks) is not counted: it is `O(n·d)`
//!   against the `O(n·d²)` of the matmuls, and no paper counts it either.
//! - **Papers' convention** (VLA-Cache's and SparseVLM's FLOPs code, paper §VI eq. 5): per layer
//!   `4·n·d² + 2·n²·d + 3·n·d·m` over the `n` tokens the layer processes. It counts
//!   multiply-adds once, assumes full multi-head K/V, and charges attention as `n²` — so it
//!   undercounts attention to cached keys, which reused tokens still provide.

use crate::config::LlamaConfig;

/// FLOPs of one forward pass, per layer, in both accountings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FlopCount {
    /// Exact matmul FLOPs executed inside each decoder layer.
    pub layers: Vec<u64>,
    /// Exact matmul FLOPs outside the decoder layers (patch embedding, action head).
    pub outside: u64,
    /// The papers' convention for each layer.
    pub convention: Vec<f64>,
    /// Queries processed by each layer.
    pub queries: Vec<usize>,
    /// Keys attended to by each layer.
    pub keys: Vec<usize>,
}

impl FlopCount {
    /// An empty count for `layers` layers.
    pub fn new(layers: usize) -> Self {
        FlopCount {
            layers: vec![0; layers],
            outside: 0,
            convention: vec![0.0; layers],
            queries: vec![0; layers],
            keys: vec![0; layers],
        }
    }

    /// Records an executed `[m, k] × [k, n]` product (`batch` times) in `layer`
    /// (`None`: outside the decoder).
    pub fn matmul(&mut self, layer: Option<usize>, batch: usize, m: usize, k: usize, n: usize) {
        let f = matmul_flops(batch, m, k, n);
        match layer {
            Some(l) => self.layers[l] += f,
            None => self.outside += f,
        }
    }

    /// Exact FLOPs of the whole pass.
    pub fn total(&self) -> u64 {
        self.layers.iter().sum::<u64>() + self.outside
    }

    /// The papers' convention summed over layers.
    pub fn convention_total(&self) -> f64 {
        self.convention.iter().sum()
    }
}

/// `2·batch·m·k·n`: the FLOPs of `batch` products of `[m, k] × [k, n]`.
pub fn matmul_flops(batch: usize, m: usize, k: usize, n: usize) -> u64 {
    2 * (batch * m * k * n) as u64
}

/// Exact matmul FLOPs of one decoder layer that processes `n_q` queries against `n_k` keys:
/// q/o projections `2·2·n_q·d·(N_H·hd)`, k/v projections `2·2·n_q·d·(N_KV·hd)`, scores and
/// probability·V `2·2·N_H·n_q·n_k·hd`, SwiGLU `3·2·n_q·d·m`.
pub fn exact_layer_flops(cfg: &LlamaConfig, n_q: usize, n_k: usize) -> u64 {
    let (d, hd) = (cfg.hidden, cfg.head_dim);
    let qd = cfg.heads * hd;
    let kvd = cfg.kv_heads * hd;
    matmul_flops(1, n_q, d, qd)
        + 2 * matmul_flops(1, n_q, d, kvd)
        + matmul_flops(1, n_q, qd, d)
        + 2 * matmul_flops(cfg.heads, n_q, hd, n_k)
        + 3 * matmul_flops(1, n_q, d, cfg.intermediate)
}

/// The papers' per-layer cost `4·n·d² + 2·n²·d + 3·n·d·m` (VLA-Cache / SparseVLM FLOPs code;
/// paper §VI eq. 5 without the MLP term) for `n` processed tokens.
pub fn convention_layer_flops(n: usize, d: usize, m: usize) -> f64 {
    let (n, d, m) = (n as f64, d as f64, m as f64);
    4.0 * n * d * d + 2.0 * n * n * d + 3.0 * n * d * m
}

/// The dimensions of a published backbone and its benchmark sequence, for the calculator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Preset {
    /// Name on the command line.
    pub name: &'static str,
    /// Backbone width `d`.
    pub hidden: usize,
    /// MLP width `m`.
    pub intermediate: usize,
    /// Decoder layers.
    pub layers: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads.
    pub kv_heads: usize,
    /// BOS tokens.
    pub bos: usize,
    /// Visual tokens (all cameras).
    pub visual: usize,
    /// Prompt tokens.
    pub text: usize,
    /// Proprioception tokens.
    pub proprio: usize,
    /// Action tokens.
    pub action: usize,
    /// The full-token FLOPs the paper reports, in TFLOPs (Table I).
    pub paper_tflops: f64,
}

impl Preset {
    /// Sequence length `L`.
    pub fn tokens(&self) -> usize {
        self.bos + self.visual + self.text + self.proprio + self.action
    }

    /// Full-token FLOPs under the papers' convention.
    pub fn full_convention(&self) -> f64 {
        self.layers as f64 * convention_layer_flops(self.tokens(), self.hidden, self.intermediate)
    }

    /// The backbone configuration these dimensions describe.
    pub fn llama(&self) -> LlamaConfig {
        LlamaConfig {
            hidden: self.hidden,
            intermediate: self.intermediate,
            layers: self.layers,
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.hidden / self.heads,
            rms_eps: 1e-5,
            rope_theta: 10_000.0,
            max_positions: 4096,
            attention_bias: false,
            mlp_bias: false,
        }
    }
}

/// FLOPs of a schedule without running it: `reused[l]` visual tokens skipped and `dropped[l]`
/// removed at layer `l` of a sequence of `tokens`. Per layer the queries are
/// `tokens − reused − dropped` and the keys `tokens − dropped`, exactly what the planned forward
/// executes for such a plan.
pub fn schedule_flops(
    cfg: &LlamaConfig,
    tokens: usize,
    reused: &[usize],
    dropped: &[usize],
) -> FlopCount {
    let mut count = FlopCount::new(cfg.layers);
    for l in 0..cfg.layers {
        let (r, x) = (
            reused.get(l).copied().unwrap_or(0),
            dropped.get(l).copied().unwrap_or(0),
        );
        let n_k = tokens.saturating_sub(x);
        let n_q = n_k.saturating_sub(r);
        count.layers[l] = exact_layer_flops(cfg, n_q, n_k);
        count.convention[l] = convention_layer_flops(n_q, cfg.hidden, cfg.intermediate);
        count.queries[l] = n_q;
        count.keys[l] = n_k;
    }
    count
}

/// OpenVLA-OFT on LIBERO: LLaMA-2-7B (d = 4096, m = 11008, 32 layers); two cameras × 256
/// visual tokens; one BOS; 35 prompt tokens (LLaMA-2's tokenizer on
/// "In: What action should the robot take to {a typical LIBERO instruction}?\nOut:" plus the
/// empty-token OFT appends); one proprio token; 8-step chunks × 7 dimensions = 56 action
/// tokens. The prompt count is the one free number: it is fixed so that the full-token figure
/// matches the paper's 4.0139 T (Table I): it gives 4.01393 T.
pub const OPENVLA_OFT: Preset = Preset {
    name: "openvla-oft",
    hidden: 4096,
    intermediate: 11008,
    layers: 32,
    heads: 32,
    kv_heads: 32,
    bos: 1,
    visual: 512,
    text: 35,
    proprio: 1,
    action: 56,
    paper_tflops: 4.0139,
};

/// Every preset the calculator knows.
pub const PRESETS: &[Preset] = &[OPENVLA_OFT];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convention_by_hand() {
        // n = 2, d = 3, m = 5: 4·2·9 + 2·4·3 + 3·2·3·5 = 72 + 24 + 90.
        assert_eq!(convention_layer_flops(2, 3, 5), 186.0);
    }

    #[test]
    fn openvla_oft_full_token_matches_the_paper_within_one_percent() {
        let t = OPENVLA_OFT.full_convention() / 1e12;
        let rel = (t - OPENVLA_OFT.paper_tflops).abs() / OPENVLA_OFT.paper_tflops;
        assert!(rel < 0.01, "{t} T vs {} T", OPENVLA_OFT.paper_tflops);
    }

    #[test]
    fn exact_layer_by_hand() {
        let cfg = LlamaConfig {
            hidden: 4,
            intermediate: 6,
            layers: 1,
            heads: 2,
            kv_heads: 1,
            head_dim: 2,
            rms_eps: 1e-6,
            rope_theta: 1e4,
            max_positions: 16,
            attention_bias: false,
            mlp_bias: false,
        };
        // n_q = 3, n_k = 5: q 2·3·4·4 = 96, k+v 2·(2·3·4·2) = 96, o 96,
        // attention 2·(2·2·3·2·5) = 240, MLP 3·(2·3·4·6) = 432.
        assert_eq!(exact_layer_flops(&cfg, 3, 5), 96 + 96 + 96 + 240 + 432);
    }
}

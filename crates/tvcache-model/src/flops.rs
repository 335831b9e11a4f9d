//! FLOP accounting, three ways side by side, each named for its source.
//!
//! - **Exact**: every matrix multiply the forward executes adds `2·m·n·k` (one multiply and one
//!   add per term), counted at the call site from the shapes actually used. Element-wise work
//!   (norms, RoPE, softmax, SiLU, residual adds, biases, masks) is not counted: it is `O(n·d)`
//!   against the `O(n·d²)` of the matmuls, and no paper counts it either.
//! - **VLA-Cache code** (`convention`; VLA-Cache's and SparseVLM's FLOPs code): per layer
//!   `4·n·d² + 2·n²·d + 3·n·d·m` over the `n` tokens the layer computes. It counts multiply-adds
//!   once, assumes full multi-head K/V, and charges attention as `n²`, so it undercounts the
//!   attention of computed queries to cached keys. The full-token OpenVLA-OFT figure the papers
//!   print (4.0139 T) is this formula.
//! - **Paper formula** (`paper`; TVCache's appendix "Complexity Analysis"): per layer
//!   `(4·L·D² + 2·L²·D) − (4·L_r·D² + 2·L·L_r·D)` for `L` tokens of which `L_r` are reused, i.e.
//!   the attention projections and scores only, no MLP term.

use crate::config::LlamaConfig;

/// FLOPs of one forward pass, per layer, in both accountings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FlopCount {
    /// Exact matmul FLOPs executed inside each decoder layer.
    pub layers: Vec<u64>,
    /// Exact matmul FLOPs outside the decoder layers (patch embedding, action head).
    pub outside: u64,
    /// VLA-Cache's code formula for each layer.
    pub convention: Vec<f64>,
    /// The paper's appendix formula for each layer.
    pub paper: Vec<f64>,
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
            paper: vec![0.0; layers],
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

    /// VLA-Cache's code formula summed over layers.
    pub fn convention_total(&self) -> f64 {
        self.convention.iter().sum()
    }

    /// The paper's appendix formula summed over layers.
    pub fn paper_total(&self) -> f64 {
        self.paper.iter().sum()
    }

    /// Records the two formula counts of layer `l`, which computed `n_q` queries against `n_k`
    /// keys, for a backbone of width `d` and MLP width `m`.
    pub fn formulas(&mut self, l: usize, n_q: usize, n_k: usize, d: usize, m: usize) {
        self.convention[l] = convention_layer_flops(n_q, d, m);
        self.paper[l] = paper_layer_flops(n_q, n_k, d);
        self.queries[l] = n_q;
        self.keys[l] = n_k;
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

/// VLA-Cache's per-layer cost `4·n·d² + 2·n²·d + 3·n·d·m` for `n` computed tokens (the FLOPs code
/// of VLA-Cache and SparseVLM; the formula behind the papers' 4.0139 T for OpenVLA-OFT).
pub fn convention_layer_flops(n: usize, d: usize, m: usize) -> f64 {
    let (n, d, m) = (n as f64, d as f64, m as f64);
    4.0 * n * d * d + 2.0 * n * n * d + 3.0 * n * d * m
}

/// `C = (4·L·D² + 2·L²·D) − (4·L_r·D² + 2·L·L_r·D)`  (TVCache paper, appendix "Complexity
/// Analysis", C_base − S_cache) for a layer holding `L = n_k` tokens of which `L_r = n_k − n_q`
/// are reused: it equals `4·n_q·D² + 2·n_k·n_q·D`, the Q/K/V/O projections of the computed tokens
/// and their attention to every token, with no MLP term. A pruned token is no longer among the
/// `L` (our reading: the appendix treats reuse only).
pub fn paper_layer_flops(n_q: usize, n_k: usize, d: usize) -> f64 {
    let (l, l_r, d) = (n_k as f64, n_k.saturating_sub(n_q) as f64, d as f64);
    (4.0 * l * d * d + 2.0 * l * l * d) - (4.0 * l_r * d * d + 2.0 * l * l_r * d)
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
        count.formulas(l, n_q, n_k, cfg.hidden, cfg.intermediate);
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

    /// d = 4, m = 6, 2 query heads of 2 and one K/V head (so the exact count and the formulas
    /// differ), `layers` layers.
    fn tiny(layers: usize) -> LlamaConfig {
        LlamaConfig {
            hidden: 4,
            intermediate: 6,
            layers,
            heads: 2,
            kv_heads: 1,
            head_dim: 2,
            rms_eps: 1e-6,
            rope_theta: 1e4,
            max_positions: 16,
            attention_bias: false,
            mlp_bias: false,
        }
    }

    #[test]
    fn convention_by_hand() {
        // n = 2, d = 3, m = 5: 4·2·9 + 2·4·3 + 3·2·3·5 = 72 + 24 + 90.
        assert_eq!(convention_layer_flops(2, 3, 5), 186.0);
    }

    #[test]
    fn paper_formula_by_hand() {
        // L = 5 tokens, L_r = 2 reused, D = 3: C_base = 4·5·9 + 2·25·3 = 180 + 150 = 330,
        // S_cache = 4·2·9 + 2·5·2·3 = 72 + 60 = 132, C = 198 = 4·3·9 + 2·5·3·3.
        assert_eq!(paper_layer_flops(3, 5, 3), 198.0);
        // Nothing reused: the base cost.
        assert_eq!(paper_layer_flops(5, 5, 3), 330.0);
    }

    #[test]
    fn the_three_counts_of_one_small_schedule_by_hand() {
        // d = 4, m = 6, 2 heads of 2, K/V 1 head (so exact and the formulas differ), 2 layers,
        // 5 tokens; layer 1 reuses 2 of them (3 queries against 5 keys).
        let cfg = tiny(2);
        let c = schedule_flops(&cfg, 5, &[0, 2], &[0, 0]);
        // Exact, layer 0 (5 × 5): q 2·5·4·4 = 160, k+v 2·(2·5·4·2) = 160, o 160,
        // attention 2·(2·2·5·2·5) = 400, MLP 3·(2·5·4·6) = 720: 1600. Layer 1 (3 × 5): 96 + 96 +
        // 96 + 240 + 432 = 960.
        assert_eq!(c.layers, vec![1600, 960]);
        // VLA-Cache code: 4·5·16 + 2·25·4 + 3·5·4·6 = 320 + 200 + 360 = 880; with n = 3:
        // 192 + 72 + 216 = 480.
        assert_eq!(c.convention, vec![880.0, 480.0]);
        // Paper: 4·5·16 + 2·25·4 = 520; 4·3·16 + 2·5·3·4 = 192 + 120 = 312.
        assert_eq!(c.paper, vec![520.0, 312.0]);
        assert_eq!((c.convention_total(), c.paper_total()), (1360.0, 832.0));
    }

    #[test]
    fn openvla_oft_full_token_matches_the_paper_within_one_percent() {
        let t = OPENVLA_OFT.full_convention() / 1e12;
        let rel = (t - OPENVLA_OFT.paper_tflops).abs() / OPENVLA_OFT.paper_tflops;
        assert!(rel < 0.01, "{t} T vs {} T", OPENVLA_OFT.paper_tflops);
    }

    #[test]
    fn exact_layer_by_hand() {
        let cfg = tiny(1);
        // n_q = 3, n_k = 5: q 2·3·4·4 = 96, k+v 2·(2·3·4·2) = 96, o 96,
        // attention 2·(2·2·3·2·5) = 240, MLP 3·(2·3·4·6) = 432.
        assert_eq!(exact_layer_flops(&cfg, 3, 5), 96 + 96 + 96 + 240 + 432);
    }
}

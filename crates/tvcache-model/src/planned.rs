//! The plan-driven forward: the reference implementation of token caching.
//!
//! At each layer the plan splits the visual tokens into *compute* (projected, attended as
//! queries, through the MLP; their fresh K/V overwrite the cache), *reuse* (skipped entirely:
//! no projection, no query row, no MLP; their K/V at this layer are read from the cache) and
//! *drop* (neither query nor key). Original positions are kept for RoPE and the mask. The hidden
//! state carries only the computed rows, so every matmul shrinks with the number of computed
//! tokens; the rows are re-gathered only at layers where some token's fate changes.

use std::ops::Range;
use std::time::{Duration, Instant};

use burn::tensor::{Tensor, TensorData};
use ndarray::{Array2, Array3, ArrayView2};
use tvcache_cache::{CacheLayout, CacheStore, EnforceReport};
use tvcache_types::entropy::{sum_x_ln_x, vectorized};
use tvcache_types::{
    BackboneInput, BackboneRequest, CaptureRequest, Fate, LayerAttention, Plan, TokenLayout,
};

use crate::ModelError;
use crate::flops::FlopCount;
use crate::host::gather;
use crate::kernels;
use crate::llama::{Llama, attention_mask};

/// Per-layer keys and values of every visual token, post-RoPE, on the host, in the layout the
/// attention kernel reads when every visual token is a key: `[N_KV, hd, padded_keys(bos + L_v +
/// tail)]` row-major each, BOS columns first, then the visual tokens in order, then the tail,
/// zero beyond. The BOS and tail columns are this step's (written before they are read); the
/// visual columns are what reuse serves. A caching step's attention reads the slot itself, with
/// no copy.
#[derive(Debug, Clone)]
pub struct KvStorage {
    keys: Vec<Vec<f32>>,
    values: Vec<Vec<f32>>,
    /// `(bos, tail)` of the slots' columns; a query with another layout lays them out again.
    columns: (usize, usize),
    /// `L_v`.
    visual: usize,
    /// The captured rows' probabilities of the layer being run, reused from layer to layer and
    /// step to step.
    probs: Vec<f32>,
    /// The head sums of VLA-Cache's entropy kernel, reused the same way
    /// ([`kernels::attention_with_entropy`]).
    sums: Vec<f32>,
}

/// The cache a planned forward reads and writes: bookkeeping from `tvcache-cache`, buffers here.
pub type KvCache = CacheStore<KvStorage>;

/// Observes the forward: may drop visual tokens before the first layer from what it reads of
/// the input (what DivPrune, FastVLA, ADP decide), and layer by layer says what to capture,
/// receives it, and may drop visual tokens for the deeper layers (what FastV, SparseVLM,
/// VLA-Pruner and SpecPrune-VLA decide).
pub trait Probe {
    /// What [`Probe::before_backbone`] reads of the input; only that is copied to the host (and
    /// layer 0's text→vision `q·k` computed).
    fn backbone_request(&self) -> BackboneRequest {
        BackboneRequest::NONE
    }
    /// Called before the first layer with the query's layout and what
    /// [`Probe::backbone_request`] asked; may call `plan.set_drop_from(j, l)` for any layer.
    fn before_backbone(
        &mut self,
        _input: BackboneInput,
        _plan: &mut Plan,
    ) -> Result<(), ModelError> {
        Ok(())
    }
    /// What to capture at `layer`.
    fn request(&self, layer: usize) -> CaptureRequest;
    /// Called after every layer with what was captured there (nothing where nothing was asked);
    /// may call `plan.set_drop_from(j, l)` for `l > layer`. Reuse cannot be added here (the
    /// cache was checked before the pass).
    fn after_layer(
        &mut self,
        layer: usize,
        attention: LayerAttention,
        plan: &mut Plan,
    ) -> Result<(), ModelError>;
}

/// A probe that captures nothing and changes nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProbe;

impl Probe for NoProbe {
    fn request(&self, _layer: usize) -> CaptureRequest {
        CaptureRequest::NONE
    }
    fn after_layer(&mut self, _: usize, _: LayerAttention, _: &mut Plan) -> Result<(), ModelError> {
        Ok(())
    }
}

/// What a planned forward returns.
#[derive(Debug, Clone)]
pub struct PlannedOutput {
    /// Final-norm hidden states of the tokens computed at the last layer, in position order.
    ///
    /// Shape `[n_out, d]`.
    pub hidden: Tensor<2>,
    /// Sequence positions of the rows of `hidden`.
    pub positions: Vec<usize>,
    /// FLOPs executed.
    pub flops: FlopCount,
    /// How many reuses the cache refused (missing or stale entries) before the pass.
    pub enforced: EnforceReport,
    /// Wall-clock time spent turning the probabilities of the captured rows into what the
    /// probe asked for (the per-head block, head means, VLA-Cache's full entropy), part of the
    /// forward's time. The rows themselves fall out of the attention kernel's softmax.
    pub capture: Duration,
}

/// The rows the hidden state carries at one layer, and everything derived from them.
struct Rows {
    /// Visual tokens computed at this layer, ascending.
    computed: Vec<usize>,
    /// Visual tokens present as keys (computed or reused), ascending.
    keyed: Vec<usize>,
    /// Sequence positions of the query rows: BOS, the computed visual tokens, the tail.
    q_pos: Vec<usize>,
    /// `[n_q, n_k]`, `true` where the query may not see the key (`llama::attention_mask`).
    mask: Vec<bool>,
}

impl Llama {
    /// A cache sized for this backbone and `visual_tokens`, all entries invalid; it lives on
    /// the host whatever the model's device.
    pub fn new_cache(
        &self,
        visual_tokens: usize,
        max_age: Option<u64>,
    ) -> Result<KvCache, ModelError> {
        let cfg = self.config();
        let layout = CacheLayout {
            layers: cfg.layers,
            kv_heads: cfg.kv_heads,
            head_dim: cfg.head_dim,
            visual_tokens,
            bytes_per_value: 4,
        };
        let width = kernels::padded_keys(visual_tokens);
        let zeros = || vec![0.0f32; cfg.kv_heads * cfg.head_dim * width];
        let storage = KvStorage {
            keys: (0..cfg.layers).map(|_| zeros()).collect(),
            values: (0..cfg.layers).map(|_| zeros()).collect(),
            columns: (0, 0),
            visual: visual_tokens,
            probs: Vec::new(),
            sums: Vec::new(),
        };
        Ok(CacheStore::new(layout, storage, max_age)?)
    }

    /// Runs one step under `plan`, reading and writing `cache`.
    ///
    /// The probe first sees the visual input embeddings if it reads them
    /// ([`Probe::before_backbone`]); then the cache refuses reuses it cannot serve (first step of
    /// an episode, entries never computed at a layer, entries older than the cache's maximum
    /// age); `plan` is updated to what was actually executed, including drops a `probe` added.
    ///
    /// # Shapes
    /// - embeds: `[L, d]` in `layout` order (rows of visual tokens reused from layer 0 are
    ///   never read)
    /// - output hidden: `[n_out, d]`, the tokens computed at the last layer
    pub fn forward_planned(
        &self,
        embeds: Tensor<2>,
        layout: &TokenLayout,
        plan: &mut Plan,
        cache: &mut KvCache,
        probe: &mut dyn Probe,
    ) -> Result<PlannedOutput, ModelError> {
        let cfg = *self.config();
        let device = embeds.device();
        let [seq, d] = embeds.dims();
        if seq != layout.len() || d != cfg.hidden {
            return Err(ModelError::Shape {
                what: "embeds",
                got: format!("[{seq}, {d}]"),
                expected: format!("[{}, {}]", layout.len(), cfg.hidden),
            });
        }
        if plan.layers() != cfg.layers || plan.visual_tokens() != layout.visual {
            return Err(ModelError::Shape {
                what: "plan",
                got: format!(
                    "{} layers × {} visual tokens",
                    plan.layers(),
                    plan.visual_tokens()
                ),
                expected: format!("{} layers × {} visual tokens", cfg.layers, layout.visual),
            });
        }
        if seq > cfg.max_positions {
            return Err(ModelError::Shape {
                what: "sequence",
                got: format!("{seq} tokens"),
                expected: format!("at most max_position_embeddings = {}", cfg.max_positions),
            });
        }
        let mut flops = FlopCount::new(cfg.layers);
        let wanted = probe.backbone_request();
        let input = self.backbone_input(&embeds, layout, wanted, &mut flops)?;
        probe.before_backbone(input, plan)?;
        cache.begin_step();
        let enforced = cache.enforce(plan)?;

        let tail = layout.text + layout.proprio + layout.action;
        cache.storage_mut().lay_out(layout.bos, tail);
        let tail_start = layout.text_range().start;
        let mut rows: Option<Rows> = None;
        // The hidden state on the host, `[rows, d]`: BOS, the computed visual rows, the tail.
        let mut h = host(embeds, "input embeddings")?;
        let host_model = self.host();
        let mut capture_time = Duration::ZERO;

        for l in 0..cfg.layers {
            if plan.changes_at(l) {
                let next = self.rows_at(plan, l, layout);
                // Keep the BOS rows, the still-computed visual rows, and the tail.
                let previous: Vec<usize> = match &rows {
                    Some(r) => r
                        .computed
                        .iter()
                        .map(|&j| layout.visual_position(j))
                        .collect(),
                    None => layout.visual_range().collect(),
                };
                let keep = gather_rows(&previous, &next.computed, layout, rows.is_none(), tail);
                if let Some(keep) = keep {
                    h = gather(&h, d, &keep);
                }
                rows = Some(next);
            }
            if plan.skips(l) {
                // The identity for every row: nothing computed, no K/V written, nothing to
                // capture.
                probe.after_layer(l, LayerAttention::default(), plan)?;
                continue;
            }
            let r = rows.as_ref().expect("rows are set at layer 0");
            let (n_c, n_keyed) = (r.computed.len(), r.keyed.len());
            let n_q = layout.bos + n_c + tail;
            let n_k = layout.bos + n_keyed + tail;

            let fresh = host_model.qkv(l, &h, 1, &r.q_pos);
            let qd = cfg.heads * cfg.head_dim;
            let kvd = cfg.kv_heads * cfg.head_dim;
            flops.matmul(Some(l), 1, n_q, d, qd);
            flops.matmul(Some(l), 2, n_q, d, kvd);

            // Fresh visual K/V overwrite the cache; the keys are BOS, every keyed visual token
            // from the cache, and the tail.
            let storage = cache.storage_mut();
            let shape = KvShape {
                kv_heads: cfg.kv_heads,
                hd: cfg.head_dim,
                visual: layout.visual,
                bos: layout.bos,
                computed: n_c,
                tail,
            };
            shape.write(
                (&mut storage.keys[l], &mut storage.values[l]),
                (&fresh.k, &fresh.v),
                &r.computed,
            );
            // Every visual token a key (caching, or nothing dropped yet): the slot is the
            // kernel's input; otherwise the kept tokens' columns are gathered.
            let every = n_keyed == layout.visual;
            let gathered = (!every).then(|| {
                (
                    shape.gather(&storage.keys[l], &r.keyed),
                    shape.gather(&storage.values[l], &r.keyed),
                )
            });
            let (keys, values): (&[f32], &[f32]) = match &gathered {
                Some((k, v)) => (k, v),
                None => (&storage.keys[l], &storage.values[l]),
            };

            // The probabilities of only the query rows the probe reads; VLA-Cache's entropy of
            // every row is summed inside the kernel instead.
            let request = probe.request(l);
            let keep = (request.per_head || request.head_mean || request.action_mean)
                .then(|| capture_rows(request, layout, n_c));
            let hidden_in = request.hidden_states.then(|| rows_array(h.clone(), n_q, d));
            let input = kernels::AttentionInput {
                q: &fresh.q,
                kt: keys,
                vt: values,
                mask: &r.mask,
                batch: 1,
                heads: cfg.heads,
                kv_heads: cfg.kv_heads,
                n_q,
                n_k,
                hd: cfg.head_dim,
                keep: keep.clone(),
            };
            let (attn, row_sums) = if request.full_entropy {
                let got =
                    kernels::attention_with_entropy(&input, &mut storage.probs, &mut storage.sums);
                // The kernel's head averaging and sums, as wall time: their CPU time over the
                // threads that shared them.
                let threads = rayon::current_num_threads().max(1) as u32;
                capture_time += got.entropy_cpu / threads;
                (got.out, Some(got.mean_x_ln_x))
            } else {
                (kernels::attention_into(&input, &mut storage.probs), None)
            };
            flops.matmul(Some(l), 2 * cfg.heads, n_q, cfg.head_dim, n_k);
            let attn_out = host_model.finish(l, &mut h, &attn, n_q);
            flops.matmul(Some(l), 1, n_q, qd, d);
            flops.matmul(Some(l), 3, n_q, d, cfg.intermediate);
            flops.formulas(l, n_q, n_k, d, cfg.intermediate);

            let captured = if request.any() {
                let start = Instant::now();
                let mut captured = match &keep {
                    Some(rows) => capture(
                        &cache.storage().probs,
                        rows.start,
                        request,
                        layout,
                        &r.keyed,
                        n_c,
                        cfg.heads,
                    )?,
                    None => LayerAttention::default(),
                };
                if let Some(sums) = &row_sums {
                    captured.full_entropy = Some(entropy_of_rows(sums));
                }
                if request.attention_output {
                    let visual = &attn_out[layout.bos * d..(layout.bos + n_c) * d];
                    let visual =
                        ArrayView2::from_shape((n_c, d), visual).expect("n_c rows of d values");
                    captured.attention_output = Some(spread(visual, &r.computed, layout.visual));
                }
                if let Some(before) = hidden_in {
                    let after = rows_array(h.clone(), n_q, d);
                    let visual =
                        after.slice_axis(ndarray::Axis(0), (layout.bos..layout.bos + n_c).into());
                    captured.visual_hidden = Some(spread(visual, &r.computed, layout.visual));
                    captured.hidden_in = Some(before);
                    captured.hidden_out = Some(after);
                }
                capture_time += start.elapsed();
                captured
            } else {
                LayerAttention::default()
            };
            probe.after_layer(l, captured, plan)?;
        }
        cache.record(plan)?;

        let r = rows.expect("a model has at least one layer");
        let mut positions: Vec<usize> = layout.bos_range().collect();
        positions.extend(r.computed.iter().map(|&j| layout.visual_position(j)));
        positions.extend(tail_start..layout.len());
        let n_out = h.len() / d;
        let hidden = Tensor::from_data(
            TensorData::new(host_model.norm.forward(&h), [n_out, d]),
            &device,
        );
        Ok(PlannedOutput {
            hidden,
            positions,
            flops,
            enforced,
            capture: capture_time,
        })
    }

    /// The views of the input embeddings `embeds` (`[L, d]`, `layout` order) that `wanted`
    /// asks for, on the host. Layer 0's text→vision `q·k` projects the normed prompt and visual
    /// rows with `W_q` and `W_k` (counted in `flops` outside the layers) and takes every query
    /// head's dot products against its key/value head's keys, before RoPE and unscaled.
    fn backbone_input(
        &self,
        embeds: &Tensor<2>,
        layout: &TokenLayout,
        wanted: BackboneRequest,
        flops: &mut FlopCount,
    ) -> Result<BackboneInput, ModelError> {
        let cfg = *self.config();
        let d = cfg.hidden;
        let visual = embeds.clone().narrow(0, layout.bos, layout.visual);
        let text = embeds
            .clone()
            .narrow(0, layout.text_range().start, layout.text);
        let to_host = |t: Tensor<2>, rows: usize, what: &'static str| {
            let values = host(t, what)?;
            Array2::from_shape_vec((rows, d), values).map_err(|_| ModelError::Shape {
                what,
                got: "a wrong number of values".into(),
                expected: format!("{rows} rows of {d}"),
            })
        };
        let mut input = BackboneInput::new(*layout);
        if !wanted.any() {
            return Ok(input);
        }
        if wanted.embeddings {
            input.visual = Some(to_host(visual.clone(), layout.visual, "visual embeddings")?);
            input.text = Some(to_host(text.clone(), layout.text, "text embeddings")?);
        }
        if !(wanted.normed || wanted.text_vision_qk) {
            return Ok(input);
        }
        let layer = &self.layers[0];
        let norm = |t: Tensor<2>| -> Tensor<2> {
            layer
                .input_layernorm
                .forward(t.unsqueeze::<3>())
                .squeeze_dim(0)
        };
        let (visual_n, text_n) = (norm(visual), norm(text));
        if wanted.text_vision_qk {
            // [L_t, N_H·hd] and [L_v, N_KV·hd]
            let q = host(
                layer.self_attn.q_proj.forward(text_n.clone()),
                "layer-0 text queries",
            )?;
            let k = host(
                layer.self_attn.k_proj.forward(visual_n.clone()),
                "layer-0 visual keys",
            )?;
            let (heads, kv, hd) = (cfg.heads, cfg.kv_heads, cfg.head_dim);
            flops.matmul(None, 1, layout.text, d, heads * hd);
            flops.matmul(None, 1, layout.visual, d, kv * hd);
            flops.matmul(None, heads, layout.text, hd, layout.visual);
            input.text_vision_qk = Some(text_vision_qk(
                &q,
                &k,
                [heads, kv, hd],
                layout.text,
                layout.visual,
            ));
        }
        if wanted.normed {
            input.visual_normed = Some(to_host(visual_n, layout.visual, "normed visual rows")?);
            input.text_normed = Some(to_host(text_n, layout.text, "normed text rows")?);
        }
        Ok(input)
    }

    /// Everything that depends on which tokens are computed and keyed at layer `l`.
    fn rows_at(&self, plan: &Plan, l: usize, layout: &TokenLayout) -> Rows {
        let n = layout.visual;
        let mut computed = Vec::with_capacity(n);
        let mut keyed = Vec::with_capacity(n);
        for j in 0..n {
            match plan.fate(l, j) {
                Fate::Compute => {
                    computed.push(j);
                    keyed.push(j);
                }
                Fate::Reuse => keyed.push(j),
                Fate::Drop => {}
            }
        }
        let bos: Vec<usize> = layout.bos_range().collect();
        let tail: Vec<usize> = (layout.text_range().start..layout.len()).collect();
        let with = |visual: &[usize]| -> Vec<usize> {
            let mut p = bos.clone();
            p.extend(visual.iter().map(|&j| layout.visual_position(j)));
            p.extend(&tail);
            p
        };
        let (q_pos, k_pos) = (with(&computed), with(&keyed));
        let mask = attention_mask(&q_pos, &k_pos, layout.action_range().start);
        Rows {
            computed,
            keyed,
            q_pos,
            mask,
        }
    }
}

/// Row indices of the current hidden state to keep when the computed visual set shrinks from
/// `previous` (sequence positions) to `next` (visual indices); `None` when nothing changes.
/// At the first layer the hidden state holds the whole sequence.
fn gather_rows(
    previous: &[usize],
    next: &[usize],
    layout: &TokenLayout,
    first: bool,
    tail: usize,
) -> Option<Vec<usize>> {
    let bos = layout.bos;
    if first {
        if next.len() == layout.visual {
            return None;
        }
        let mut keep: Vec<usize> = (0..bos).collect();
        keep.extend(next.iter().map(|&j| layout.visual_position(j)));
        keep.extend(layout.text_range().start..layout.len());
        return Some(keep);
    }
    if previous.len() == next.len() {
        return None;
    }
    let mut keep: Vec<usize> = (0..bos).collect();
    let mut cursor = 0;
    for &j in next {
        let pos = layout.visual_position(j);
        while previous[cursor] != pos {
            cursor += 1;
        }
        keep.push(bos + cursor);
    }
    let start = bos + previous.len();
    keep.extend(start..start + tail);
    Some(keep)
}

/// The layout of one layer's fresh keys (or values) and of its cache slot.
struct KvShape {
    kv_heads: usize,
    hd: usize,
    /// `L_v`.
    visual: usize,
    bos: usize,
    /// Visual tokens computed at this layer.
    computed: usize,
    /// Text, proprio and action rows.
    tail: usize,
}

impl KvShape {
    /// Rows of the fresh keys: BOS, the computed visual tokens, the tail.
    fn fresh(&self) -> usize {
        self.bos + self.computed + self.tail
    }

    /// Columns of a slot row ([`KvStorage`]).
    fn stride(&self) -> usize {
        kernels::padded_keys(self.bos + self.visual + self.tail)
    }

    /// Writes the fresh keys' and values' rows into their slots' columns: BOS, the `computed`
    /// visual tokens, the tail. The key/value heads of both are written in one parallel region:
    /// between the projections before and the attention after, a copy on one thread would leave
    /// the other idle long enough to fall asleep.
    ///
    /// # Shapes
    /// - slots: `[N_KV, hd, stride]` each; fresh: `[N_KV, fresh, hd]` each
    fn write(
        &self,
        (keys, values): (&mut [f32], &mut [f32]),
        (fresh_k, fresh_v): (&[f32], &[f32]),
        computed: &[usize],
    ) {
        use rayon::prelude::*;
        let (hd, rows, n) = (self.hd, self.fresh(), self.stride());
        let tail_column = self.bos + self.visual;
        let head = |slot: &mut [f32], fresh: &[f32]| {
            let mut column = |column: usize, row: usize| {
                for (d, &x) in fresh[row * hd..(row + 1) * hd].iter().enumerate() {
                    slot[d * n + column] = x;
                }
            };
            for b in 0..self.bos {
                column(b, b);
            }
            for (c, &j) in computed.iter().enumerate() {
                column(self.bos + j, self.bos + c);
            }
            for t in 0..self.tail {
                column(tail_column + t, self.bos + self.computed + t);
            }
        };
        let slots = keys
            .par_chunks_mut(hd * n)
            .chain(values.par_chunks_mut(hd * n));
        let fresh = fresh_k
            .par_chunks(rows * hd)
            .chain(fresh_v.par_chunks(rows * hd));
        slots.zip(fresh).for_each(|(slot, fresh)| head(slot, fresh));
    }

    /// The layer's keys (or values) transposed for the attention kernel when only the `keyed`
    /// visual tokens are keys: the slot's BOS columns, those tokens' columns, its tail columns,
    /// zero beyond.
    ///
    /// # Shapes
    /// - slot: `[N_KV, hd, stride]` → `[N_KV, hd, padded_keys(bos + keyed + tail)]`
    fn gather(&self, slot: &[f32], keyed: &[usize]) -> Vec<f32> {
        let (hd, n, bos, tail) = (self.hd, self.stride(), self.bos, self.tail);
        let n_k = bos + keyed.len() + tail;
        let n_kp = kernels::padded_keys(n_k);
        let mut out = vec![0.0f32; self.kv_heads * hd * n_kp];
        for row in 0..self.kv_heads * hd {
            let from = &slot[row * n..(row + 1) * n];
            let col = &mut out[row * n_kp..][..n_k];
            col[..bos].copy_from_slice(&from[..bos]);
            for (x, &j) in col[bos..bos + keyed.len()].iter_mut().zip(keyed) {
                *x = from[bos + j];
            }
            let tail_from = bos + self.visual;
            col[bos + keyed.len()..].copy_from_slice(&from[tail_from..tail_from + tail]);
        }
        out
    }
}

impl KvStorage {
    /// Lays the slots out for `bos` and `tail` columns around the visual ones, keeping what
    /// the visual columns hold (a prompt of another length moves them).
    fn lay_out(&mut self, bos: usize, tail: usize) {
        if self.columns == (bos, tail) {
            return;
        }
        let (old_bos, old_tail) = self.columns;
        let visual = self.visual;
        let old = kernels::padded_keys(old_bos + visual + old_tail);
        let new = kernels::padded_keys(bos + visual + tail);
        for slot in self.keys.iter_mut().chain(self.values.iter_mut()) {
            let mut moved = vec![0.0f32; slot.len() / old * new];
            for (to, from) in moved.chunks_exact_mut(new).zip(slot.chunks_exact(old)) {
                to[bos..bos + visual].copy_from_slice(&from[old_bos..old_bos + visual]);
            }
            *slot = moved;
        }
        self.columns = (bos, tail);
    }
}

/// The query rows whose probabilities `request` reads, in the layer's query order (BOS, `n_c`
/// computed visual rows, text, proprio, action): the text rows for the per-head block and the
/// head mean, the action rows for the action mean (the full entropy's sums over every row come
/// from the kernel, [`kernels::attention_with_entropy`]).
fn capture_rows(request: CaptureRequest, layout: &TokenLayout, n_c: usize) -> Range<usize> {
    let text = layout.bos + n_c;
    let action = text + layout.text + layout.proprio;
    let end = action + layout.action;
    let start = if request.per_head || request.head_mean {
        text
    } else {
        action
    };
    let end = if request.action_mean {
        end
    } else {
        text + layout.text
    };
    start..end
}

/// The requested attention slices, keyed columns spread over `L_v`. `probs` holds the query
/// rows from `first_row` on (see [`capture_rows`]) of every head, `[N_H, rows, n_k]`.
fn capture(
    probs: &[f32],
    first_row: usize,
    request: CaptureRequest,
    layout: &TokenLayout,
    keyed: &[usize],
    n_c: usize,
    heads: usize,
) -> Result<LayerAttention, ModelError> {
    let n_keyed = keyed.len();
    let n_k = layout.bos + n_keyed + layout.text + layout.proprio + layout.action;
    let rows = probs.len() / (heads * n_k).max(1);
    if probs.len() != heads * rows * n_k {
        return Err(ModelError::Shape {
            what: "captured attention",
            got: format!("{} values", probs.len()),
            expected: format!("{heads} heads × rows × {n_k} keys"),
        });
    }
    let text_row = layout.bos + n_c - first_row;
    let action_row = text_row + layout.text + layout.proprio;
    // Row `row` of head `h`, its visual key columns.
    let visual = |h: usize, row: usize| -> &[f32] {
        let at = (h * rows + row) * n_k + layout.bos;
        &probs[at..at + n_keyed]
    };
    // Rows `first..first + count` averaged over the heads (summed in head order, then divided).
    let head_mean = |first: usize, count: usize| -> Array2<f32> {
        let mut out = Array2::<f32>::zeros((count, layout.visual));
        for r in 0..count {
            let mut sums = vec![0.0f32; n_keyed];
            for h in 0..heads {
                for (s, &p) in sums.iter_mut().zip(visual(h, first + r)) {
                    *s += p;
                }
            }
            for (&j, s) in keyed.iter().zip(sums) {
                out[[r, j]] = s / heads as f32;
            }
        }
        out
    };
    let mut captured = LayerAttention::default();
    if request.per_head {
        let mut out = Array3::<f32>::zeros((heads, layout.text, layout.visual));
        for h in 0..heads {
            for r in 0..layout.text {
                for (&j, &p) in keyed.iter().zip(visual(h, text_row + r)) {
                    out[[h, r, j]] = p;
                }
            }
        }
        captured.per_head = Some(out);
    }
    if request.head_mean {
        captured.head_mean = Some(head_mean(text_row, layout.text));
    }
    if request.action_mean {
        captured.action_mean = Some(head_mean(action_row, layout.action));
    }
    Ok(captured)
}

/// VLA-Cache's layer entropy, from its public code: average the attention over heads, take the
/// Shannon entropy (nats) of every query row over all keys, and average over rows:
/// `E = −(1/n_q) Σ_q Σ_k p̄_qk ln p̄_qk` with `p̄ = mean_heads(softmax)`. Rows already sum to one;
/// zero entries contribute nothing (VLA-Cache adds 1e-10 inside the logarithm to the same end).
///
/// The planned forward takes the same rows' sums from the attention kernel
/// ([`kernels::attention_with_entropy`], the same bits), without keeping the probabilities.
///
/// # Shapes
/// - probs: `[N_H, n_q, n_k]`, every query row of the layer → one number
pub fn full_attention_entropy(probs: &[f32], heads: usize, rows: usize, keys: usize) -> f32 {
    if heads == 0 {
        return 0.0;
    }
    let mut mean = vec![0.0f32; keys];
    let sums: Vec<f64> = vectorized(
        #[inline(always)]
        || {
            (0..rows)
                .map(|q| {
                    let at = q * keys;
                    mean.copy_from_slice(&probs[at..at + keys]);
                    for h in 1..heads {
                        let at = (h * rows + q) * keys;
                        for (m, &p) in mean.iter_mut().zip(&probs[at..at + keys]) {
                            *m += p;
                        }
                    }
                    for m in mean.iter_mut() {
                        *m /= heads as f32;
                    }
                    f64::from(sum_x_ln_x(&mean))
                })
                .collect()
        },
    );
    entropy_of_rows(&sums)
}

/// [`full_attention_entropy`] from its rows' `Σ_k p̄_qk ln p̄_qk` (in row order): minus their
/// mean.
fn entropy_of_rows(sums: &[f64]) -> f32 {
    if sums.is_empty() {
        return 0.0;
    }
    let total = sums.iter().fold(0.0f64, |t, &x| t - x);
    (total / sums.len() as f64) as f32
}

/// A tensor's values on the host, as `f32`; `what` names it in the error.
/// `s[h, i, j] = q_i^(h) · k_j^(⌊h/G⌋)`: every query head against its key/value head, from
/// row-major `q` `[L_t, N_H·hd]` and `k` `[L_v, N_KV·hd]`; `[N_H, L_t, L_v]`. One sequential
/// sum per entry, so the result is the same on every CPU.
fn text_vision_qk(
    q: &[f32],
    k: &[f32],
    [heads, kv_heads, hd]: [usize; 3],
    text: usize,
    visual: usize,
) -> Array3<f32> {
    let group = heads / kv_heads;
    Array3::from_shape_fn((heads, text, visual), |(h, i, j)| {
        let qi = &q[(i * heads + h) * hd..][..hd];
        let kj = &k[(j * kv_heads + h / group) * hd..][..hd];
        qi.iter().zip(kj).map(|(a, b)| a * b).sum()
    })
}

/// Host rows `[n, d]` as an array.
fn rows_array(values: Vec<f32>, n: usize, d: usize) -> Array2<f32> {
    Array2::from_shape_vec((n, d), values).expect("n rows of d values")
}

/// `[L_v, d]` with row `tokens[i]` = `rows[i]` and zeros elsewhere: computed visual rows
/// spread over every visual token.
fn spread(rows: ArrayView2<'_, f32>, tokens: &[usize], visual: usize) -> Array2<f32> {
    let mut out = Array2::<f32>::zeros((visual, rows.ncols()));
    for (row, &j) in rows.rows().into_iter().zip(tokens) {
        out.row_mut(j).assign(&row);
    }
    out
}

pub(crate) fn host<const D: usize>(
    t: Tensor<D>,
    what: &'static str,
) -> Result<Vec<f32>, ModelError> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| ModelError::Shape {
            what,
            got: format!("{e:?}"),
            expected: "f32 values".into(),
        })
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::config::LlamaConfig;
    use crate::init::Init;
    use crate::llama::host_f32;

    /// A plan that skips every layer passes the embeddings straight to the final norm and
    /// executes no layer FLOPs; skipping one layer removes exactly its FLOPs.
    #[test]
    fn skipped_layers_are_the_identity() {
        let device = Device::flex();
        let cfg = LlamaConfig {
            hidden: 16,
            intermediate: 24,
            layers: 3,
            heads: 2,
            kv_heads: 1,
            head_dim: 8,
            rms_eps: 1e-5,
            rope_theta: 10_000.0,
            max_positions: 32,
            attention_bias: false,
            mlp_bias: false,
        };
        let model = Llama::random(cfg, &mut Init::new(2), &device);
        let layout = TokenLayout {
            bos: 1,
            visual: 4,
            text: 2,
            proprio: 0,
            action: 2,
        };
        let embeds =
            Tensor::<2>::random([layout.len(), 16], Distribution::Normal(0.0, 1.0), &device);
        let run = |plan: &mut Plan| {
            let mut cache = model.new_cache(4, None).expect("cache");
            model
                .forward_planned(embeds.clone(), &layout, plan, &mut cache, &mut NoProbe)
                .expect("valid plan")
        };
        let mut all = Plan::compute_all(3, 4);
        for l in 0..3 {
            all.skip_layer(l).expect("a layer");
        }
        let out = run(&mut all);
        let want = model
            .norm
            .forward(embeds.clone().unsqueeze::<3>())
            .squeeze_dim::<2>(0);
        for (got, want) in host_f32(out.hidden).iter().zip(host_f32(want)) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_eq!(out.flops.total(), 0);
        let full = run(&mut Plan::compute_all(3, 4)).flops;
        let mut one = Plan::compute_all(3, 4);
        one.skip_layer(1).expect("a layer");
        let skipped = run(&mut one).flops;
        assert_eq!(skipped.total(), full.total() - full.layers[1]);
        assert_eq!(skipped.layers[1], 0);
    }

    /// Layer 0's text→vision `q·k` against burn's own projections and matmuls, head by head,
    /// with two query heads per key/value head.
    #[test]
    fn text_vision_qk_matches_burns_ops_per_head() {
        let device = Device::flex();
        let cfg = LlamaConfig {
            hidden: 24,
            intermediate: 16,
            layers: 1,
            heads: 4,
            kv_heads: 2,
            head_dim: 6,
            rms_eps: 1e-5,
            rope_theta: 10_000.0,
            max_positions: 32,
            attention_bias: false,
            mlp_bias: false,
        };
        let model = Llama::random(cfg, &mut Init::new(5), &device);
        let layout = TokenLayout {
            bos: 1,
            visual: 7,
            text: 3,
            proprio: 0,
            action: 2,
        };
        let embeds =
            Tensor::<2>::random([layout.len(), 24], Distribution::Normal(0.0, 1.0), &device);
        let everything = BackboneRequest {
            embeddings: true,
            normed: true,
            text_vision_qk: true,
        };
        let mut flops = FlopCount::new(1);
        let input = model
            .backbone_input(&embeds, &layout, everything, &mut flops)
            .expect("valid input");
        let qk = input.text_vision_qk.expect("asked");
        assert_eq!(qk.dim(), (4, 3, 7));
        let layer = &model.layers[0];
        let norm = |t: Tensor<2>| {
            layer
                .input_layernorm
                .forward(t.unsqueeze::<3>())
                .squeeze_dim::<2>(0)
        };
        let text_n = norm(embeds.clone().narrow(0, 8, 3));
        let visual_n = norm(embeds.narrow(0, 1, 7));
        let q = layer.self_attn.q_proj.forward(text_n.clone());
        let k = layer.self_attn.k_proj.forward(visual_n.clone());
        for h in 0..4 {
            let qh = q.clone().narrow(1, h * 6, 6);
            let kh = k.clone().narrow(1, (h / 2) * 6, 6);
            let want = host_f32(qh.matmul(kh.transpose()));
            let got: Vec<f32> = qk.index_axis(ndarray::Axis(0), h).iter().copied().collect();
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!((a - b).abs() < 1e-4, "head {h}, entry {i}: {a} vs {b}");
            }
        }
        let rows = |a: Option<Array2<f32>>| a.expect("asked").iter().copied().collect::<Vec<_>>();
        assert_eq!(rows(input.text_normed), host_f32(text_n));
        assert_eq!(rows(input.visual_normed), host_f32(visual_n));
        // W_q on 3 rows (24 → 24), W_k on 7 rows (24 → 12), 4 heads of 3 × 6 × 7.
        let expected = 2 * (3 * 24 * 24 + 7 * 24 * 12 + 4 * 3 * 6 * 7) as u64;
        assert_eq!(flops.total(), expected, "counted outside the layers");
    }
}

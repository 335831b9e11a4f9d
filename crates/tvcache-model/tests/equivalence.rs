//! Equivalence tests of the planned forward: every fast path against a slow one.

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;

use tvcache_model::flops::exact_layer_flops;
use tvcache_model::{Device, Init, Llama, LlamaConfig, NoProbe, Tensor, TensorData, llama_tensors};
use tvcache_types::Plan;

mod common;

use common::{LAYOUT, config};

fn device() -> Device {
    Device::flex()
}

fn model() -> Llama {
    Llama::random(config(), &mut Init::new(7), &device())
}

/// `[L, d]` host embeddings; `frame` changes only the visual rows.
fn embeds(frame: u64) -> Vec<f32> {
    let d = config().hidden;
    let mut rows = Init::new(100).normals(LAYOUT.len() * d, 1.0);
    let visual = Init::new(200 + frame).normals(LAYOUT.visual * d, 1.0);
    let start = LAYOUT.visual_range().start * d;
    rows[start..start + visual.len()].copy_from_slice(&visual);
    rows
}

fn tensor2(values: &[f32], rows: usize) -> Tensor<2> {
    let d = values.len() / rows;
    Tensor::from_data(TensorData::new(values.to_vec(), [rows, d]), &device())
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Rows of `plain` (`[L, d]` in position order) at `positions`.
fn rows_at(plain: &[f32], positions: &[usize]) -> Vec<f32> {
    let d = config().hidden;
    positions
        .iter()
        .flat_map(|&p| plain[p * d..(p + 1) * d].to_vec())
        .collect()
}

fn plain(model: &Llama, e: &[f32]) -> Vec<f32> {
    let out = model.forward_plain(
        tensor2(e, LAYOUT.len()).unsqueeze(),
        LAYOUT.action_range().start,
    );
    host(out)
}

fn planned(
    model: &Llama,
    e: &[f32],
    plan: &mut Plan,
    cache: &mut tvcache_model::KvCache,
) -> (Vec<f32>, Vec<usize>) {
    let out = model
        .forward_planned(tensor2(e, LAYOUT.len()), &LAYOUT, plan, cache, &mut NoProbe)
        .expect("planned forward");
    (host(out.hidden), out.positions)
}

#[test]
fn all_compute_plan_equals_plain_forward() {
    let m = model();
    let e = embeds(0);
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    let mut plan = Plan::compute_all(config().layers, LAYOUT.visual);
    let (got, positions) = planned(&m, &e, &mut plan, &mut cache);
    assert_eq!(positions, (0..LAYOUT.len()).collect::<Vec<_>>());
    let diff = max_diff(&got, &plain(&m, &e));
    assert!(diff <= 1e-6, "max |diff| = {diff}");
}

/// A plan reusing visual tokens 0..6 from layer 1 and 6..9 from layer 2.
fn reuse_plan() -> Plan {
    let mut plan = Plan::compute_all(config().layers, LAYOUT.visual);
    for j in 0..6 {
        plan.set_reuse_from(j, 1).unwrap();
    }
    for j in 6..9 {
        plan.set_reuse_from(j, 2).unwrap();
    }
    plan
}

#[test]
fn reuse_from_the_same_input_equals_the_full_forward() {
    let m = model();
    let e = embeds(0);
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    planned(
        &m,
        &e,
        &mut Plan::compute_all(config().layers, LAYOUT.visual),
        &mut cache,
    );
    let mut plan = reuse_plan();
    let (got, positions) = planned(&m, &e, &mut plan, &mut cache);
    assert_eq!(
        plan,
        reuse_plan(),
        "the cache must not refuse a reuse it can serve"
    );
    // Tokens 9..12 and all non-visual tokens are computed to the end.
    assert_eq!(positions.len(), LAYOUT.len() - 9);
    let diff = max_diff(&got, &rows_at(&plain(&m, &e), &positions));
    assert!(diff <= 1e-5, "max |diff| = {diff}");
}

/// The visual tokens' keys and values do not depend on the prompt after them, so a step with a
/// prompt of another length serves the next step's reuse, there and back (the second prompt is
/// long enough to need more padded key columns than the first).
#[test]
fn reuse_across_prompts_of_other_lengths_equals_the_full_forward() {
    let (m, d) = (model(), config().hidden);
    let long = tvcache_types::TokenLayout {
        text: LAYOUT.text + 11,
        ..LAYOUT
    };
    // The same BOS, visual, proprio and action rows; eleven more text rows.
    let e = embeds(0);
    let cut = LAYOUT.proprio_range().start * d;
    let mut e_long = e[..cut].to_vec();
    e_long.extend(Init::new(300).normals(11 * d, 1.0));
    e_long.extend_from_slice(&e[cut..]);
    let run = |layout: &tvcache_types::TokenLayout,
               e: &[f32],
               plan: &mut Plan,
               cache: &mut tvcache_model::KvCache| {
        let out = m
            .forward_planned(tensor2(e, layout.len()), layout, plan, cache, &mut NoProbe)
            .expect("planned forward");
        let full = m.forward_plain(
            tensor2(e, layout.len()).unsqueeze(),
            layout.action_range().start,
        );
        max_diff(&host(out.hidden), &rows_at(&host(full), &out.positions))
    };
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    let all = || Plan::compute_all(config().layers, LAYOUT.visual);
    assert!(run(&LAYOUT, &e, &mut all(), &mut cache) <= 1e-6);
    for (layout, e) in [(&long, &e_long), (&LAYOUT, &e), (&long, &e_long)] {
        let mut plan = reuse_plan();
        let diff = run(layout, e, &mut plan, &mut cache);
        assert_eq!(
            plan,
            reuse_plan(),
            "refused a reuse at text {}",
            layout.text
        );
        assert!(diff <= 1e-5, "text {}: max |diff| = {diff}", layout.text);
    }
}

#[test]
fn first_step_refuses_every_reuse() {
    let m = model();
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    let mut plan = reuse_plan();
    let (got, _) = planned(&m, &embeds(0), &mut plan, &mut cache);
    assert_eq!(plan, Plan::compute_all(config().layers, LAYOUT.visual));
    assert!(max_diff(&got, &plain(&m, &embeds(0))) <= 1e-6);
}

#[test]
fn reuse_from_another_frame_equals_a_naive_reference() {
    let m = model();
    let reference = Naive::new(&m);
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    let all = Plan::compute_all(config().layers, LAYOUT.visual);
    planned(&m, &embeds(1), &mut all.clone(), &mut cache);
    let mut plan = reuse_plan();
    // Drops too: token 9 from layer 0, token 10 from layer 3.
    plan.set_drop_from(9, 0).unwrap();
    plan.set_drop_from(10, 3).unwrap();
    let (got, positions) = planned(&m, &embeds(2), &mut plan, &mut cache);

    let mut naive_cache = BTreeMap::new();
    reference.run(&embeds(1), &all, &mut naive_cache);
    let (want, want_positions) = reference.run(&embeds(2), &plan, &mut naive_cache);
    assert_eq!(positions, want_positions);
    let diff = max_diff(&got, &want);
    assert!(diff <= 1e-4, "max |diff| = {diff}");
    // And the cache really mattered: the same plan over a cache of frame 2 gives other values.
    let mut fresh = m.new_cache(LAYOUT.visual, None).unwrap();
    planned(&m, &embeds(2), &mut all.clone(), &mut fresh);
    let (other, _) = planned(&m, &embeds(2), &mut plan.clone(), &mut fresh);
    assert!(max_diff(&got, &other) > 1e-3, "cached K/V had no effect");
}

#[test]
fn drop_equals_the_shortened_sequence_with_original_positions() {
    let m = model();
    let e = embeds(0);
    let dropped = [0usize, 3, 4, 11];
    let mut plan = Plan::compute_all(config().layers, LAYOUT.visual);
    for &j in &dropped {
        plan.set_drop_from(j, 0).unwrap();
    }
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    let (got, positions) = planned(&m, &e, &mut plan, &mut cache);
    let keep: Vec<usize> = (0..LAYOUT.len())
        .filter(|&p| !dropped.iter().any(|&j| LAYOUT.visual_position(j) == p))
        .collect();
    assert_eq!(positions, keep);
    let short = rows_at(&e, &keep);
    let want = m.forward_plain_at(
        tensor2(&short, keep.len()).unsqueeze(),
        &keep,
        LAYOUT.action_range().start,
    );
    let diff = max_diff(&got, &host(want));
    assert!(diff <= 1e-5, "max |diff| = {diff}");
}

#[test]
fn flop_counter_of_an_all_compute_plan_equals_the_analytic_count() {
    let m = model();
    let mut cache = m.new_cache(LAYOUT.visual, None).unwrap();
    let out = m
        .forward_planned(
            tensor2(&embeds(0), LAYOUT.len()),
            &LAYOUT,
            &mut Plan::compute_all(4, 12),
            &mut cache,
            &mut NoProbe,
        )
        .unwrap();
    let n = LAYOUT.len();
    let analytic: u64 = (0..config().layers)
        .map(|_| exact_layer_flops(&config(), n, n))
        .sum();
    assert_eq!(out.flops.total(), analytic);
    // And a reuse plan executes exactly what its query and key counts say.
    planned(&m, &embeds(0), &mut Plan::compute_all(4, 12), &mut cache);
    let out = m
        .forward_planned(
            tensor2(&embeds(0), LAYOUT.len()),
            &LAYOUT,
            &mut reuse_plan(),
            &mut cache,
            &mut NoProbe,
        )
        .unwrap();
    let expect: Vec<u64> = [(n, n), (n - 6, n), (n - 9, n), (n - 9, n)]
        .iter()
        .map(|&(q, k)| exact_layer_flops(&config(), q, k))
        .collect();
    assert_eq!(out.flops.layers, expect);
    assert!(out.flops.total() < analytic);
}

/// A deliberately naive LLaMA over host vectors, one token and one head at a time, executing
/// compute / reuse / drop fates with a map `(layer, visual token) → (k, v)` as the cache.
struct Naive {
    cfg: LlamaConfig,
    layers: Vec<NaiveLayer>,
    norm: Vec<f32>,
}

struct NaiveLayer {
    ln1: Vec<f32>,
    ln2: Vec<f32>,
    /// `[in][out]` row-major.
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    o: Vec<f32>,
    gate: Vec<f32>,
    up: Vec<f32>,
    down: Vec<f32>,
}

type NaiveCache = BTreeMap<(usize, usize), (Vec<f32>, Vec<f32>)>;

impl Naive {
    /// The weights as `LlamaModel` names them ([`llama_tensors`]), linear weights turned back to
    /// `[in][out]`.
    fn new(m: &Llama) -> Self {
        let tensors: BTreeMap<String, (Vec<f32>, Vec<usize>)> = llama_tensors(m, "")
            .unwrap()
            .into_iter()
            .map(|(name, values, shape)| (name, (values, shape)))
            .collect();
        let vector = |name: String| tensors[&name].0.clone();
        let linear = |name: String| {
            let (values, shape) = &tensors[&format!("{name}.weight")];
            let (outputs, inputs) = (shape[0], shape[1]);
            let mut t = vec![0.0f32; values.len()];
            for o in 0..outputs {
                for i in 0..inputs {
                    t[i * outputs + o] = values[o * inputs + i];
                }
            }
            t
        };
        let layers = (0..m.config().layers)
            .map(|l| NaiveLayer {
                ln1: vector(format!("layers.{l}.input_layernorm.weight")),
                ln2: vector(format!("layers.{l}.post_attention_layernorm.weight")),
                q: linear(format!("layers.{l}.self_attn.q_proj")),
                k: linear(format!("layers.{l}.self_attn.k_proj")),
                v: linear(format!("layers.{l}.self_attn.v_proj")),
                o: linear(format!("layers.{l}.self_attn.o_proj")),
                gate: linear(format!("layers.{l}.mlp.gate_proj")),
                up: linear(format!("layers.{l}.mlp.up_proj")),
                down: linear(format!("layers.{l}.mlp.down_proj")),
            })
            .collect();
        Naive {
            cfg: *m.config(),
            layers,
            norm: vector("norm.weight".into()),
        }
    }

    fn matvec(x: &[f32], w: &[f32], out_dim: usize) -> Vec<f32> {
        let mut y = vec![0.0f32; out_dim];
        for (i, &xi) in x.iter().enumerate() {
            for o in 0..out_dim {
                y[o] += xi * w[i * out_dim + o];
            }
        }
        y
    }

    fn rms(x: &[f32], g: &[f32], eps: f64) -> Vec<f32> {
        let ms = x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32;
        let r = 1.0 / (ms + eps as f32).sqrt();
        x.iter().zip(g).map(|(v, g)| v * r * g).collect()
    }

    fn rope(&self, x: &mut [f32], pos: usize) {
        let hd = self.cfg.head_dim;
        let half = hd / 2;
        for head in x.chunks_mut(hd) {
            let orig = head.to_vec();
            for i in 0..half {
                let f = 1.0 / (self.cfg.rope_theta as f32).powf((2 * i) as f32 / hd as f32);
                let (c, s) = ((pos as f32 * f).cos(), (pos as f32 * f).sin());
                head[i] = orig[i] * c - orig[i + half] * s;
                head[i + half] = orig[i + half] * c + orig[i] * s;
            }
        }
    }

    /// Runs one step; returns the final-norm rows of tokens computed at the last layer.
    fn run(&self, e: &[f32], plan: &Plan, cache: &mut NaiveCache) -> (Vec<f32>, Vec<usize>) {
        use tvcache_types::Fate;
        let c = &self.cfg;
        let d = c.hidden;
        let vis = LAYOUT.visual_range();
        let visual_of = |p: usize| vis.contains(&p).then(|| p - vis.start);
        let fate = |l: usize, p: usize| visual_of(p).map_or(Fate::Compute, |j| plan.fate(l, j));
        let mut h: BTreeMap<usize, Vec<f32>> = (0..LAYOUT.len())
            .map(|p| (p, e[p * d..(p + 1) * d].to_vec()))
            .collect();
        let (hd, g) = (c.head_dim, c.heads / c.kv_heads);
        for (l, w) in self.layers.iter().enumerate() {
            let active: Vec<usize> = h
                .keys()
                .copied()
                .filter(|&p| fate(l, p) == Fate::Compute)
                .collect();
            h.retain(|p, _| active.contains(p));
            let mut q = BTreeMap::new();
            let mut kv: BTreeMap<usize, (Vec<f32>, Vec<f32>)> = BTreeMap::new();
            for &p in &active {
                let x = Self::rms(&h[&p], &w.ln1, c.rms_eps);
                let mut qp = Self::matvec(&x, &w.q, c.heads * hd);
                let mut kp = Self::matvec(&x, &w.k, c.kv_heads * hd);
                let vp = Self::matvec(&x, &w.v, c.kv_heads * hd);
                self.rope(&mut qp, p);
                self.rope(&mut kp, p);
                if let Some(j) = visual_of(p) {
                    cache.insert((l, j), (kp.clone(), vp.clone()));
                }
                q.insert(p, qp);
                kv.insert(p, (kp, vp));
            }
            for p in (0..LAYOUT.len()).filter(|&p| fate(l, p) == Fate::Reuse) {
                let j = visual_of(p).expect("only visual tokens are reused");
                kv.insert(p, cache[&(l, j)].clone());
            }
            for &p in &active {
                let mut attn = vec![0.0f32; c.heads * hd];
                for head in 0..c.heads {
                    let kvh = head / g;
                    let keys: Vec<usize> = kv
                        .keys()
                        .copied()
                        .filter(|&k| k <= p || p >= LAYOUT.action_range().start)
                        .collect();
                    let qh = &q[&p][head * hd..(head + 1) * hd];
                    let scores: Vec<f32> = keys
                        .iter()
                        .map(|k| {
                            let kh = &kv[k].0[kvh * hd..(kvh + 1) * hd];
                            qh.iter().zip(kh).map(|(a, b)| a * b).sum::<f32>() / (hd as f32).sqrt()
                        })
                        .collect();
                    let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let exps: Vec<f32> = scores.iter().map(|s| (s - max).exp()).collect();
                    let z: f32 = exps.iter().sum();
                    for (k, e) in keys.iter().zip(&exps) {
                        let vh = &kv[k].1[kvh * hd..(kvh + 1) * hd];
                        for i in 0..hd {
                            attn[head * hd + i] += e / z * vh[i];
                        }
                    }
                }
                let o = Self::matvec(&attn, &w.o, d);
                let row = h.get_mut(&p).expect("active row");
                row.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
                let x = Self::rms(row, &w.ln2, c.rms_eps);
                let gate = Self::matvec(&x, &w.gate, c.intermediate);
                let up = Self::matvec(&x, &w.up, c.intermediate);
                let act: Vec<f32> = gate
                    .iter()
                    .zip(&up)
                    .map(|(gv, u)| gv / (1.0 + (-gv).exp()) * u)
                    .collect();
                let down = Self::matvec(&act, &w.down, d);
                row.iter_mut().zip(&down).for_each(|(a, b)| *a += b);
            }
        }
        let positions: Vec<usize> = h.keys().copied().collect();
        let out = positions
            .iter()
            .flat_map(|p| Self::rms(&h[p], &self.norm, c.rms_eps))
            .collect();
        (out, positions)
    }
}

/// The deprecated burn-ndarray backend computes the same forward as burn-flex.
#[cfg(feature = "ndarray")]
#[test]
fn ndarray_backend_matches_flex() {
    let flex = model();
    let nd_device = tvcache_model::Backend::NdArray.device();
    let nd = Llama::random(config(), &mut Init::new(7), &nd_device);
    let e = embeds(0);
    let input = Tensor::<2>::from_data(
        TensorData::new(e.clone(), [LAYOUT.len(), config().hidden]),
        &nd_device,
    );
    let got = host(nd.forward_plain(input.unsqueeze(), LAYOUT.action_range().start));
    let diff = max_diff(&got, &plain(&flex, &e));
    assert!(diff <= 1e-5, "max |diff| = {diff}");
}

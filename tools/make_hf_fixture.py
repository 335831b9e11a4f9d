#!/usr/bin/env python3
"""Make the tiny Hugging Face LLaMA fixture under ``fixtures/hf-tiny-llama/``.

tvcache ports Hugging Face's LLaMA to Rust; this fixture is the evidence that
the port matches ``transformers``. The script writes, deterministically:

* ``embeds.npy``           float32 [20, 64] input embeddings, N(0, 1), seed 0
                           (shared by both checkpoints).
* ``causal/``              a ``LlamaForCausalLM`` saved with
                           ``save_pretrained(..., safe_serialization=True)``:
                           ``config.json``, ``generation_config.json``,
                           ``model.safetensors`` (names ``model.layers.0...``,
                           ``model.embed_tokens.weight``, ``model.norm.weight``,
                           ``lm_head.weight``), weights from seed 1.
* ``base/``                a ``LlamaModel`` saved the same way (names without
                           prefix: ``layers.0...``, ``embed_tokens.weight``,
                           ``norm.weight``), weights from seed 2, so a checkpoint
                           mix-up shows.
* ``{causal,base}/expected.npy``  float32 [20, 64]: the backbone's final-norm
                           hidden states, ``LlamaModel(inputs_embeds=embeds[None])
                           .last_hidden_state[0]`` (``model.model`` for the causal
                           model), float32, ``attn_implementation="eager"``,
                           default causal mask, positions 0..19, no cache.
* ``README.md``            what the files are, versions and config.

Config for both: hidden 64, intermediate 160, 3 layers, 4 query heads, 2 kv
heads (grouped-query attention), head_dim 16, rope_theta 50000 (not the
default 10000), rms_norm_eps 1e-5, max_position_embeddings 128, vocab 32, no
attention / MLP biases, untied lm_head, float32.

Weights are made discriminative (the default init, std 0.02, would leave the
activations tiny): every ``nn.Linear`` weight (q/k/v/o, gate/up/down, lm_head)
is overwritten with N(0, 1/in_features) (variance 1/in_features, i.e. std
1/sqrt(in_features)), every RMSNorm weight (input_layernorm,
post_attention_layernorm, final norm) with 1 + 0.1*N(0, 1), and the token
embedding with N(0, 1). All random numbers come from ``numpy.random
.default_rng(seed)`` (PCG64, stable across numpy versions), not torch's RNG.

Config forms. transformers 5.x writes the NEWER form natively:
``"rope_parameters": {"rope_theta": 50000.0, "rope_type": "default"}`` and
``"dtype": "float32"``; ``base/config.json`` is left exactly as written.
``causal/config.json`` is rewritten afterwards into the OLDER (transformers
4.x) form: ``rope_parameters`` removed, top-level ``"rope_theta": 50000.0`` and
``"rope_scaling": null`` added, and ``dtype`` renamed to ``"torch_dtype":
"float32"``. The script checks that transformers reads both back with
rope_theta 50000 and that the reloaded models reproduce ``expected.npy``
bit for bit (with the wrong theta they would not).

Checks run on every invocation:
1. Reload each checkpoint with transformers (no missing / unexpected keys),
   recompute, and require exact equality with ``expected.npy``.
2. A plain-numpy (float64) LLaMA forward, ``numpy_llama_forward`` below,
   reading the weights straight from ``model.safetensors`` (via
   ``safetensors.numpy``, no torch), must match transformers within 1e-5. That
   function is the spec the Rust port must follow.
3. Negative controls: the numpy spec run with a typical porting mistake
   (default rope_theta 10000, norm weights ignored, interleaved GPT-J rotary
   pairs, GQA kv heads tiled instead of repeated, rms_norm_eps 1e-6) must move
   the output clearly away from ``expected.npy`` (> 0.05; > 1e-5 for eps), so
   the fixture is known to catch each of them.
4. Each checkpoint directory stays well under 1 MB.

A rerun with the same versions reproduces every file byte for byte.

Made with Python 3.11, torch 2.15.0 (the default PyPI wheel, +cu132, which
pulls ~5 GB of nvidia-* packages but runs fine on a CPU-only machine) and transformers
5.27.1, safetensors 0.8.0, numpy 2.4.6 (the script prints the versions it ran
with and the README records them). Other transformers versions may save a
slightly different config.json; the weights and inputs do not depend on
torch, the expected outputs only at float32 rounding level.

Rerun (from the repository root; it deletes and rewrites the fixture dir):

    python3 -m venv /root/hf-venv
    /root/hf-venv/bin/pip install torch==2.15.0 transformers==5.27.1 \
        safetensors==0.8.0 numpy==2.4.6
    /root/hf-venv/bin/python tools/make_hf_fixture.py
"""

from __future__ import annotations

import json
import platform
import shutil
import sys
from pathlib import Path

import numpy as np
import safetensors
import safetensors.numpy
import torch
import transformers
from transformers import LlamaConfig, LlamaForCausalLM, LlamaModel

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "hf-tiny-llama"

SEQ_LEN = 20
EMBEDS_SEED = 0
CAUSAL_SEED = 1
BASE_SEED = 2
ROPE_THETA = 50000.0
REF_TOL = 1e-5
MAX_DIR_BYTES = 1_000_000

CONFIG = dict(
    vocab_size=32,
    hidden_size=64,
    intermediate_size=160,
    num_hidden_layers=3,
    num_attention_heads=4,
    num_key_value_heads=2,
    head_dim=16,
    hidden_act="silu",
    max_position_embeddings=128,
    rms_norm_eps=1e-5,
    rope_parameters={"rope_theta": ROPE_THETA, "rope_type": "default"},
    attention_bias=False,
    mlp_bias=False,
    tie_word_embeddings=False,
    dtype="float32",
)


# --------------------------------------------------------------------------
# The spec: a plain-numpy LLaMA backbone forward (what the Rust port mirrors).
# --------------------------------------------------------------------------

def rms_norm(x: np.ndarray, weight: np.ndarray, eps: float) -> np.ndarray:
    """weight * x / sqrt(mean(x^2 over the last axis) + eps)."""
    return weight * (x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps))


def rotary_cos_sin(seq_len: int, head_dim: int, theta: float):
    """HF default RoPE: inv_freq[i] = theta^(-2i/head_dim), i < head_dim/2.

    The angle table is duplicated, not interleaved: cos/sin have shape
    [seq, head_dim] with columns j and j + head_dim/2 sharing a frequency.
    """
    inv_freq = 1.0 / theta ** (np.arange(0, head_dim, 2, dtype=np.float64) / head_dim)
    angles = np.arange(seq_len, dtype=np.float64)[:, None] * inv_freq[None, :]
    emb = np.concatenate([angles, angles], axis=-1)
    return np.cos(emb), np.sin(emb)


def rotate_half(x: np.ndarray) -> np.ndarray:
    """[x1, x2] -> [-x2, x1], halves split along the last axis (HF layout)."""
    half = x.shape[-1] // 2
    return np.concatenate([-x[..., half:], x[..., :half]], axis=-1)


def silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-x))


def numpy_llama_forward(weights: dict, prefix: str, cfg: dict, embeds: np.ndarray) -> np.ndarray:
    """LLaMA backbone on inputs_embeds [seq, hidden] -> final-norm hidden states.

    ``weights`` maps safetensors names to arrays; ``prefix`` is "model." for a
    LlamaForCausalLM checkpoint and "" for a LlamaModel one. nn.Linear stores
    weight as [out_features, in_features], so y = x @ W.T.
    """
    w = {k: v.astype(np.float64) for k, v in weights.items()}
    hidden, n_heads, n_kv = cfg["hidden_size"], cfg["num_attention_heads"], cfg["num_key_value_heads"]
    head_dim, eps = cfg["head_dim"], cfg["rms_norm_eps"]
    seq = embeds.shape[0]
    cos, sin = rotary_cos_sin(seq, head_dim, cfg["rope_theta"])
    # Causal mask: query position i sees key positions j <= i.
    causal = np.tril(np.ones((seq, seq), dtype=bool))

    x = embeds.astype(np.float64)
    for layer in range(cfg["num_hidden_layers"]):
        p = f"{prefix}layers.{layer}."

        # --- self-attention block (pre-norm, residual) ---
        h = rms_norm(x, w[p + "input_layernorm.weight"], eps)
        q = h @ w[p + "self_attn.q_proj.weight"].T  # [seq, n_heads * head_dim]
        k = h @ w[p + "self_attn.k_proj.weight"].T  # [seq, n_kv * head_dim]
        v = h @ w[p + "self_attn.v_proj.weight"].T
        q = q.reshape(seq, n_heads, head_dim).transpose(1, 0, 2)  # [heads, seq, head_dim]
        k = k.reshape(seq, n_kv, head_dim).transpose(1, 0, 2)
        v = v.reshape(seq, n_kv, head_dim).transpose(1, 0, 2)
        q = q * cos + rotate_half(q) * sin
        k = k * cos + rotate_half(k) * sin
        # GQA: query head hq uses kv head hq // (n_heads // n_kv) (repeat, not tile).
        group = n_heads // n_kv
        k = np.repeat(k, group, axis=0)
        v = np.repeat(v, group, axis=0)
        scores = q @ k.transpose(0, 2, 1) / np.sqrt(head_dim)  # [heads, seq, seq]
        scores = np.where(causal, scores, -np.inf)
        scores = scores - scores.max(axis=-1, keepdims=True)
        probs = np.exp(scores)
        probs = probs / probs.sum(axis=-1, keepdims=True)
        attn = (probs @ v).transpose(1, 0, 2).reshape(seq, n_heads * head_dim)
        x = x + attn @ w[p + "self_attn.o_proj.weight"].T

        # --- SwiGLU MLP block (pre-norm, residual) ---
        h = rms_norm(x, w[p + "post_attention_layernorm.weight"], eps)
        gate = silu(h @ w[p + "mlp.gate_proj.weight"].T)
        up = h @ w[p + "mlp.up_proj.weight"].T
        x = x + (gate * up) @ w[p + "mlp.down_proj.weight"].T

    return rms_norm(x, w[prefix + "norm.weight"], eps)


# --------------------------------------------------------------------------
# Building, saving and checking the checkpoints.
# --------------------------------------------------------------------------

def negative_controls(weights: dict, prefix: str, cfg: dict, embeds: np.ndarray, expected: np.ndarray) -> dict:
    """Max |diff| from expected of the spec run with a typical porting mistake.

    Each mistake is emulated by changing only the config or the weights fed to
    ``numpy_llama_forward``; every one must move the output clearly, or the
    fixture would not catch it.
    """
    n_heads, n_kv, d = cfg["num_attention_heads"], cfg["num_key_value_heads"], cfg["head_dim"]

    mistakes = {}
    mistakes["rope_theta 10000 (default)"] = (weights, dict(cfg, rope_theta=10000.0))
    ones = {k: (np.ones_like(v) if k.endswith("layernorm.weight") or k == prefix + "norm.weight" else v)
            for k, v in weights.items()}
    mistakes["norm weights ignored"] = (ones, cfg)
    # Interleaved (GPT-J) rotary pairs (2i, 2i+1) == half-split on q/k with
    # each head's features reordered evens-then-odds (q.k is unchanged).
    evens_odds = np.concatenate([np.arange(0, d, 2), np.arange(1, d, 2)])
    inter = dict(weights)
    for layer in range(cfg["num_hidden_layers"]):
        for proj, heads in (("q_proj", n_heads), ("k_proj", n_kv)):
            name = f"{prefix}layers.{layer}.self_attn.{proj}.weight"
            inter[name] = weights[name][np.concatenate([h * d + evens_odds for h in range(heads)])]
    mistakes["interleaved rotary pairs"] = (inter, cfg)
    # kv head for query head h taken as h % n_kv (tile) instead of h // group
    # (repeat) == repeat with the query heads sorted by h % n_kv, reordering
    # q_proj rows and o_proj columns alike.
    head_order = sorted(range(n_heads), key=lambda h: h % n_kv)
    feat = np.concatenate([h * d + np.arange(d) for h in head_order])
    tiled = dict(weights)
    for layer in range(cfg["num_hidden_layers"]):
        p = f"{prefix}layers.{layer}.self_attn."
        tiled[p + "q_proj.weight"] = weights[p + "q_proj.weight"][feat]
        tiled[p + "o_proj.weight"] = weights[p + "o_proj.weight"][:, feat]
    mistakes["GQA kv heads tiled, not repeated"] = (tiled, cfg)
    mistakes["rms_norm_eps 1e-6"] = (weights, dict(cfg, rms_norm_eps=1e-6))

    return {
        what: float(np.max(np.abs(numpy_llama_forward(w, prefix, c, embeds) - expected)))
        for what, (w, c) in mistakes.items()
    }


def discriminative_init(model: torch.nn.Module, seed: int) -> None:
    """Overwrite every parameter from a numpy RNG, in named_parameters order."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, torch.nn.Linear):
                out_f, in_f = module.weight.shape
                vals = rng.standard_normal((out_f, in_f)) / np.sqrt(in_f)
                module.weight.copy_(torch.from_numpy(vals.astype(np.float32)))
                assert module.bias is None, name
            elif isinstance(module, torch.nn.Embedding):
                vals = rng.standard_normal(tuple(module.weight.shape))
                module.weight.copy_(torch.from_numpy(vals.astype(np.float32)))
            elif type(module).__name__ == "LlamaRMSNorm":
                vals = 1.0 + 0.1 * rng.standard_normal(tuple(module.weight.shape))
                module.weight.copy_(torch.from_numpy(vals.astype(np.float32)))


def backbone_output(backbone: LlamaModel, embeds: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        out = backbone(
            inputs_embeds=torch.from_numpy(embeds)[None],
            position_ids=torch.arange(embeds.shape[0])[None],
            use_cache=False,
        )
    return out.last_hidden_state[0].numpy().astype(np.float32)


def to_old_config_form(path: Path) -> None:
    """Rewrite a transformers-5 config.json into the transformers-4 form."""
    cfg = json.loads(path.read_text())
    rope = cfg.pop("rope_parameters")
    assert rope == {"rope_theta": ROPE_THETA, "rope_type": "default"}, rope
    cfg["rope_theta"] = rope["rope_theta"]
    cfg["rope_scaling"] = None
    cfg["torch_dtype"] = cfg.pop("dtype")
    path.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")


def build(kind: str, seed: int, embeds: np.ndarray) -> None:
    cls = LlamaForCausalLM if kind == "causal" else LlamaModel
    torch.manual_seed(seed)  # only for the (fully overwritten) default init
    model = cls(LlamaConfig(**CONFIG, attn_implementation="eager")).eval()
    discriminative_init(model, seed)
    out_dir = OUT / kind
    model.save_pretrained(out_dir, safe_serialization=True)
    for f in out_dir.iterdir():
        f.chmod(0o644)  # safetensors writes 0600
    backbone = model.model if kind == "causal" else model
    np.save(out_dir / "expected.npy", backbone_output(backbone, embeds))
    if kind == "causal":
        to_old_config_form(out_dir / "config.json")


def verify(kind: str, embeds: np.ndarray) -> dict:
    out_dir = OUT / kind
    cls = LlamaForCausalLM if kind == "causal" else LlamaModel
    prefix = "model." if kind == "causal" else ""
    expected = np.load(out_dir / "expected.npy")
    assert expected.dtype == np.float32 and expected.shape == (SEQ_LEN, CONFIG["hidden_size"])

    raw_cfg = json.loads((out_dir / "config.json").read_text())
    form = "old (top-level rope_theta)" if "rope_theta" in raw_cfg else "new (rope_parameters)"
    assert ("rope_theta" in raw_cfg) == (kind == "causal") and ("rope_parameters" in raw_cfg) == (kind == "base")

    # 1. transformers reloads it (config form included) and reproduces expected exactly.
    model, info = cls.from_pretrained(
        out_dir, attn_implementation="eager", dtype=torch.float32, output_loading_info=True
    )
    model.eval()
    problems = {k: v for k, v in info.items() if v}
    assert not problems, f"{kind}: loading info {problems}"
    assert model.config.rope_parameters["rope_theta"] == ROPE_THETA, model.config.rope_parameters
    assert model.config.rope_parameters["rope_type"] == "default"
    assert model.config.num_key_value_heads == 2 and model.config.head_dim == 16
    backbone = model.model if kind == "causal" else model
    recomputed = backbone_output(backbone, embeds)
    assert np.array_equal(recomputed, expected), f"{kind}: reload differs from expected.npy"

    # 2. The numpy spec matches transformers.
    weights = safetensors.numpy.load_file(str(out_dir / "model.safetensors"))
    names = sorted(weights)
    if kind == "causal":
        assert "lm_head.weight" in names and "model.embed_tokens.weight" in names
        assert all(n == "lm_head.weight" or n.startswith("model.") for n in names), names
    else:
        assert not any(n.startswith("model.") or n.startswith("lm_head") for n in names), names
    ref_cfg = dict(CONFIG, rope_theta=ROPE_THETA)
    ref = numpy_llama_forward(weights, prefix, ref_cfg, embeds.astype(np.float64))
    ref_diff = float(np.max(np.abs(ref - expected.astype(np.float64))))
    assert ref_diff < REF_TOL, f"{kind}: numpy reference differs by {ref_diff}"

    controls = negative_controls(weights, prefix, ref_cfg, embeds.astype(np.float64), expected.astype(np.float64))
    for what, diff in controls.items():
        floor = 1e-5 if "eps" in what else 0.05  # eps only shifts outputs slightly
        assert diff > floor, f"{kind}: the fixture does not catch '{what}' (diff {diff})"

    # 3. Small.
    size = sum(f.stat().st_size for f in out_dir.iterdir())
    assert size < MAX_DIR_BYTES, f"{kind}: {size} bytes"

    return dict(
        form=form,
        ref_diff=ref_diff,
        controls=controls,
        max_abs=float(np.max(np.abs(expected))),
        tensors=[(n, list(weights[n].shape)) for n in names],
        size=size,
    )


def write_readme(versions: dict, results: dict) -> None:
    files = sorted(p for p in OUT.rglob("*") if p.is_file() and p.name != "README.md")
    file_lines = "\n".join(f"| `{p.relative_to(OUT)}` | {p.stat().st_size} |" for p in files)
    controls_text = "; ".join(
        f"{what} {min(r['controls'][what] for r in results.values()):.1e}" for what in results["base"]["controls"]
    )
    cfg_lines = "\n".join(
        f"| `{k}` | `{json.dumps(v)}` |" for k, v in CONFIG.items() if k != "dtype"
    )
    text = f"""# hf-tiny-llama

A tiny random LLaMA in Hugging Face format, used to prove that tvcache's Rust
LLaMA matches `transformers`. Made by `tools/make_hf_fixture.py` (its
docstring has the details); rerun from the repository root with

    /root/hf-venv/bin/pip install torch=={versions['torch'].split('+')[0]} transformers=={versions['transformers']} safetensors=={versions['safetensors']} numpy=={versions['numpy']}
    /root/hf-venv/bin/python tools/make_hf_fixture.py

Versions used: Python {versions['python']}, torch {versions['torch']} (CPU),
transformers {versions['transformers']}, safetensors {versions['safetensors']},
numpy {versions['numpy']}.

## Files

| file | bytes |
| --- | --- |
{file_lines}

* `embeds.npy`: float32 `[20, 64]` input embeddings, N(0, 1), numpy seed {EMBEDS_SEED}; used for both checkpoints.
* `causal/`: `LlamaForCausalLM.save_pretrained(..., safe_serialization=True)`, weights seed {CAUSAL_SEED}.
  Tensor names carry the `model.` prefix, plus `lm_head.weight` (untied).
  `config.json` is in the OLDER form: top-level `"rope_theta": 50000.0`,
  `"rope_scaling": null`, `"torch_dtype": "float32"` (rewritten by the script).
* `base/`: `LlamaModel.save_pretrained(...)`, weights seed {BASE_SEED}; names without prefix.
  `config.json` is in the NEWER form, as transformers 5 writes it:
  `"rope_parameters": {{"rope_theta": 50000.0, "rope_type": "default"}}`, `"dtype": "float32"`.
* `*/expected.npy`: float32 `[20, 64]`, the backbone's final-norm hidden states
  `LlamaModel(inputs_embeds=embeds[None]).last_hidden_state[0]` (`model.model` for
  the causal checkpoint), eager attention, causal mask, positions 0..19, no cache.
  Max |value|: causal {results['causal']['max_abs']:.4f}, base {results['base']['max_abs']:.4f}.

Weights: every Linear weight N(0, 1/in_features) (variance), every RMSNorm
weight 1 + 0.1·N(0, 1), embeddings N(0, 1), so that activations stay O(1) and a
port that ignores norm weights, RoPE theta, GQA head mapping or the checkpoint
prefix fails. A float64 numpy reference forward in the script
(`numpy_llama_forward`, the spec for the Rust port) matches transformers to
within {max(r['ref_diff'] for r in results.values()):.1e} (bound {REF_TOL:g}). Run with a typical porting mistake it is off
by at least: {controls_text}.

## Config (both checkpoints)

| key | value |
| --- | --- |
{cfg_lines}
| dtype | `"float32"` |

(`causal/config.json` spells the RoPE entry as the older top-level
`"rope_theta": 50000.0` and the dtype as `"torch_dtype"`; see above.)
"""
    (OUT / "README.md").write_text(text)


def main() -> None:
    torch.set_num_threads(1)  # same reduction order every run
    versions = dict(
        python=platform.python_version(),
        torch=torch.__version__,
        transformers=transformers.__version__,
        safetensors=safetensors.__version__,
        numpy=np.__version__,
    )
    print("versions:", versions)

    if OUT.exists():
        shutil.rmtree(OUT)
    OUT.mkdir(parents=True)
    embeds = np.random.default_rng(EMBEDS_SEED).standard_normal((SEQ_LEN, CONFIG["hidden_size"])).astype(np.float32)
    np.save(OUT / "embeds.npy", embeds)

    build("causal", CAUSAL_SEED, embeds)
    build("base", BASE_SEED, embeds)

    results = {kind: verify(kind, embeds) for kind in ("causal", "base")}
    exp_c, exp_b = (np.load(OUT / k / "expected.npy") for k in ("causal", "base"))
    assert not np.allclose(exp_c, exp_b, atol=1e-2), "the two checkpoints should differ"

    for kind, r in results.items():
        print(f"\n[{kind}] config form: {r['form']}; dir size {r['size']} bytes")
        print(f"[{kind}] max |expected| = {r['max_abs']:.6f}")
        print(f"[{kind}] max |numpy ref - transformers| = {r['ref_diff']:.3e}")
        print(f"[{kind}] reload with transformers reproduces expected.npy exactly")
        for what, diff in r["controls"].items():
            print(f"[{kind}] control, spec with {what}: max |diff| = {diff:.3e}")
        for name, shape in r["tensors"]:
            print(f"    {name} {shape}")
    write_readme(versions, results)
    print(f"\nwrote {OUT}")


if __name__ == "__main__":
    sys.exit(main())

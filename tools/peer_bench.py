"""The PyTorch half of tvcache's peer benchmark (``cargo xtask bench-peer``).

``cargo bench -p tvcache-model --bench forward -- --peer DIR`` writes, for each configuration
(``bench``: the reference-size backbone; ``bundled``: the bundled policy's backbone), the backbone
as ``config.json`` + ``model.safetensors``, the token layout, the input embeddings, every plan of
the forward benchmark and the hidden states burn computed for it. This script does the same work
in PyTorch, on the same weights and inputs, and writes ``DIR/<config>/torch.json``:

* ``hf_full``: transformers' ``LlamaModel`` on the full sequence (``inputs_embeds``, the same
  additive mask as tvcache's: causal, the action queries bidirectional; positions 0..L-1), the
  model a user would pick instead;
* ``planned``: every plan by a plain-torch LLaMA forward that really skips the reused tokens
  (computed rows only carry the hidden state; reused tokens' keys and values come from a cache
  filled by a full step first, as burn's benchmark does), with
  ``torch.nn.functional.scaled_dot_product_attention``.

Both are checked against burn's hidden states (largest absolute difference), so the comparison
is between the same computations. Then one training step of the bundled policy's shape
(``DIR/train.json``: the patch embedding, prompt, proprio and action queries around a
``LlamaModel``, L1 loss, AdamW, gradient clipping at 1, batch 16) is timed into
``DIR/torch_train.json``. Every sample is kept; the medians and ratios are printed by
``cargo xtask bench-peer``.

Threads: as many as this process may run on (``os.sched_getaffinity``), as burn's rayon pool.

Usage: python tools/peer_bench.py DIR
Environment: tools/requirements-peer.txt.
"""

import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from transformers import LlamaConfig, LlamaModel

WARMUP = 3
RUNS = 15
TRAIN_STEPS = 6


def hf_config(cfg: dict, vocab: int = 2) -> LlamaConfig:
    """transformers' config for tvcache's ``config.json`` (both RoPE forms)."""
    theta = cfg.get("rope_theta") or cfg["rope_parameters"]["rope_theta"]
    return LlamaConfig(
        vocab_size=vocab,
        hidden_size=cfg["hidden_size"],
        intermediate_size=cfg["intermediate_size"],
        num_hidden_layers=cfg["num_hidden_layers"],
        num_attention_heads=cfg["num_attention_heads"],
        num_key_value_heads=cfg["num_key_value_heads"],
        head_dim=cfg["head_dim"],
        rms_norm_eps=cfg["rms_norm_eps"],
        max_position_embeddings=cfg["max_position_embeddings"],
        rope_parameters={"rope_type": "default", "rope_theta": theta},
        attention_bias=cfg["attention_bias"],
        mlp_bias=cfg["mlp_bias"],
        attn_implementation="sdpa",
        bos_token_id=None,
        eos_token_id=None,
        pad_token_id=None,
    )


def allowed(q_pos, k_pos, bidirectional_from):
    """tvcache's mask: query q sees key k when pos_k <= pos_q, or when q is an action query."""
    q = torch.as_tensor(q_pos)[:, None]
    k = torch.as_tensor(k_pos)[None, :]
    return (k <= q) | (q >= bidirectional_from)


def additive(mask_bool):
    return torch.zeros(mask_bool.shape).masked_fill(~mask_bool, float("-inf"))


class Layout:
    def __init__(self, d: dict):
        self.bos, self.visual, self.text = d["bos"], d["visual"], d["text"]
        self.proprio, self.action = d["proprio"], d["action"]
        self.len = self.bos + self.visual + self.text + self.proprio + self.action
        self.tail_start = self.bos + self.visual
        self.action_start = self.len - self.action


class PlannedLlama:
    """A plain-torch LLaMA whose forward computes only the plan's computed visual tokens."""

    def __init__(self, sd: dict, cfg: dict):
        self.layers = cfg["num_hidden_layers"]
        self.heads = cfg["num_attention_heads"]
        self.kv_heads = cfg["num_key_value_heads"]
        self.hd = cfg["head_dim"]
        self.eps = cfg["rms_norm_eps"]
        theta = cfg.get("rope_theta") or cfg["rope_parameters"]["rope_theta"]
        self.inv_freq = 1.0 / (theta ** (torch.arange(0, self.hd, 2, dtype=torch.float32) / self.hd))
        w = lambda name: sd[name]
        self.w = [
            {
                k: w(f"model.layers.{i}.{n}.weight")
                for k, n in [
                    ("ln1", "input_layernorm"),
                    ("ln2", "post_attention_layernorm"),
                    ("q", "self_attn.q_proj"),
                    ("k", "self_attn.k_proj"),
                    ("v", "self_attn.v_proj"),
                    ("o", "self_attn.o_proj"),
                    ("gate", "mlp.gate_proj"),
                    ("up", "mlp.up_proj"),
                    ("down", "mlp.down_proj"),
                ]
            }
            for i in range(self.layers)
        ]
        self.norm = w("model.norm.weight")

    def rms(self, x, g):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * g

    def rope(self, x, pos):
        # x: [n, heads, hd]; HF's half-split rotation
        freqs = torch.as_tensor(pos, dtype=torch.float32)[:, None] * self.inv_freq[None]
        emb = torch.cat([freqs, freqs], -1)
        cos, sin = emb.cos()[:, None, :], emb.sin()[:, None, :]
        half = self.hd // 2
        rot = torch.cat([-x[..., half:], x[..., :half]], -1)
        return x * cos + rot * sin

    def new_cache(self, visual):
        z = lambda: torch.zeros(self.kv_heads, visual, self.hd)
        return [z() for _ in range(self.layers)], [z() for _ in range(self.layers)]

    def forward(self, embeds, layout: Layout, reuse_from, cache):
        """``reuse_from[j]``: the first layer visual token j is reused at (None: never)."""
        keys_cache, values_cache = cache
        bos = list(range(layout.bos))
        tail = list(range(layout.tail_start, layout.len))
        h = embeds
        row_tokens = None  # the visual tokens h carries, in order (None: the whole sequence)
        for l in range(self.layers):
            computed = [j for j in range(layout.visual) if reuse_from[j] is None or reuse_from[j] > l]
            if row_tokens is None or len(computed) != len(row_tokens):
                if row_tokens is None:
                    index = bos + [layout.bos + j for j in computed] + tail
                else:
                    at = {j: layout.bos + r for r, j in enumerate(row_tokens)}
                    n = layout.bos + len(row_tokens)
                    index = bos + [at[j] for j in computed] + list(range(n, n + len(tail)))
                if row_tokens is not None or len(computed) != layout.visual:
                    h = h[index]
                row_tokens = computed
            nc = len(computed)
            q_pos = bos + [layout.bos + j for j in computed] + tail
            k_pos = bos + [layout.bos + j for j in range(layout.visual)] + tail
            W = self.w[l]
            x = self.rms(h, W["ln1"])
            n = x.shape[0]
            q = self.rope(F.linear(x, W["q"]).view(n, self.heads, self.hd), q_pos)
            k = self.rope(F.linear(x, W["k"]).view(n, self.kv_heads, self.hd), q_pos)
            v = F.linear(x, W["v"]).view(n, self.kv_heads, self.hd)
            idx = torch.as_tensor(computed, dtype=torch.long)
            keys_cache[l][:, idx] = k[layout.bos : layout.bos + nc].transpose(0, 1)
            values_cache[l][:, idx] = v[layout.bos : layout.bos + nc].transpose(0, 1)
            kt = k.transpose(0, 1)
            vt = v.transpose(0, 1)
            K = torch.cat([kt[:, : layout.bos], keys_cache[l], kt[:, layout.bos + nc :]], 1)
            V = torch.cat([vt[:, : layout.bos], values_cache[l], vt[:, layout.bos + nc :]], 1)
            mask = allowed(q_pos, k_pos, layout.action_start)
            out = F.scaled_dot_product_attention(
                q.transpose(0, 1)[None], K[None], V[None], attn_mask=mask, enable_gqa=True
            )
            h = h + F.linear(out[0].transpose(0, 1).reshape(n, -1), W["o"])
            x = self.rms(h, W["ln2"])
            h = h + F.linear(F.silu(F.linear(x, W["gate"])) * F.linear(x, W["up"]), W["down"])
        return self.rms(h, self.norm)


def timed(fn):
    samples = []
    for i in range(WARMUP + RUNS):
        start = time.perf_counter()
        out = fn()
        elapsed = (time.perf_counter() - start) * 1e3
        if i >= WARMUP:
            samples.append(elapsed)
    return samples, out


def forward_config(cdir: Path) -> dict:
    cfg = json.loads((cdir / "config.json").read_text())
    burn = json.loads((cdir / "burn.json").read_text())
    layout = Layout(burn["layout"])
    sd = load_file(str(cdir / "model.safetensors"))
    embeds = torch.from_numpy(np.load(cdir / "embeds.npy"))
    result = {"config": burn["config"], "threads": torch.get_num_threads()}

    # transformers' LlamaModel, the full sequence.
    model = LlamaModel(hf_config(cfg)).eval()
    missing, unexpected = model.load_state_dict(
        {k.removeprefix("model."): v for k, v in sd.items()}, strict=False
    )
    assert missing == ["embed_tokens.weight"] and not unexpected, (missing, unexpected)
    positions = list(range(layout.len))
    mask = additive(allowed(positions, positions, layout.action_start))[None, None]
    position_ids = torch.arange(layout.len)[None]
    full_burn = torch.from_numpy(np.load(cdir / burn["plans"][0]["hidden"]))
    with torch.inference_mode():
        hf = lambda: model(
            inputs_embeds=embeds[None], attention_mask=mask, position_ids=position_ids, use_cache=False
        ).last_hidden_state[0]
        samples, out = timed(hf)
    result["hf_full"] = {"samples_ms": samples, "max_abs_diff": float((out - full_burn).abs().max())}

    # The planned forward, every plan.
    planned = PlannedLlama(sd, cfg)
    cache = planned.new_cache(layout.visual)
    result["planned"] = []
    everything = [None] * layout.visual
    with torch.inference_mode():
        for plan in burn["plans"]:
            planned.forward(embeds, layout, everything, cache)
            samples, out = timed(lambda: planned.forward(embeds, layout, plan["reuse_from"], cache))
            expected = torch.from_numpy(np.load(cdir / plan["hidden"]))
            result["planned"].append(
                {
                    "name": plan["name"],
                    "samples_ms": samples,
                    "max_abs_diff": float((out - expected).abs().max()),
                }
            )
    return result


class TorchVla(torch.nn.Module):
    """The bundled policy's shape around transformers' LlamaModel (tvcache-model's ``Vla``)."""

    def __init__(self, t: dict):
        super().__init__()
        cfg = t["backbone"]
        d = cfg["hidden_size"]
        self.backbone = LlamaModel(hf_config(cfg))
        self.patch_embed = torch.nn.Linear(t["patch_values"], d)
        self.visual_pos = torch.nn.Parameter(torch.randn(t["visual"], d) * 0.5)
        self.word_embed = torch.nn.Embedding(t["vocab"], d)
        self.bos = torch.nn.Parameter(torch.randn(1, d))
        self.proprio = torch.nn.Linear(t["proprio"], d) if t["proprio"] else None
        self.queries = torch.nn.Parameter(torch.randn(t["chunk"], d))
        self.head = torch.nn.Linear(d, t["action"])
        self.chunk = t["chunk"]

    def forward(self, patches, prompt, proprio, mask, position_ids):
        b = patches.shape[0]
        parts = [
            self.bos.expand(b, 1, -1),
            self.patch_embed(patches) + self.visual_pos,
            self.word_embed(prompt),
        ]
        if self.proprio is not None:
            parts.append(self.proprio(proprio))
        parts.append(self.queries.expand(b, -1, -1))
        x = torch.cat(parts, 1)
        h = self.backbone(inputs_embeds=x, attention_mask=mask, position_ids=position_ids, use_cache=False)
        return self.head(h.last_hidden_state[:, -self.chunk :])


def train_step(dir_: Path) -> dict:
    t = json.loads((dir_ / "train.json").read_text())
    torch.manual_seed(0)
    vla = TorchVla(t).train()
    b = t["batch"]
    patches = torch.randn(b, t["visual"], t["patch_values"]) * 0.5
    prompt = torch.randint(0, t["vocab"], (b, t["prompt"]))
    proprio = torch.randn(b, 1, t["proprio"]) * 0.5 if t["proprio"] else None
    targets = torch.randn(b, t["chunk"], t["action"]) * 0.3
    seq = 1 + t["visual"] + t["prompt"] + (1 if t["proprio"] else 0) + t["chunk"]
    positions = list(range(seq))
    mask = additive(allowed(positions, positions, seq - t["chunk"]))[None, None]
    position_ids = torch.arange(seq)[None]
    opt = torch.optim.AdamW(vla.parameters(), lr=1e-4, weight_decay=0.01)
    samples = []
    for step in range(TRAIN_STEPS + 1):
        start = time.perf_counter()
        opt.zero_grad()
        loss = (vla(patches, prompt, proprio, mask, position_ids) - targets).abs().mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vla.parameters(), 1.0)
        opt.step()
        if step > 0:
            samples.append((time.perf_counter() - start) * 1e3)
    return {"batch": b, "samples_ms": samples, "threads": torch.get_num_threads()}


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: python tools/peer_bench.py DIR (written by the burn side)")
    dir_ = Path(sys.argv[1])
    torch.set_num_threads(len(os.sched_getaffinity(0)))
    for cdir in sorted(p for p in dir_.iterdir() if (p / "burn.json").is_file()):
        result = forward_config(cdir)
        (cdir / "torch.json").write_text(json.dumps(result, indent=1) + "\n")
        full = statistics.median(result["planned"][0]["samples_ms"])
        print(f"torch {result['config']}: planned full {full:.2f} ms, "
              f"LlamaModel {statistics.median(result['hf_full']['samples_ms']):.2f} ms, "
              f"largest |diff| to burn {max(p['max_abs_diff'] for p in result['planned']):.2e} "
              f"(LlamaModel {result['hf_full']['max_abs_diff']:.2e})")
    train = train_step(dir_)
    (dir_ / "torch_train.json").write_text(json.dumps(train, indent=1) + "\n")
    print(f"torch training step: median {statistics.median(train['samples_ms']):.1f} ms")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""DAgger for a tvcache policy on Meta-World (v3), with the scripted experts as labellers.

This is a tool around tvcache, not part of it: tvcache itself never runs Python.
Behaviour cloning learns from the states the expert visits; once the policy errs it reaches
states no demonstration shows, and its errors compound (Ross, Gordon and Bagnell, "A Reduction
of Imitation Learning and Structured Prediction to No-Regret Online Learning", AISTATS 2011).
DAgger closes that gap: roll the current policy out, label every state it visits with the
expert's action, add those episodes to the training data, fine-tune, repeat. Every round r
(1, 2, ...):

1. serves the policy of the previous round (round 1: ``--model``) with
   ``tvcache serve --method vanilla`` (every token computed) on a free local port;
2. rolls it out in closed loop through the unmodified ``openpi-client``, exactly as
   ``tools/eval_metaworld.py`` runs an episode (the recorder's env, camera, 224 x 224 frames,
   prompt and state; a query every ``--query-every`` ticks, each action row held for 4 env
   steps), on ``--episodes-per-task`` new seeds per task;
3. at every 20 Hz tick records the frame, the state and the scripted expert's action for that
   state (``metaworld.policies``), and writes the rollout as an episode in the format of
   ``docs/episodes.md`` under ``WORK/episodes/round_<r>/``: ``actions`` are the expert's
   labels, ``"labels": "expert"`` says so, ``success`` is the rollout's, and the rows the
   policy actually executed are kept in the extra field ``executed_actions``, and the
   object's and goal's positions as ``privileged`` (as the recorder's ``--privileged``);
4. fine-tunes with ``tvcache train --init <previous policy>`` on everything under
   ``WORK/episodes/`` (the expert data, linked in once, and every round so far) into
   ``WORK/train_<r>/``; ``tvcache train`` keeps failed rollouts because their labels are the
   expert's. A policy with an auxiliary head keeps training it with ``--aux-weight W``.

With ``--beta B`` the expert's labels are executed instead of the policy's rows for a whole
query with probability ``B * 0.5 ** (r - 1)`` (DAgger's mixture policy). The default 0 runs the
policy alone: Ross et al. report that executing the expert only in the first iteration works
well in practice, and that iteration is the recorded expert data the policy was trained on.

Seeds. Round r, episode i of a task uses seed ``--seed-start + (r - 1) * episodes + i``; every
seed must lie in 400..999: below is where this project's recorded training and replay data
lives (100..329 so far), from 1000 up the closed-loop evaluation
(``tools/eval_metaworld.py``), so a DAgger rollout never shares a seed with either.

Resumable: ``WORK/dagger.json`` holds the configuration (a different one is refused, except
the fine-tuning budget ``--train-steps``/``--lr``/``--warmup``, which applies to the rounds
not yet trained and is recorded per round); an
episode directory holding ``episode.json`` is complete (it is written last) and is not rolled
out again; a round's training continues with ``--resume`` from its newest checkpoint; a round
whose ``WORK/train_<r>/model/`` exists is done. ``WORK/rounds.jsonl`` gets one line per round:
the rollout's successes per task (the previous policy, on that round's seeds), frames added,
the fine-tuning budget and its wall time. Kill it at any point and run the same command again.

Set-up: the closed-loop evaluator's environment (``tools/requirements-eval.txt``):

    apt-get update && apt-get install -y libegl1 libgl1 libegl-mesa0 libgles2 libosmesa6
    python3 -m venv /root/eval-venv && /root/eval-venv/bin/pip install -r tools/requirements-eval.txt
    cargo build --release -p tvcache-cli
    /root/eval-venv/bin/python tools/dagger_metaworld.py --model fixtures/model \\
        --expert-data data --work dagger --rounds 3 --train-steps 600
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

sys.dont_write_bytecode = True  # no __pycache__ in tools/ from the imports below
sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_metaworld as ev  # noqa: E402  (the closed-loop conventions)
import record_metaworld as rec  # noqa: E402  (the recorder's env, camera and file layout)

SEED_MIN, SEED_MAX = 400, 999
AFTER_SUCCESS_TICKS = round(rec.AFTER_SUCCESS_SECONDS * ev.POLICY_HZ)  # as the recorder
HORIZON_TICKS = ev.HORIZON // ev.ACTION_REPEAT
REPO = Path(__file__).resolve().parent.parent
# Fields of dagger.json that must not change between invocations on one --work. The
# fine-tuning budget (--train-steps, --lr, --warmup) may: it applies to the rounds not yet
# trained, and rounds.jsonl records what each round used.
CONFIG_FIELDS = ("model", "expert_data", "tasks", "episodes_per_task", "seed_start",
                 "query_every", "camera", "beta", "checkpoint_every", "batch_size",
                 "paraphrases", "seed")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description="DAgger rounds for a tvcache policy on Meta-World v3 with scripted experts.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--model", required=True, type=Path, help="the policy of round 0")
    p.add_argument("--expert-data", required=True, type=Path,
                   help="the expert episodes it was trained on (tools/record_metaworld.py)")
    p.add_argument("--work", required=True, type=Path, help="work directory (resumed)")
    p.add_argument("--rounds", type=int, default=3, help="DAgger rounds to have run at the end")
    p.add_argument("--tasks", nargs="+", default=ev.DEFAULT_TASKS,
                   help="MT10 env names (space- or comma-separated), or MT10 for all ten")
    p.add_argument("--episodes-per-task", type=int, default=20, help="rollouts per task and round")
    p.add_argument("--seed-start", type=int, default=400,
                   help=f"seed of round 1's first rollout ({SEED_MIN}..{SEED_MAX})")
    p.add_argument("--query-every", type=int, default=4,
                   help="action rows executed per query, as tools/eval_metaworld.py")
    p.add_argument("--camera", default="corner4", help="camera name, as in the recorder")
    p.add_argument("--beta", type=float, default=0.0,
                   help="round 1's probability of executing the expert for a query (halved "
                        "each round)")
    p.add_argument("--train-steps", type=int, default=600, help="fine-tuning steps per round")
    p.add_argument("--lr", type=float, default=3e-4, help="fine-tuning peak learning rate")
    p.add_argument("--warmup", type=int, default=100, help="fine-tuning warm-up steps")
    p.add_argument("--batch-size", type=int, default=16, help="samples per step")
    p.add_argument("--checkpoint-every", type=int, default=100, help="steps between checkpoints")
    p.add_argument("--paraphrases", type=Path, default=None,
                   help="tvcache train --paraphrases FILE for every round")
    p.add_argument("--seed", type=int, default=0, help="tvcache train --seed")
    p.add_argument("--aux-weight", type=float, default=0.0,
                   help="tvcache train --aux-weight (a policy with an auxiliary head); the "
                        "rollouts always record the object and goal positions as `privileged`")
    p.add_argument("--tvcache", type=Path,
                   default=Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
                   / "release" / "tvcache",
                   help="the tvcache binary (cargo build --release -p tvcache-cli)")
    p.add_argument("--stop-after-rollouts", action="store_true",
                   help="stop once the next round's rollouts are written, before training")
    a = p.parse_args(argv)
    a.tasks = rec.task_list(a.tasks, p)
    if a.rounds < 1:
        p.error(f"--rounds must be >= 1, got {a.rounds}")
    if a.episodes_per_task < 1:
        p.error(f"--episodes-per-task must be >= 1, got {a.episodes_per_task}")
    last = a.seed_start + a.rounds * a.episodes_per_task - 1
    if a.seed_start < SEED_MIN or last > SEED_MAX:
        p.error(f"seeds {a.seed_start}..{last} leave {SEED_MIN}..{SEED_MAX} (below: the "
                "recorded training and replay data; from 1000: the closed-loop evaluation)")
    if not 0.0 <= a.beta <= 1.0:
        p.error(f"--beta must be in [0, 1], got {a.beta}")
    if a.query_every < 1:
        p.error(f"--query-every must be >= 1, got {a.query_every}")
    for flag in ("train_steps", "batch_size", "checkpoint_every"):
        if getattr(a, flag) < 1:
            p.error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(a, flag)}")
    if not a.lr > 0:
        p.error(f"--lr must be positive, got {a.lr}")
    if not (a.expert_data.is_dir()):
        p.error(f"--expert-data {a.expert_data}: not a directory")
    if not (a.model / "config.json").is_file():
        p.error(f"--model {a.model}: no config.json, not a tvcache model directory")
    if not a.tvcache.is_file():
        p.error(f"--tvcache {a.tvcache}: not found; build it with "
                "`cargo build --release -p tvcache-cli` or pass its path")
    return a


def config_of(a: argparse.Namespace) -> dict:
    return {
        "model": str(a.model.resolve()),
        "expert_data": str(a.expert_data.resolve()),
        "tasks": a.tasks,
        "episodes_per_task": a.episodes_per_task,
        "seed_start": a.seed_start,
        "query_every": a.query_every,
        "camera": a.camera,
        "beta": a.beta,
        "checkpoint_every": a.checkpoint_every,
        "batch_size": a.batch_size,
        "paraphrases": None if a.paraphrases is None else str(a.paraphrases.resolve()),
        "seed": a.seed,
        # Only when set, so a work directory made before the flag existed still matches.
        **({"aux_weight": a.aux_weight} if a.aux_weight else {}),
    }


def check_config(work: Path, config: dict) -> None:
    """Writes WORK/dagger.json, or refuses a work directory made with other settings."""
    path = work / "dagger.json"
    if path.exists():
        saved = json.loads(path.read_text(encoding="utf-8"))
        diff = [f"{k}={saved.get(k)!r} (now {config[k]!r})"
                for k in CONFIG_FIELDS if saved.get(k) != config[k]]
        if diff:
            ev.fail(f"{path}: made with {', '.join(diff)}; use the same flags or another --work")
        return
    work.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(config, indent=2) + "\n")


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def link_expert_data(src: Path, dst: Path) -> None:
    """Mirrors every episode directory of src into dst with hard links (copies across file
    systems). tvcache does not follow symbolic links while it searches a dataset."""
    done = dst / ".linked"
    if done.exists():
        return
    for root, dirs, files in os.walk(src):
        dirs.sort()
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        # episode.json last, as every writer of the format does.
        for name in sorted(files, key=lambda n: n == "episode.json"):
            target = dst / rel / name
            if target.exists():
                continue
            try:
                os.link(Path(root) / name, target)
            except OSError:
                shutil.copy2(Path(root) / name, target)
    done.write_text("", encoding="utf-8")


def model_shape_flags(model: Path) -> list[str]:
    """tvcache train's shape flags that describe the policy in model (--init checks them)."""
    cfg = json.loads((model / "config.json").read_text(encoding="utf-8"))
    vla = json.loads((model / "vla.json").read_text(encoding="utf-8"))
    flags = ["--layers", str(cfg["num_hidden_layers"]), "--hidden", str(cfg["hidden_size"]),
             "--heads", str(cfg["num_attention_heads"]),
             "--kv-heads", str(cfg["num_key_value_heads"]),
             "--intermediate", str(cfg["intermediate_size"]),
             "--patch", str(vla["patch"]), "--chunk", str(vla["chunk"])]
    if vla.get("gripper_dim") is not None:
        flags += ["--gripper-dim", str(vla["gripper_dim"])]
    flags += ["--proprio-input",
              "token-and-queries" if vla.get("proprio_to_queries") else "token"]
    return flags


class Server:
    """tvcache serve --method vanilla on a port the system picks, stopped on exit."""

    def __init__(self, tvcache: Path, model: Path, query_every: int):
        self.proc = subprocess.Popen(
            [str(tvcache), "serve", "--model", str(model), "--method", "vanilla",
             "--retention", "1", "--port", "0", "--quiet", "--executed-rows", str(query_every)],
            stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if " on ws://" not in line:
            self.proc.wait()
            ev.fail(f"tvcache serve --model {model} did not start (exit {self.proc.returncode})")
        self.port = int(line.split(" on ws://", 1)[1].split()[0].rsplit(":", 1)[1])

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def rollout(policy, task: str, seed: int, args, beta: float, rnd: random.Random, source: str):
    """One closed-loop rollout of the served policy with the expert's label at every tick."""
    import numpy as np
    from metaworld.policies import ENV_POLICY_MAP

    sim = ev.Sim(task, seed, args.camera)
    expert = ENV_POLICY_MAP[task]()
    frames, proprio, privileged, labels, executed = [], [], [], [], []
    success_step = None
    try:
        ack, _ = ev.ask(policy, {"__ctrl__": "episode_start"})
        if ack.get("ok") is False or "actions" in ack:
            ev.fail(f"server did not acknowledge episode_start (reply: {ack!r:.200})")
        rows: list = []
        use_expert = False
        for t in range(HORIZON_TICKS):
            frame = sim.frame()
            label = [rec.f32(v) for v in np.clip(expert.get_action(sim.obs), -1.0, 1.0)]
            if not rows:
                reply, _ = ev.ask(policy, {"observation/image": frame,
                                           "observation/state": sim.state(),
                                           "prompt": rec.INSTRUCTIONS[task]})
                rows = list(ev.reply_actions(reply, args.query_every))
                use_expert = rnd.random() < beta
            row = rows.pop(0)
            act = label if use_expert else [rec.f32(v) for v in np.clip(row, sim.low, sim.high)]
            frames.append(frame)
            proprio.append([rec.f32(v) for v in sim.obs[:4]])
            privileged.append(rec.privileged_row(sim.obs))
            labels.append(label)
            executed.append(act)
            action = np.asarray(act, dtype=np.float32)
            for _ in range(ev.ACTION_REPEAT):
                if sim.step(action) and success_step is None:
                    success_step = t
            if success_step is not None and t >= success_step + AFTER_SUCCESS_TICKS:
                break
    finally:
        sim.close()
    meta = {
        "instruction": rec.INSTRUCTIONS[task],
        "task": task,
        "success": success_step is not None,
        "success_step": success_step,
        "seed": seed,
        "fps": ev.POLICY_HZ,
        "image_size": [rec.IMAGE_SIZE, rec.IMAGE_SIZE],
        "source": source,
        "labels": "expert",
        "actions": labels,
        "proprio": proprio,
        "privileged": privileged,
        "executed_actions": executed,
    }
    return frames, meta


def write_episode(ep_dir: Path, frames, meta: dict) -> None:
    from PIL import Image

    ep_dir.mkdir(parents=True, exist_ok=True)
    for old in [ep_dir / "episode.json", *ep_dir.glob("frame_*.png")]:
        old.unlink(missing_ok=True)
    for t, img in enumerate(frames):
        Image.fromarray(img).save(ep_dir / f"frame_{t:03}.png", format="PNG", optimize=True)
    # episode.json last: a directory holding it is a complete episode.
    atomic_write(ep_dir / "episode.json", rec.dump_episode_json(meta))


def rollouts(args, r: int, model: Path, episodes: Path) -> dict:
    """Round r's rollouts of model (those not yet on disk); per task successes and frames."""
    out = episodes / f"round_{r}"
    plan = [(task, args.seed_start + (r - 1) * args.episodes_per_task + i)
            for task in args.tasks for i in range(args.episodes_per_task)]
    todo = [(task, seed) for task, seed in plan
            if not (out / task.removesuffix("-v3") / f"ep_{seed}" / "episode.json").exists()]
    beta = args.beta * 0.5 ** (r - 1)
    if todo:
        server = Server(args.tvcache, model, args.query_every)
        try:
            policy, meta, uri = ev.connect("127.0.0.1", server.port, 60.0)
            print(f"round {r}: {len(todo)} of {len(plan)} rollouts of {model} ({uri})",
                  file=sys.stderr, flush=True)
            for task, seed in todo:
                # One generator per rollout, so a resumed round mixes exactly as a whole one.
                rnd = random.Random(f"{args.seed}:{task}:{seed}")
                source = (f"tvcache DAgger round {r}: rollout of {model} (beta {beta:g}), "
                          f"metaworld=={rec.METAWORLD_VERSION} scripted expert labels, "
                          f"camera {args.camera}")
                frames, ep = rollout(policy, task, seed, args, beta, rnd, source)
                write_episode(out / task.removesuffix("-v3") / f"ep_{seed}", frames, ep)
                print(f"round {r} {task} seed {seed}: success={ep['success']} "
                      f"frames={len(frames)}", flush=True)
            ws = getattr(policy, "_ws", None)
            if ws is not None:
                ws.close()
        finally:
            server.close()
    summary: dict = {"round": r, "policy": str(model), "beta": beta, "tasks": {}}
    frames_added = 0
    for task, seed in plan:
        ep = json.loads((out / task.removesuffix("-v3") / f"ep_{seed}" / "episode.json")
                        .read_text(encoding="utf-8"))
        per = summary["tasks"].setdefault(task, {"successes": 0, "episodes": 0})
        per["episodes"] += 1
        per["successes"] += bool(ep["success"])
        frames_added += len(ep["actions"])
    summary["frames_added"] = frames_added
    return summary


def train(args, r: int, init: Path, episodes: Path, work: Path) -> tuple[Path, float]:
    """Round r's fine-tuning (resumed if a checkpoint exists); the model and the wall time."""
    out = work / f"train_{r}"
    model = out / "model"
    if (model / "model.safetensors").exists():
        return model, 0.0
    cmd = [str(args.tvcache), "train", "--episodes", str(episodes), "--out", str(out),
           "--init", str(init), *model_shape_flags(init),
           "--steps", str(args.train_steps), "--lr", str(args.lr),
           "--warmup", str(args.warmup), "--batch-size", str(args.batch_size),
           "--checkpoint-every", str(args.checkpoint_every), "--seed", str(args.seed)]
    if args.paraphrases is not None:
        cmd += ["--paraphrases", str(args.paraphrases)]
    if args.aux_weight > 0.0:
        cmd += ["--aux-weight", str(args.aux_weight)]
    if (out / "checkpoints" / "latest.json").exists():
        cmd.append("--resume")
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    t0 = time.monotonic()
    code = subprocess.call(cmd)
    if code != 0:
        ev.fail(f"round {r}: tvcache train exited {code}; rerun to resume")
    return model, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    check_config(args.work, config_of(args))
    backend = rec.choose_gl_backend()
    print(f"MUJOCO_GL={backend}", file=sys.stderr)
    warnings.filterwarnings("ignore")  # the experts warn about their P gains
    episodes = args.work / "episodes"
    link_expert_data(args.expert_data, episodes / "expert")
    log = args.work / "rounds.jsonl"
    logged = set()
    if log.exists():
        logged = {json.loads(line)["round"] for line in log.read_text().splitlines() if line}
    model = args.model
    for r in range(1, args.rounds + 1):
        summary = rollouts(args, r, model, episodes)
        ok = sum(t["successes"] for t in summary["tasks"].values())
        n = sum(t["episodes"] for t in summary["tasks"].values())
        print(f"round {r}: the policy succeeded in {ok}/{n} rollouts; "
              f"{summary['frames_added']} labelled frames added", file=sys.stderr, flush=True)
        if args.stop_after_rollouts and not (args.work / f"train_{r}" / "model").exists():
            return 0
        model, seconds = train(args, r, model, episodes, args.work)
        if r not in logged:
            # The budget the round was trained with, as tvcache train recorded it (an earlier
            # invocation, with other flags, may have trained it).
            optim = json.loads((model.parent / "train.json").read_text(encoding="utf-8"))["optim"]
            summary["train"] = {k: optim[k] for k in ("steps", "lr", "warmup")}
            summary["train_seconds"] = round(seconds, 1)
            summary["model"] = str(model)
            with open(log, "a", encoding="utf-8") as f:
                f.write(json.dumps(summary) + "\n")
                f.flush()
                os.fsync(f.fileno())
    print(f"done: {args.rounds} rounds, the last policy is {model}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

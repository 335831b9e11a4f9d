#!/usr/bin/env python3
"""Closed-loop Meta-World (v3) evaluation of a policy server, one JSON line per episode.

This is a tool around tvcache, not part of it: tvcache itself never runs Python.
It connects to a running policy server (``tvcache serve``, or any server that
speaks openpi's websocket + msgpack protocol) through the unmodified
``openpi-client`` package, and runs the goal-observable Meta-World v3 tasks in
closed loop with the server's actions: per task and seed it resets the env,
sends the camera frame, the robot state and the task's instruction, executes
the returned action chunk, and repeats until the task is solved or the horizon
is reached. It appends one line per finished episode to ``--out``.

Set-up (one virtual environment outside the repository; Debian packages for
offscreen rendering on the CPU with Mesa):

    apt-get update && apt-get install -y libegl1 libgl1 libegl-mesa0 libgles2 libosmesa6
    python3 -m venv /root/eval-venv && /root/eval-venv/bin/pip install -r tools/requirements-eval.txt
    /root/eval-venv/bin/python tools/eval_metaworld.py --port 8000 --out /tmp/eval.jsonl

Observations are made exactly as ``tools/record_metaworld.py`` records them
(imported from it, not copied): the env is
``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=seed)``
after ``reset()``, the frame is the recorder's camera (default ``corner4``)
rendered offscreen at 224 x 224 with the recorder's 180-degree turn for
upside-down cameras and the recorder's choice of ``MUJOCO_GL``, the prompt is
the recorder's instruction sentence of the task, and the state is the first
four values of the observation (hand x, y, z, gripper opening) as float32.
With the pinned packages a frame is pixel-equal to the recorder's frame of the
same env state.

Seeds. Episode i of a task uses seed ``--seed-start + i``. Seeds start at 1000
(smaller ones are refused): this project records its episodes, the training
and replay data, with seeds from 100 up (100..329 so far), so evaluating on
seeds below 1000 could score a policy on the very episodes it was fitted to.

Protocol (openpi's): the server sends a metadata dict on connect (``model``,
``method``, ``retention``, ``action_dim``, ``chunk``, ``image_size``, ...;
``method`` and ``retention`` are copied into every output line, ``chunk``
bounds ``--query-every``). One connection serves the whole run; before every
episode the tool sends ``{"__ctrl__": "episode_start"}`` and expects a small
acknowledging dict back. At each query tick it sends

    {"observation/image": uint8 [224, 224, 3],
     "observation/state": float32 [4],
     "prompt": str}

and reads ``"actions"`` (float32 [chunk, 4], robot units; clipped to the
action space [-1, 1]^4 here anyway), ``"server_timing"`` (``"infer_ms"``,
...) and, when present, ``"routing"`` (``"effective_retention"``,
``"flops"``, ...). A text frame from the server is an error: the tool prints
``error: server: <message>`` and exits 1.

Control rate and ACTION REPEAT. A Meta-World v3 env step is 0.0125 s (80 Hz);
one action row is held for 4 env steps (0.05 s), the recorder's 20 Hz
convention, so the server sees the same rate it was trained on. At a query
tick the tool renders a frame (before any action of the tick is applied, as
the recorder does), asks the server, and executes the first ``--query-every``
rows of the chunk (default 4, i.e. 16 env steps); no frame is rendered in
between. An episode ends at the first env step whose ``info["success"]`` is
true (a success), or when ``--max-env-steps`` env steps have run (default 500,
Meta-World's ``max_path_length``; counted in env steps, not ticks), whichever
comes first.

Output: one JSON object per line, appended, flushed and fsynced after every
episode, so a killed run loses no finished episode. Fields: ``task``,
``seed``, ``success`` (bool), ``env_steps`` (env steps run; for a success the
step that reported it), ``queries`` (server calls of the episode),
``infer_ms_mean`` (the server's ``server_timing.infer_ms``), ``wire_ms_mean``
(the server's ``decode_ms + encode_ms``: its msgpack work per request; null
when the server does not report them), ``wall_ms_mean``
(the client's round trip per query), ``effective_retention_mean`` and
``flops_mean`` (from ``routing``; null when the server does not report them),
``method`` and ``retention`` (from the metadata), ``query_every``,
``max_env_steps``, ``camera``. Means are over the episode's queries. The run
is resumable: (task, seed) pairs already in ``--out`` are skipped (a last line
cut short by a kill is dropped and the file rewritten without it), and a file
holding episodes of another configuration (method, retention, query_every,
max_env_steps, camera) is refused. At the end a per-task summary
(successes/episodes, over the run's tasks and seeds) goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

sys.dont_write_bytecode = True  # no __pycache__ in tools/ from the import below
sys.path.insert(0, str(Path(__file__).resolve().parent))
import record_metaworld as rec  # noqa: E402  (the recorder's conventions)

FIRST_ALLOWED_SEED = 1000
DEFAULT_TASKS = ["button-press-topdown-v3", "door-open-v3", "drawer-open-v3",
                 "pick-place-v3", "push-v3", "reach-v3"]
POLICY_HZ = 20
ACTION_REPEAT = rec.CONTROL_HZ // POLICY_HZ  # 4 env steps per action row
HORIZON = 500  # Meta-World v3 max_path_length, in env steps
ACTION_DIM = 4
# Fields that must agree between the lines of one output file.
CONFIG_FIELDS = ("method", "retention", "query_every", "max_env_steps", "camera")


def parse_args(argv: list[str] | None = None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(
        description="Closed-loop Meta-World v3 evaluation of an openpi-protocol policy server.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--host", default="127.0.0.1", help="policy server host (or a ws:// URI)")
    p.add_argument("--port", type=int, default=8000, help="policy server port")
    p.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS,
                   help="MT10 env names (space- or comma-separated), or MT10 for all ten")
    p.add_argument("--episodes-per-task", type=int, default=10, help="episodes (seeds) per task")
    p.add_argument("--seed-start", type=int, default=FIRST_ALLOWED_SEED,
                   help=f"seed of each task's first episode (>= {FIRST_ALLOWED_SEED}); "
                        "episode i uses seed-start + i")
    p.add_argument("--query-every", type=int, default=4,
                   help="action rows executed per server query (1..the server's chunk); "
                        f"each row is held for {ACTION_REPEAT} env steps")
    p.add_argument("--max-env-steps", type=int, default=HORIZON,
                   help=f"horizon in env steps (1..{HORIZON}, Meta-World's max_path_length)")
    p.add_argument("--camera", default="corner4", help="camera name, as in the recorder")
    p.add_argument("--out", required=True, type=Path,
                   help="JSON-lines file to append to (resumed if it exists)")
    p.add_argument("--connect-timeout", type=float, default=60.0,
                   help="seconds to keep retrying to connect to the server")
    a = p.parse_args(argv)

    a.tasks = rec.task_list(a.tasks, p)
    if a.seed_start < FIRST_ALLOWED_SEED:
        p.error(f"--seed-start must be >= {FIRST_ALLOWED_SEED} (seeds below are this "
                f"project's recorded training and replay episodes), got {a.seed_start}")
    if a.episodes_per_task < 1:
        p.error(f"--episodes-per-task must be >= 1, got {a.episodes_per_task}")
    if a.query_every < 1:
        p.error(f"--query-every must be >= 1, got {a.query_every}")
    if not 1 <= a.max_env_steps <= HORIZON:
        p.error(f"--max-env-steps must be in 1..{HORIZON} (Meta-World's max_path_length), "
                f"got {a.max_env_steps}")
    if not a.camera or "," in a.camera:
        p.error(f"--camera: expected one camera name, got {a.camera!r}")
    if not a.connect_timeout >= 0:
        p.error(f"--connect-timeout must be >= 0, got {a.connect_timeout}")
    return p, a


def one_line(text: str) -> str:
    return " | ".join(s.strip() for s in str(text).splitlines() if s.strip()) or "(no message)"


def fail(message: str, code: int = 1):
    print(f"error: {one_line(message)}", file=sys.stderr, flush=True)
    sys.exit(code)


class Sim:
    """One Meta-World episode, set up and rendered the way the recorder does it."""

    def __init__(self, task: str, seed: int, camera: str):
        import mujoco

        self.env = rec.make_env(task, seed, [camera])
        self.renderer = mujoco.Renderer(self.env.model, rec.IMAGE_SIZE, rec.IMAGE_SIZE)
        self.obs, _ = self.env.reset()
        self.camera = camera
        self.flip = rec.upside_down(self.env, camera)
        self.low = self.env.action_space.low
        self.high = self.env.action_space.high
        self.env_steps = 0

    def frame(self):
        """uint8 [224, 224, 3] of the current state."""
        return rec.render_camera(self.renderer, self.env, self.camera, self.flip)

    def state(self):
        """float32 [4]: hand x, y, z and gripper opening of the current observation."""
        import numpy as np

        return np.asarray(self.obs[:4], dtype=np.float32)

    def step(self, action) -> bool:
        """One env step (1/80 s) with action; whether the env reports success."""
        self.obs, _reward, _terminated, _truncated, info = self.env.step(action)
        self.env_steps += 1
        return bool(info["success"])

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def connect(host: str, port: int, timeout: float):
    """The openpi client, retrying until timeout seconds have passed."""
    import websockets.exceptions
    from openpi_client import websocket_client_policy

    uri = f"{host if host.startswith('ws') else 'ws://' + host}:{port}"
    deadline = time.monotonic() + timeout
    while True:
        try:
            policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
            break
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as e:
            if time.monotonic() >= deadline:
                fail(f"no policy server at {uri} after {timeout:g} s "
                     f"({type(e).__name__}: {e})")
            time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))
        except Exception as e:  # noqa: BLE001  (connected, but no openpi metadata)
            fail(f"{uri}: the server's first message is not openpi metadata "
                 f"({type(e).__name__}: {e})")
    meta = policy.get_server_metadata()
    if not isinstance(meta, dict):
        fail(f"{uri}: server metadata is a {type(meta).__name__}, expected a dict")
    return policy, meta, uri


def ask(policy, message: dict) -> tuple[dict, float]:
    """Send one message; the reply and the round trip in ms. Exits on a server error."""
    import websockets.exceptions

    t0 = time.perf_counter()
    try:
        reply = policy.infer(message)
    except RuntimeError as e:  # the openpi client's way of reporting a text frame
        fail("server: " + one_line(str(e).removeprefix("Error in inference server:")))
    except websockets.exceptions.ConnectionClosed as e:
        fail(f"server closed the connection ({e})")
    wall_ms = (time.perf_counter() - t0) * 1e3
    if not isinstance(reply, dict):
        fail(f"server reply is a {type(reply).__name__}, expected a dict")
    return reply, wall_ms


def reply_actions(reply: dict, query_every: int):
    import numpy as np

    if "actions" not in reply:
        fail(f"server reply has no \"actions\" (keys: {', '.join(map(str, reply))})")
    try:
        actions = np.asarray(reply["actions"], dtype=np.float32)
    except (TypeError, ValueError) as e:
        fail(f"server reply: \"actions\" is not a number array ({e})")
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
        fail(f"server reply: \"actions\" has shape {list(actions.shape)}, "
             f"expected [chunk, {ACTION_DIM}]")
    if actions.shape[0] < query_every:
        fail(f"server reply: {actions.shape[0]} action rows, --query-every is {query_every}")
    if not np.isfinite(actions[:query_every]).all():
        fail("server reply: \"actions\" holds NaN or infinity")
    return actions[:query_every]


def number(value) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def mean(values: list[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


def run_episode(policy, task: str, seed: int, args: argparse.Namespace, config: dict) -> dict:
    """One closed-loop episode; its output line as a dict."""
    import numpy as np

    sim = Sim(task, seed, args.camera)
    try:
        ack, _ = ask(policy, {"__ctrl__": "episode_start"})
        if ack.get("ok") is False or "actions" in ack:
            fail(f"server did not acknowledge episode_start (reply: {ack!r:.200})")
        prompt = rec.INSTRUCTIONS[task]
        success = False
        queries = 0
        infer_ms: list[float] = []
        wire_ms: list[float] = []
        wall_ms: list[float] = []
        retention: list[float] = []
        flops: list[float] = []
        while not success and sim.env_steps < args.max_env_steps:
            obs = {
                "observation/image": sim.frame(),
                "observation/state": sim.state(),
                "prompt": prompt,
            }
            reply, wall = ask(policy, obs)
            queries += 1
            wall_ms.append(wall)
            rows = reply_actions(reply, args.query_every)
            timing = reply.get("server_timing")
            if isinstance(timing, dict) and number(timing.get("infer_ms")) is not None:
                infer_ms.append(number(timing["infer_ms"]))
            if isinstance(timing, dict) and all(
                    number(timing.get(k)) is not None for k in ("decode_ms", "encode_ms")):
                wire_ms.append(number(timing["decode_ms"]) + number(timing["encode_ms"]))
            routing = reply.get("routing")
            if isinstance(routing, dict):
                if number(routing.get("effective_retention")) is not None:
                    retention.append(number(routing["effective_retention"]))
                if number(routing.get("flops")) is not None:
                    flops.append(number(routing["flops"]))
            for row in rows:
                action = np.clip(row, sim.low, sim.high).astype(np.float32)
                for _ in range(ACTION_REPEAT):
                    success = sim.step(action)
                    if success or sim.env_steps >= args.max_env_steps:
                        break
                if success or sim.env_steps >= args.max_env_steps:
                    break
    finally:
        sim.close()

    def ms(values: list[float]) -> float | None:
        m = mean(values)
        return None if m is None else round(m, 3)

    return {
        "task": task,
        "seed": seed,
        "success": success,
        "env_steps": sim.env_steps,
        "queries": queries,
        "infer_ms_mean": ms(infer_ms),
        "wire_ms_mean": ms(wire_ms),
        "wall_ms_mean": ms(wall_ms),
        "effective_retention_mean": mean(retention),
        "flops_mean": mean(flops),
        **config,
    }


def load_done(path: Path) -> dict[tuple[str, int], dict]:
    """Finished episodes of an earlier run, by (task, seed); drops a cut-off last line."""
    if not path.exists():
        return {}
    raw = path.read_bytes()
    lines = [(i + 1, line) for i, line in enumerate(raw.split(b"\n")) if line.strip()]
    done: dict[tuple[str, int], dict] = {}
    kept: list[bytes] = []
    dropped = False
    for k, (lineno, line) in enumerate(lines):
        try:
            record = json.loads(line)
            key = (record["task"], record["seed"])
            if not (isinstance(key[0], str) and isinstance(key[1], int)):
                raise TypeError("task must be a string and seed an integer")
        except (ValueError, KeyError, TypeError) as e:
            if k + 1 == len(lines):
                print(f"{path}: line {lineno} is cut short ({type(e).__name__}), dropping it",
                      file=sys.stderr)
                dropped = True
                continue
            fail(f"{path}: line {lineno} is not an episode record ({type(e).__name__}: {e})")
        done.setdefault(key, record)
        kept.append(line)
    if dropped or (raw and not raw.endswith(b"\n")):
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(b"".join(line + b"\n" for line in kept))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    return done


def main(argv: list[str] | None = None) -> int:
    parser, args = parse_args(argv)
    done = load_done(args.out)
    backend = rec.choose_gl_backend()
    print(f"MUJOCO_GL={backend}", file=sys.stderr)
    warnings.filterwarnings("ignore")  # as the recorder: metaworld's warnings are noise here
    from importlib.metadata import version

    for pkg, want in (("metaworld", rec.METAWORLD_VERSION), ("mujoco", "3.3.0")):
        got = version(pkg)
        if got != want:
            print(f"warning: {pkg} {got} installed, the recorder's frames were made with "
                  f"{want}", file=sys.stderr)

    policy, meta, uri = connect(args.host, args.port, args.connect_timeout)
    print(f"connected to {uri}: " + ", ".join(f"{k}={v}" for k, v in meta.items()),
          file=sys.stderr)
    chunk = meta.get("chunk")
    if isinstance(chunk, int) and not 1 <= args.query_every <= chunk:
        parser.error(f"--query-every must be in 1..{chunk} (the server's chunk), "
                     f"got {args.query_every}")
    action_dim = meta.get("action_dim")
    if action_dim is not None and action_dim != ACTION_DIM:
        fail(f"server metadata: action_dim {action_dim}, Meta-World needs {ACTION_DIM}")
    size = meta.get("image_size")
    if isinstance(size, (list, tuple)) and list(size)[:2] != [rec.IMAGE_SIZE, rec.IMAGE_SIZE]:
        print(f"warning: server image_size {size}, the tool sends "
              f"{rec.IMAGE_SIZE}x{rec.IMAGE_SIZE} frames", file=sys.stderr)
    config = {
        "method": meta.get("method"),
        "retention": meta.get("retention"),
        "query_every": args.query_every,
        "max_env_steps": args.max_env_steps,
        "camera": args.camera,
    }
    for (task, seed), record in done.items():
        theirs = {k: record.get(k) for k in CONFIG_FIELDS}
        if theirs != config:
            diff = ", ".join(f"{k}={theirs[k]!r} (now {config[k]!r})"
                             for k in CONFIG_FIELDS if theirs[k] != config[k])
            fail(f"{args.out} holds {task} seed {seed} run with {diff}; use another --out")

    plan = [(task, args.seed_start + i) for task in args.tasks
            for i in range(args.episodes_per_task)]
    todo = [key for key in plan if key not in done]
    print(f"{len(plan) - len(todo)} of {len(plan)} episodes already in {args.out}, "
          f"running {len(todo)}", file=sys.stderr)
    results = {key: done[key] for key in plan if key in done}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(args.out, "a", encoding="utf-8") as out:
            for task, seed in todo:
                record = run_episode(policy, task, seed, args, config)
                out.write(json.dumps(record) + "\n")
                out.flush()
                os.fsync(out.fileno())
                results[(task, seed)] = record
                print(f"{task} seed {seed}: success={record['success']} "
                      f"env_steps={record['env_steps']} queries={record['queries']} "
                      f"infer_ms={record['infer_ms_mean']} wall_ms={record['wall_ms_mean']}",
                      flush=True)
    except KeyboardInterrupt:
        print("interrupted; finished episodes are in the file", file=sys.stderr)
        return 130
    ws = getattr(policy, "_ws", None)  # the client has no close(); end the connection cleanly
    if ws is not None:
        ws.close()

    total_ok = 0
    for task in args.tasks:
        ok = sum(bool(results[(task, args.seed_start + i)]["success"])
                 for i in range(args.episodes_per_task))
        total_ok += ok
        print(f"{task}: {ok}/{args.episodes_per_task} successes", file=sys.stderr)
    print(f"all: {total_ok}/{len(plan)} successes ({len(todo)} run now, "
          f"{len(plan) - len(todo)} from {args.out})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

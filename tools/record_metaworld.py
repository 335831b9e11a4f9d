#!/usr/bin/env python3
"""Record Meta-World (v3) scripted-expert episodes in the tvcache episode format.

This is a tool around tvcache, not part of it: tvcache itself never runs Python.
It drives the scripted expert policies that ship with ``metaworld==3.1.1``
(``metaworld.policies.ENV_POLICY_MAP``) on the goal-observable MT10 tasks,
renders one or more cameras offscreen with MuJoCo, and writes one episode
directory per (task, seed):

    OUT/<task without "-v3">/ep_<seed>/episode.json
    OUT/<task without "-v3">/ep_<seed>/frame_000.png, frame_001.png, ...

(with several cameras: ``frame_000_<camera>.png`` and a ``cameras`` field).
The format is specified in ``docs/episodes.md``.

Set-up (a virtual environment outside the repository; Debian packages for
offscreen rendering on the CPU with Mesa):

    apt-get install -y libegl1 libgl1 libegl-mesa0 libgles2 libosmesa6
    python3 -m venv /root/mw-venv
    /root/mw-venv/bin/pip install -r tools/requirements-record.txt
    /root/mw-venv/bin/python tools/record_metaworld.py --out /tmp/episodes

Rendering backend: ``MUJOCO_GL`` is honoured when set; otherwise the tool
probes ``egl`` in a child process and falls back to ``osmesa`` when EGL cannot
render, and prints which one it uses. Both give bit-identical frames here
(Mesa's software rasteriser behind both).

Control rate. A Meta-World v3 env step is ``frame_skip`` 5 MuJoCo steps of
``timestep`` 0.0025 s, i.e. ``env.dt`` = 0.0125 s: the simulator is controlled
at 80 Hz (``metadata["render_fps"]`` is 80 too). ``--hz 80`` records every env
step (for training). ``--hz 20`` (the default, a VLA-like rate) records every
4th env step.

Action definition at 20 Hz: ACTION REPEAT. At each recorded tick t the expert
sees the observation belonging to frame t and returns an action; that action
(clipped to the action space [-1, 1]^4 and rounded to float32) is applied
unchanged for the next 4 env steps (0.05 s). So ``actions[t]`` is exactly what
the expert did after seeing frame t, and replaying ``actions`` with 4-fold
repeat from the same seed reproduces the episode. The expert's P-controllers
are tuned for 80 Hz, yet under 4-fold repeat they still succeed: measured
over seeds 100..149 on all ten MT10 tasks, 495/500 (99.0%) episodes succeed
within the 500-env-step horizon (peg-insert-side-v3 45/50, every other task
50/50), against 491/500 (98.2%) for the same expert run closed-loop at 80 Hz
(door-open-v3 48/50, peg-insert-side-v3 43/50). Keeping the 80 Hz closed loop
and storing only every 4th action was rejected: the three actions in between
would be missing, so the stored actions would not be what the robot did.
At ``--hz 80`` the action is the expert's action of that env step.

Episode end. An episode stops 0.1 s after the first env step that reports
``info["success"]`` (2 more ticks at 20 Hz, 8 at 80 Hz), so its last frames
show the solved state, or after ``--max-steps`` recorded ticks. Frame t is
rendered BEFORE action t is applied, so there are exactly T frames for T
action rows.

episode.json fields: ``instruction`` (a fixed sentence per MT10 task, see
INSTRUCTIONS), ``actions`` (T x 4: dx, dy, dz, gripper effort, in [-1, 1]),
``fps`` (20 or 80), ``image_size`` [224, 224], ``task`` (the env name, e.g.
"pick-place-v3"), ``success`` (any env step of the episode reported
``info["success"]``), ``seed``, ``proprio`` (T x 4: the first four values of the
observation at frame t, hand x, y, z and gripper opening), ``source``
("metaworld==3.1.1 scripted expert, camera <name>"), plus two fields a reader
may ignore: ``success_step`` (index of the action row after which success was
first reported, or null) and ``renderer``. With more than one camera also
``cameras``. With ``--privileged`` also ``privileged`` (T x 6: the object's and
the goal's x, y, z at frame t, observation values 4:7 and 36:39, which no
policy receives; the target of ``tvcache train --aux-weight``).

Cameras. Meta-World's fixed cameras ``corner``, ``corner2``, ``corner3`` and
``corner4`` are defined with their image "up" pointing down in the world, so
they render upside down; the tool turns such frames by 180 degrees (decided
per camera from its orientation at reset: image-up with a negative world z).
``topview``, ``behindGripper`` and ``gripperPOV`` render upright and are kept
as they are. The default ``corner4`` is the closest fixed view that shows the
gripper and the task objects of every MT10 task.

``workspace`` is not one of the env's cameras but a free MuJoCo camera defined
here (FREE_CAMERAS: looking at x -0.05, y 0.72, z 0.12 from 0.95 m, azimuth
120 degrees, elevation -35 degrees). It frames the region the six tasks of the
32-layer policy's data work in (the pucks' and goals' start ranges, the button,
the door's handle and its swing, the drawer) closer than ``corner4``: the puck
of push and pick-place covers about 10 x 12 px of the 224 x 224 frame, against
about 6 x 8 in ``corner4``. It renders upright.

Start and action noise (both off by default). ``--start-noise M`` moves the
hand's start by a uniform offset of up to M metres per axis (clipped to the
mocap range) before the env's reset; ``--action-noise SIGMA`` executes the
expert's action plus Gaussian noise of that standard deviation (clipped to
[-1, 1]) while recording the expert's clean action, as DART (Laskey et al.,
CoRL 2017) does. Both widen the states a demonstration visits beyond the
expert's own path from the task's fixed start. The ``source`` field names
the noise used. Both are drawn from their own generator seeded with the
episode's seed; the bundled fixtures and policy are recorded without them.

Determinism: the same arguments give byte-identical files (seeded task
variation via the goal-observable constructor, the noise above from the seed, numbers
written as the shortest decimal that round-trips to float32, PNGs written by
Pillow with ``optimize=True`` and no time stamp).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import warnings
from pathlib import Path

FIRST_ALLOWED_SEED = 100
CONTROL_HZ = 80  # Meta-World v3: frame_skip 5 x timestep 0.0025 s
IMAGE_SIZE = 224
AFTER_SUCCESS_SECONDS = 0.1  # 2 ticks at 20 Hz, 8 at 80 Hz
METAWORLD_VERSION = "3.1.1"
NOISE_STREAM = 0x5EED  # second word of the noise generator's seed (any fixed value)

# MT10 task -> natural-language instruction.
INSTRUCTIONS = {
    "reach-v3": "reach the goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "door-open-v3": "open the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button down from the top",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}
MT10 = list(INSTRUCTIONS)

# Free cameras by name: MuJoCo's mjvCamera (type FREE) fields. Our choice, see the
# header ("Cameras").
FREE_CAMERAS = {
    "workspace": {"lookat": (-0.05, 0.72, 0.12), "distance": 0.95, "azimuth": 120.0,
                  "elevation": -35.0},
}


def choose_gl_backend() -> str:
    """Set MUJOCO_GL before mujoco is imported: keep the user's, else egl, else osmesa."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    probe = (
        "import os\n"
        "try:\n"
        "    import mujoco\n"
        "    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light/></worldbody></mujoco>')\n"
        "    r = mujoco.Renderer(m, 8, 8)\n"
        "    r.render()\n"
        "    r.close()\n"
        "except Exception as e:\n"
        "    print(f'{type(e).__name__}: {e}', flush=True)\n"
        "    os._exit(1)\n"
    )
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        done = subprocess.run(
            [sys.executable, "-c", probe], env=env, capture_output=True, text=True
        )
        if done.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
        why = (done.stdout.strip() or done.stderr.strip() or f"exit {done.returncode}")
        print(f"MUJOCO_GL={backend} cannot render ({why.splitlines()[-1]}), trying the next",
              file=sys.stderr)
    sys.exit("error: neither MUJOCO_GL=egl nor MUJOCO_GL=osmesa can render; "
             "install libegl1 libgl1 libegl-mesa0 libgles2 libosmesa6")


def task_list(items: list[str], p: argparse.ArgumentParser) -> list[str]:
    """`--tasks` values (space- or comma-separated, `MT10` for all ten) as distinct task names."""
    tasks: list[str] = []
    for item in items:
        for name in filter(None, item.split(",")):
            names = MT10 if name == "MT10" else [name]
            for n in names:
                if n not in INSTRUCTIONS:
                    p.error(f"--tasks: {n!r} is not an MT10 task; choose from {', '.join(MT10)}")
                if n not in tasks:
                    tasks.append(n)
    if not tasks:
        p.error("--tasks: no task given")
    return tasks


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description="Record Meta-World MT10 scripted-expert episodes as tvcache episodes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--tasks", nargs="+", default=["MT10"],
                   help="MT10 env names (space- or comma-separated), or MT10 for all ten")
    p.add_argument("--episodes-per-task", type=int, default=2)
    p.add_argument("--seed-start", type=int, default=FIRST_ALLOWED_SEED,
                   help=f"seed of each task's first episode (>= {FIRST_ALLOWED_SEED}); "
                        "episode i uses seed-start + i")
    p.add_argument("--hz", type=int, choices=(20, 80), default=20,
                   help="recorded control rate: 20 (every 4th env step, action repeat) "
                        "or 80 (every env step)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="most recorded ticks (= frames) per episode; default and upper "
                        "bound: the env's 500-step horizon at that rate (125 at 20 Hz)")
    p.add_argument("--camera", default="corner4",
                   help="camera name, or several comma-separated (then frames are "
                        "frame_{t:03}_{camera}.png and episode.json lists cameras)")
    p.add_argument("--start-noise", type=float, default=0.0, metavar="M",
                   help="start the hand at a random offset of up to M metres on each axis "
                        "from the task's start (uniform, drawn from the seed)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                   help="execute the expert's action plus Gaussian noise of this standard "
                        "deviation (drawn from the seed); the recorded action stays the "
                        "expert's (DART)")
    p.add_argument("--privileged", action="store_true",
                   help="also write each frame's object and goal positions (observation "
                        "values 4:7 and 36:39) as the episode's `privileged` field, the "
                        "target of `tvcache train --aux-weight`")
    p.add_argument("--out", required=True, type=Path, help="dataset directory to write")
    a = p.parse_args(argv)

    a.tasks = task_list(a.tasks, p)
    if a.seed_start < FIRST_ALLOWED_SEED:
        p.error(f"--seed-start must be >= {FIRST_ALLOWED_SEED} (this project records "
                f"with seeds from 100 up), got {a.seed_start}")
    if a.episodes_per_task < 1:
        p.error(f"--episodes-per-task must be >= 1, got {a.episodes_per_task}")
    a.repeat = CONTROL_HZ // a.hz
    horizon = 500 // a.repeat
    if a.max_steps is None:
        a.max_steps = horizon
    if not 1 <= a.max_steps <= horizon:
        p.error(f"--max-steps must be in 1..{horizon} at {a.hz} Hz "
                f"(the env's 500-step horizon), got {a.max_steps}")
    cams = [c for c in a.camera.split(",") if c]
    if not cams or len(set(cams)) != len(cams):
        p.error(f"--camera: expected distinct names, got {a.camera!r}")
    a.cameras = cams
    for flag, value in (("--start-noise", a.start_noise), ("--action-noise", a.action_noise)):
        if not (value >= 0.0 and value < float("inf")):
            p.error(f"{flag} must be a finite number >= 0, got {value}")
    return a


def f32(x) -> float:
    """The shortest decimal that round-trips to float32, as a Python float."""
    import numpy as np

    return float(np.format_float_positional(np.float32(x), unique=True, trim="-"))


def dump_episode_json(meta: dict) -> str:
    """JSON with one matrix row per line (readable, diff-friendly, deterministic)."""
    import json

    lines = ["{"]
    items = list(meta.items())
    for i, (key, value) in enumerate(items):
        comma = "," if i + 1 < len(items) else ""
        if isinstance(value, list) and value and isinstance(value[0], list):
            rows = [json.dumps(row, separators=(", ", ": ")) for row in value]
            body = ",\n    ".join(rows)
            lines.append(f'  {json.dumps(key)}: [\n    {body}\n  ]{comma}')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}{comma}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def privileged_row(obs) -> list[float]:
    """The episode's privileged state at one frame: the object's and the goal's x, y, z
    (observation values 4:7 and 36:39)."""
    return [f32(v) for v in (*obs[4:7], *obs[36:39])]


def make_env(task: str, seed: int, cameras: list[str]):
    """The goal-observable env of task with seed; exits if it is not 80 Hz or lacks a camera."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=seed)
    if abs(env.dt * CONTROL_HZ - 1.0) > 1e-9:  # frame_skip * timestep
        sys.exit(f"error: {task} steps at {1.0 / env.dt:g} Hz (frame_skip {env.frame_skip}, "
                 f"timestep {env.model.opt.timestep:g}), the tool assumes {CONTROL_HZ} Hz")
    names = [env.model.camera(i).name for i in range(env.model.ncam)]
    for cam in cameras:
        if cam not in names and cam not in FREE_CAMERAS:
            sys.exit(f"error: --camera: {cam!r} is not a camera of {task}; "
                     f"it has {', '.join(names + list(FREE_CAMERAS))}")
    return env


def upside_down(env, cam: str) -> bool:
    """Whether camera cam renders upside down: its image-up axis points down in the world.

    Decided after env.reset(), from the camera's orientation then. A free camera
    (FREE_CAMERAS) renders upright.
    """
    if cam in FREE_CAMERAS:
        return False
    return bool(env.data.cam_xmat[env.model.camera(cam).id].reshape(3, 3)[2, 1] < 0)


def render_camera(renderer, env, cam: str, flip: bool):
    """The current RGB frame (uint8 [H, W, 3]) of camera cam, turned by 180 degrees if flip."""
    import numpy as np

    if cam in FREE_CAMERAS:
        import mujoco

        view = mujoco.MjvCamera()
        view.type = mujoco.mjtCamera.mjCAMERA_FREE
        spec = FREE_CAMERAS[cam]
        view.lookat[:] = spec["lookat"]
        view.distance = spec["distance"]
        view.azimuth = spec["azimuth"]
        view.elevation = spec["elevation"]
        renderer.update_scene(env.data, camera=view)
    else:
        renderer.update_scene(env.data, camera=cam)
    img = renderer.render()
    return np.ascontiguousarray(img[::-1, ::-1] if flip else img)


def record_episode(task: str, seed: int, args: argparse.Namespace, backend: str) -> dict:
    import mujoco
    import numpy as np
    from PIL import Image
    from metaworld.policies import ENV_POLICY_MAP

    env = make_env(task, seed, args.cameras)
    policy = ENV_POLICY_MAP[task]()
    renderer = mujoco.Renderer(env.model, IMAGE_SIZE, IMAGE_SIZE)
    # Its own stream per seed, apart from the env's: the task's variation is unchanged.
    rng = np.random.default_rng([seed, NOISE_STREAM])
    if args.start_noise > 0.0:
        offset = rng.uniform(-args.start_noise, args.start_noise, size=3)
        env.hand_init_pos = np.clip(np.asarray(env.hand_init_pos) + offset,
                                    env.mocap_low, env.mocap_high)
    obs, _ = env.reset()
    flip = {cam: upside_down(env, cam) for cam in args.cameras}

    extra = round(AFTER_SUCCESS_SECONDS * args.hz)
    frames: list[dict[str, np.ndarray]] = []
    actions: list[list[float]] = []
    proprio: list[list[float]] = []
    privileged: list[list[float]] = []
    success_step = None
    for t in range(args.max_steps):
        frames.append({cam: render_camera(renderer, env, cam, flip[cam])
                       for cam in args.cameras})
        proprio.append([f32(v) for v in obs[:4]])
        privileged.append(privileged_row(obs))
        row = [f32(v) for v in np.clip(policy.get_action(obs), -1.0, 1.0)]
        actions.append(row)
        action = np.asarray(row, dtype=np.float32)
        if args.action_noise > 0.0:
            noise = rng.normal(0.0, args.action_noise, size=action.shape)
            action = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
        for _ in range(args.repeat):
            obs, _reward, _terminated, _truncated, info = env.step(action)
            if success_step is None and info["success"]:
                success_step = t
        if success_step is not None and t >= success_step + extra:
            break
    renderer.close()
    env.close()

    ep_dir = args.out / task.removesuffix("-v3") / f"ep_{seed}"
    ep_dir.mkdir(parents=True, exist_ok=True)
    # Re-recording into the same directory: drop what an earlier run wrote there.
    for old in [ep_dir / "episode.json", *ep_dir.glob("frame_*.png")]:
        old.unlink(missing_ok=True)
    multi = len(args.cameras) > 1
    for t, by_cam in enumerate(frames):
        for cam, img in by_cam.items():
            name = f"frame_{t:03}_{cam}.png" if multi else f"frame_{t:03}.png"
            Image.fromarray(img).save(ep_dir / name, format="PNG", optimize=True)
    cam_text = ", ".join(args.cameras)
    noise_text = "".join([
        f", hand start within {args.start_noise:g} m" if args.start_noise > 0.0 else "",
        f", executed with action noise sigma {args.action_noise:g} (recorded actions clean)"
        if args.action_noise > 0.0 else "",
    ])
    meta = {
        "instruction": INSTRUCTIONS[task],
        "task": task,
        "success": success_step is not None,
        "success_step": success_step,
        "seed": seed,
        "fps": args.hz,
        "image_size": [IMAGE_SIZE, IMAGE_SIZE],
        **({"cameras": args.cameras} if multi else {}),
        "source": f"metaworld=={METAWORLD_VERSION} scripted expert, "
                  f"camera{'s' if multi else ''} {cam_text}{noise_text}",
        "renderer": f"mujoco=={mujoco.__version__} MUJOCO_GL={backend}",
        "actions": actions,
        "proprio": proprio,
        **({"privileged": privileged} if args.privileged else {}),
    }
    # episode.json last: a directory holding it is a complete episode.
    (ep_dir / "episode.json").write_text(dump_episode_json(meta), encoding="utf-8")
    return {"dir": ep_dir, "frames": len(frames), "success": meta["success"]}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    backend = choose_gl_backend()
    print(f"MUJOCO_GL={backend}", file=sys.stderr)
    warnings.filterwarnings("ignore")  # the experts warn about their P gains
    from importlib.metadata import version

    got = version("metaworld")
    if got != METAWORLD_VERSION:
        print(f"warning: metaworld {got} installed, the tool is written for "
              f"{METAWORLD_VERSION}", file=sys.stderr)
    ok = total = 0
    for task in args.tasks:
        for i in range(args.episodes_per_task):
            seed = args.seed_start + i
            ep = record_episode(task, seed, args, backend)
            total += 1
            ok += ep["success"]
            print(f"{ep['dir']}: {ep['frames']} frames, success={ep['success']}")
    print(f"{ok}/{total} episodes succeeded", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

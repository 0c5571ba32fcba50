"""Physics stability under random actions: how often each suite's simulation diverges.

    python bench/physics_stability.py                                   # issue target: 10,000 steps × 64 envs/suite
    python bench/physics_stability.py --suites long --steps 500 --out /tmp/long.md       # a short CPU run
    python bench/physics_stability.py --dump /tmp/events   # also save each divergence's last steps, for MuJoCo C

Each suite runs ``--batch`` environments (env ``i`` always plays task ``i % num_tasks``) for ``--steps`` control
steps with actions uniform in [-1, 1]^7, drawn afresh every step (gripper included). An episode that ends
(``max_steps``, success, or divergence) is reset in place with a new layout, so every env takes every step.

Divergence is what `envs.core.Env.step` flags in ``info["physics_error"]``: some |qvel| component above
``envs.core.MAX_SPEED`` after one of the control step's physics steps, or a non-finite value. The table also gives
the distribution of ``info["max_speed"]`` (the largest |qvel| component of a control step) over all env-steps, so
the margin between ordinary contact motion and the bound is visible.

``--dump DIR`` writes, per divergence, ``DIR/<suite>_<k>.npz`` with the env's pre-step physics state (qpos, qvel,
mocap_pos, mocap_quat, ctrl, qacc_warmstart) and action for its last ``--history`` control steps, so that the
event can be replayed in MuJoCo C (`mujoco.mj_step`) on the same model.
"""

from __future__ import annotations

import os
import sys

if __package__ in (None, ""):  # run as a file: import the repository's `envs`, not this file
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from mee_jax import platform as product_platform

product_platform.configure(os.environ.get("MEE_JAX_CACHE"))

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from envs import scene
from envs.core import MAX_SPEED

SPEED_THRESHOLDS = (20.0, 50.0, 100.0)


def make_chunk(env, chunk: int, record: bool):
    """A jitted function running ``chunk`` control steps of the batch with random actions and in-place resets."""
    step, reset = jax.vmap(env.step), jax.vmap(env.reset)

    def control_step(carry, key):
        states, tasks = carry
        action_key, reset_key = jax.random.split(key)
        batch = tasks.shape[0]
        actions = jax.random.uniform(action_key, (batch, 7), minval=-1.0, maxval=1.0)
        stepped = step(states, actions)
        fresh = reset(jax.random.split(reset_key, batch), tasks)
        done = stepped.done
        next_states = jax.tree.map(
            lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), new, old), fresh, stepped)
        out = {"max_speed": stepped.info["max_speed"], "physics_error": stepped.info["physics_error"],
               "done": done, "success": stepped.info["success"], "episode_step": stepped.info["step"]}
        if record:
            d = states.data
            out |= {"qpos": d.qpos, "qvel": d.qvel, "mocap_pos": d.mocap_pos, "mocap_quat": d.mocap_quat,
                    "qacc_warmstart": d.qacc_warmstart, "action": actions}
        return (next_states, tasks), out

    @jax.jit
    def run(states, tasks, key):
        (states, _), out = jax.lax.scan(control_step, (states, tasks), jax.random.split(key, chunk))
        return states, out

    return run


def bench_suite(name: str, batch: int, steps: int, chunk: int, seed: int, dump: str | None, history: int,
                budget_s: float = float("inf")) -> dict:
    env = envs.make(name, render=False)
    tasks = jnp.arange(batch, dtype=jnp.int32) % env.num_tasks
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), batch), tasks)
    run = make_chunk(env, chunk, record=dump is not None)
    key = jax.random.PRNGKey(seed + 1)

    start = time.perf_counter()
    compiled = run.lower(states, tasks, key).compile()
    compile_seconds = time.perf_counter() - start

    speeds, errors, dones, successes, events = [], [], [], [], []
    previous = None  # the previous chunk's recorded arrays (for --history across a chunk boundary)
    n_chunks = -(-steps // chunk)
    start = time.perf_counter()
    for k in range(n_chunks):
        key, chunk_key = jax.random.split(key)
        states, out = compiled(states, tasks, chunk_key)
        out = jax.tree.map(np.asarray, out)
        speeds.append(out["max_speed"])
        errors.append(out["physics_error"])
        dones.append(out["done"])
        successes.append(out["success"] & out["done"])
        for t, b in zip(*np.nonzero(out["physics_error"])):
            event = {"suite": name, "task": int(tasks[b]), "env": int(b), "step": int(k * chunk + t),
                     "episode_step": int(out["episode_step"][t, b]),
                     "speed_before": float(out["max_speed"][t - 1, b]) if t else float("nan"),
                     "max_speed": float(out["max_speed"][t, b])}
            if dump is not None:
                rows = {f: np.concatenate([previous[f][:, b], out[f][:, b]]) if previous is not None else out[f][:, b]
                        for f in ("qpos", "qvel", "mocap_pos", "mocap_quat", "qacc_warmstart", "action",
                                  "max_speed", "episode_step")}
                end = t + 1 + (chunk if previous is not None else 0)
                first = max(0, end - history)
                path = os.path.join(dump, f"{name}_{len(events)}.npz")
                np.savez(path, **{f: v[first:end] for f, v in rows.items()}, task=event["task"])
                event["dump"] = path
            events.append(event)
            print(f"  divergence: {event}", flush=True)
        previous = out if dump is not None else None
        if time.perf_counter() - start > budget_s and k + 1 < n_chunks:
            print(f"  {name}: time budget spent after {(k + 1) * chunk} steps", flush=True)
            break
        if (k + 1) % max(1, n_chunks // 10) == 0:
            print(f"  {name}: {(k + 1) * chunk} / {n_chunks * chunk} steps, {len(events)} divergences, "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
    run_seconds = time.perf_counter() - start
    speed = np.concatenate(speeds)
    finite = speed[np.isfinite(speed) & ~np.concatenate(errors)]
    return {
        "suite": name, "batch": batch, "steps": speed.shape[0], "env_steps": speed.size,
        "compile_s": compile_seconds, "run_s": run_seconds, "divergences": len(events), "events": events,
        "episodes": int(np.concatenate(dones).sum()), "successes": int(np.concatenate(successes).sum()),
        "speed_median": float(np.median(finite)), "speed_p999": float(np.quantile(finite, 0.999)),
        "speed_max": float(finite.max()),
        "above": {th: int((finite > th).sum()) for th in SPEED_THRESHOLDS},
        "divergent_tasks": sorted({e["task"] for e in events}),
    }


def format_results(results: list[dict], header: str) -> str:
    lines = [header, "",
             (f"Divergence = `info[\"physics_error\"]`: some |qvel| component above MAX_SPEED = {MAX_SPEED:g} "
              "(m/s or rad/s) after a physics step, or a non-finite value. Speed columns: the largest |qvel| "
              "component of each control step, over the env-steps that did not diverge."), "",
             ("| suite | envs × control steps | env-steps | divergences (tasks) | episodes ended | median speed | "
              "99.9% speed | max speed | steps > ") + " / > ".join(f"{th:g}" for th in SPEED_THRESHOLDS)
             + " | compile (s) | run (s) | env-steps/s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        tasks = f" ({', '.join(map(str, r['divergent_tasks']))})" if r["divergences"] else ""
        lines.append(
            f"| {r['suite']} | {r['batch']} × {r['steps']:,} | {r['env_steps']:,} | {r['divergences']}{tasks} | "
            f"{r['episodes']:,} | {r['speed_median']:.2f} | {r['speed_p999']:.1f} | {r['speed_max']:.1f} | "
            + " / ".join(str(r["above"][th]) for th in SPEED_THRESHOLDS)
            + f" | {r['compile_s']:.0f} | {r['run_s']:.0f} | {r['env_steps'] / r['run_s']:,.0f} |")
    events = [e for r in results for e in r["events"]]
    if events:
        lines += ["", ("Divergences (env-step where the bound was passed; speed = max |qvel| of that and the "
                       "previous control step):"), ""]
        lines += [f"- {e['suite']} task {e['task']}, env {e['env']}, bench step {e['step']}, episode step "
                  f"{e['episode_step']}: {e['speed_before']:.3g} → {e['max_speed']:.3g}" for e in events[:40]]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="spatial,object,goal,long")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10_000, help="control steps per env (rounded up to --chunk)")
    parser.add_argument("--chunk", type=int, default=100, help="control steps per compiled call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dump", help="folder for per-divergence replay files")
    parser.add_argument("--history", type=int, default=20, help="control steps kept before each divergence")
    parser.add_argument("--experts", help="comma-separated suites whose scripted-expert success on the 50 fixed "
                        "initial states per task is measured first (the scene change must not move it)")
    parser.add_argument("--geom-inertia", action="store_true",
                        help="free bodies keep the inertia their geoms give (the scenes before the isotropic-inertia "
                             "fix, envs.scene.isotropic_inertia), to show the divergence it removes")
    parser.add_argument("--budget-s", type=float, default=float("inf"),
                        help="stop a suite after this many seconds of stepping (the table says how many were run)")
    parser.add_argument("--out", help="markdown file to write")
    args = parser.parse_args()
    if args.dump:
        os.makedirs(args.dump, exist_ok=True)
    if args.geom_inertia:
        scene.isotropic_inertia = lambda mjcf, free_bodies_xml: mjcf

    device = jax.devices()[0]
    header = (f"Device: {device.platform} — {device.device_kind} ({len(jax.devices())} device(s) visible, one used; "
              f"jax {jax.__version__}, mujoco {mujoco.__version__}, {platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} CPUs){'; GEOM INERTIA (before the fix)' if args.geom_inertia else ''}. Command: `python bench/physics_stability.py {' '.join(sys.argv[1:])}`")
    print(header, flush=True)
    if args.experts:
        from envs import evaluate, experts

        for name in args.experts.split(","):
            start = time.perf_counter()
            report = evaluate.evaluate_suites(experts.expert_policy, [name], trials=50, render=False)
            text = (f"Scripted expert, 50 fixed initial states per task ({time.perf_counter() - start:.0f} s):\n\n"
                    + evaluate.format_report(report) + "\n")
            print(text, flush=True)
            if args.out:
                with open(args.out + f".experts_{name}.txt", "w") as f:
                    f.write(header + "\n\n" + text)
    results = []
    for name in (args.suites.split(",") if args.suites else []):
        results.append(bench_suite(name, args.batch, args.steps, args.chunk, args.seed, args.dump, args.history,
                                   args.budget_s))
        text = format_results(results, header)
        print(text, flush=True)
        if args.out:  # rewritten after each suite, so a run stopped part-way keeps what it measured
            os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
            with open(args.out, "w") as f:
                f.write(text)


if __name__ == "__main__":
    main()

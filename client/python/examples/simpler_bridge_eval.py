#!/usr/bin/python3
"""Evaluates a BLURR policy server on SimplerEnv's four Bridge (WidowX) tasks.

    build/server/blurr-server --checkpoint /models/pi0-bridge --listen 127.0.0.1:50051 &
    /usr/bin/python3 client/python/examples/simpler_bridge_eval.py --server 127.0.0.1:50051 --episodes 24

Tasks (SimplerEnv env names): widowx_carrot_on_plate (put carrot on plate), widowx_spoon_on_towel
(put spoon on towel), widowx_stack_cube (stack the green block on the yellow block),
widowx_put_eggplant_in_basket (put eggplant in basket). Each episode runs SimplerEnv's loop: reset
the env, reset the policy with the env's instruction, then step policy and env until the env
truncates (or the policy asks to terminate), following a changed instruction; the episode succeeds
when the env's last `terminated` flag is set. Prints the success rate per task and overall.

Runs where SimplerEnv (simpler_env + ManiSkill2_real2sim) is importable; elsewhere it says so and
exits with code 0 (nothing to evaluate). The policy's state comes from obs["agent"]["eef_pos"] as
SimplerEnv's pi0 adapters build it (see blurr_client.simpler_env).
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

BRIDGE_TASKS = (
    "widowx_carrot_on_plate",
    "widowx_spoon_on_towel",
    "widowx_stack_cube",
    "widowx_put_eggplant_in_basket",
)


def run_episode(env, policy, get_image, max_steps=500, log=None):
    """One SimplerEnv episode; returns (success, steps). `get_image(env, obs)` → uint8 [H, W, 3]."""
    obs, _ = env.reset()
    instruction = env.get_language_instruction()
    policy.reset(instruction)
    image = get_image(env, obs)
    predicted_terminated, terminated, truncated = False, False, False
    steps = 0
    while not (predicted_terminated or truncated) and steps < max_steps:
        _, action = policy.step(image, instruction, eef_pos=obs["agent"]["eef_pos"])
        predicted_terminated = bool(action["terminate_episode"][0] > 0)
        if predicted_terminated and not env.is_final_subtask():
            predicted_terminated = False
            env.advance_to_next_subtask()
        obs, _, terminated, truncated, _ = env.step(
            np.concatenate([action["world_vector"], action["rot_axangle"], action["gripper"]])
        )
        steps += 1
        new_instruction = env.get_language_instruction()
        if new_instruction != instruction:
            instruction = new_instruction
            if log:
                log(f"    new instruction: {instruction}")
        image = get_image(env, obs)
    return bool(terminated), steps


def evaluate(make_env, get_image, policy, tasks, episodes, max_steps, log=print):
    """Success rate per task: {task: (successes, episodes)}."""
    results = {}
    for task in tasks:
        env = make_env(task)
        successes = 0
        for ep in range(episodes):
            t0 = time.monotonic()
            success, steps = run_episode(env, policy, get_image, max_steps=max_steps, log=log)
            successes += int(success)
            log(f"  {task} episode {ep}: {'success' if success else 'failure'} after {steps} steps "
                f"({time.monotonic() - t0:.1f} s)")
        results[task] = (successes, episodes)
        if hasattr(env, "close"):
            env.close()
    return results


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--server", default="127.0.0.1:50051", help="HOST:PORT of blurr-server")
    p.add_argument("--tasks", nargs="+", default=list(BRIDGE_TASKS), choices=BRIDGE_TASKS)
    p.add_argument("--episodes", type=int, default=24, help="episodes per task")
    p.add_argument("--replan-every", type=int, default=4, help="actions executed per chunk")
    p.add_argument("--max-steps", type=int, default=500, help="safety bound on steps per episode")
    p.add_argument("--preset", default="", help="inference preset (baseline, pi0, blurr; default: the server's)")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per call")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        p.error("--episodes and --max-steps must be positive")

    try:
        import simpler_env
        from simpler_env.utils.env.observation_utils import get_image_from_maniskill2_obs_dict
    except ImportError as e:
        print(f"simpler_bridge_eval: SimplerEnv is not installed here ({e}); nothing to evaluate. "
              "Install SimplerEnv (github.com/simpler-env/SimplerEnv) with ManiSkill2_real2sim to run it.")
        return 0

    from blurr_client import PolicyClient, SimplerEnvPolicy

    with PolicyClient(args.server, timeout=args.timeout) as client:
        info = client.server_info()
        print(f"server {args.server}: {info.model.name} ({info.model.identity}) on {info.device}")
        for device in client.devices():
            print(f"  {device.describe()}")
        options = {"preset": args.preset} if args.preset else None
        policy = SimplerEnvPolicy(client, "widowx_bridge", replan_every=args.replan_every, options=options,
                                  noise_seed=args.noise_seed)
        try:
            results = evaluate(simpler_env.make, get_image_from_maniskill2_obs_dict, policy, args.tasks,
                               args.episodes, args.max_steps)
        finally:
            policy.close()
    total_s = sum(s for s, _ in results.values())
    total_n = sum(n for _, n in results.values())
    print("success rates:")
    for task, (s, n) in results.items():
        print(f"  {task:32s} {s / n:6.1%} ({s}/{n})")
    print(f"  {'overall':32s} {total_s / total_n:6.1%} ({total_s}/{total_n})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

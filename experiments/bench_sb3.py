"""The peer of `fdrl bench`: stable-baselines3's TD3 (PyTorch), K agents trained one after another in one
process, which is how federated-RL experiments are run with it today. Optional: the `bench` extra.

Each agent is the same TD3 update as our plain configuration: 256-wide two-layer MLPs for the actor and
both critics, batch 256, one gradient step per env step, policy delay 2, target smoothing 0.2 / 0.5,
Gaussian exploration 0.1, on gymnasium's own environment for the task. Per agent: `warmup` random steps
(no updates, untimed), then `steps` timed steps, each one env step plus one update. The aggregate rate of
K sequential agents is K * steps / (sum of their timed seconds); agents after the first `agents` timed
ones would take the same time each, so the rate for larger K is the same (the report says so).
"""
from __future__ import annotations

import statistics
import time

GYM_IDS = {
    "pendulum": "Pendulum-v1",
    "cartpole": "CartPole-v1",  # discrete: not a TD3 task in SB3; refused below
    "halfcheetah": "HalfCheetah-v5",
    "hopper": "Hopper-v5",
    "walker2d": "Walker2d-v5",
    "ant": "Ant-v5",
    "humanoid": "Humanoid-v5",
    "lunarlander": "LunarLanderContinuous-v3",
    "bipedalwalker": "BipedalWalker-v3",
}


class PeerUnavailable(Exception):
    """stable-baselines3 or PyTorch is not installed, or the task has no continuous gymnasium twin."""


def bench_sb3(task: str, agents: int = 2, steps: int = 1000, warmup: int = 300, hidden: int = 256,
              batch_size: int = 256, device: str = "auto") -> dict:
    try:
        import gymnasium as gym
        import numpy as np
        import torch
        from stable_baselines3 import TD3
        from stable_baselines3.common.noise import NormalActionNoise
    except ImportError as e:
        raise PeerUnavailable(f"the stable-baselines3 peer needs the bench extra (pip install -e '.[bench]' in the fdrl_jax checkout): {e}")
    if task not in GYM_IDS or task == "cartpole":
        raise PeerUnavailable(f"task {task!r} has no continuous-action gymnasium twin for SB3's TD3")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"

    seconds = []
    for i in range(agents):
        env = gym.make(GYM_IDS[task])
        act_dim = env.action_space.shape[0]
        model = TD3(
            "MlpPolicy", env, learning_rate=3e-4, buffer_size=warmup + steps + 100, learning_starts=warmup,
            batch_size=batch_size, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_delay=2,
            target_policy_noise=0.2, target_noise_clip=0.5,
            action_noise=NormalActionNoise(np.zeros(act_dim), 0.1 * np.ones(act_dim)),
            policy_kwargs={"net_arch": [hidden, hidden]}, device=device, seed=i, verbose=0,
        )
        model.learn(warmup + 20)  # random warm-up plus 20 updates: CUDA/cuBLAS start-up is not timed
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        seconds.append(time.perf_counter() - t0)
        env.close()
    per_agent = [steps / s for s in seconds]
    median = statistics.median(per_agent)
    return {
        "task": task, "label": "SB3 TD3", "agents_timed": agents, "steps": steps, "hidden": hidden,
        "batch_size": batch_size, "device": device if device == "cpu" else torch.cuda.get_device_name(),
        "torch": torch.__version__, "client_updates_per_s": agents * steps / sum(seconds),
        "per_agent_median": median, "spread": (max(per_agent) - min(per_agent)) / median,
    }

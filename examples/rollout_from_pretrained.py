"""Load a trained icrt_histat checkpoint and roll it out yourself: from_pretrained + its pre/post-processors +
a plain gymnasium loop. Optionally hand it prompt demonstrations from another dataset (e.g. of a task it was
never trained on).

    # a PickCube checkpoint of `make demo`, 10 episodes on test seeds
    .venv/bin/python examples/rollout_from_pretrained.py \\
        --checkpoint outputs/demo/train_PickCube-v1_histat/checkpoints/last/pretrained_model --task PickCube-v1
    # a CubeToZone checkpoint of `make demo-icl` on a held-out pair, prompted from the prompt dataset
    .venv/bin/python examples/rollout_from_pretrained.py --checkpoint outputs/demo_icl/train_icrt/checkpoints/last/pretrained_model \\
        --task CubeToZone-red-white-v1 --prompt_root outputs/demo_icl/data/prompts
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # everything below is local: never wait for the Hub

import numpy as np
import torch
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_pre_post_processors

from lerobot_histat.envs.maniskill import ManiSkillEnvConfig
from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy
from lerobot_histat.seeds import seeds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a pretrained_model folder (or a Hub repo id)")
    p.add_argument("--task", default="PickCube-v1", help="a ManiSkill task of lerobot_histat.envs.maniskill")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--prompt_root", default=None, help="a LeRobotDataset folder of demonstrations to prompt with")
    a = p.parse_args()

    policy = ICRTHistatPolicy.from_pretrained(a.checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=a.checkpoint)
    if a.prompt_root:
        print(policy.use_prompts(a.prompt_root))  # normalised with the checkpoint's statistics

    env_cfg = ManiSkillEnvConfig(task=a.task, obs_type="state")
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    env = env_cfg.make_single_env(render_mode=None)
    successes = 0
    for seed in seeds("test", a.episodes):
        obs, _ = env.reset(seed=seed)
        policy.reset()  # a new rollout: the prompt is chosen again from the observation's task text
        for _ in range(env_cfg.episode_length):
            batch = preprocess_observation({k: v[None] for k, v in obs.items()})  # numpy -> torch, batch of 1
            batch["task"] = [env.task_description]
            with torch.inference_mode():
                action = post(policy.select_action(pre(env_pre(batch))))
            action = env_post({"action": action})["action"][0].numpy()
            obs, _reward, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        successes += bool(info["is_success"])
        print(f"seed {seed}: {'success' if info['is_success'] else 'failure'}")
    env.close()
    print(f"{successes}/{a.episodes} successes on {a.task}")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()

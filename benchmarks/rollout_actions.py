"""The actions ``select_action`` returns over a short closed-loop CubeToZone rollout of one checkpoint, saved
to a ``.npy`` file: run it with two versions of the code (e.g. a ``git worktree`` of an older commit on
``PYTHONPATH``) and compare the files, to show that a refactor left the policy's behaviour unchanged.

    PYTHONPATH=/path/to/old/worktree python benchmarks/rollout_actions.py CKPT PROMPTS /tmp/old.npy
    python benchmarks/rollout_actions.py CKPT PROMPTS /tmp/new.npy
    python -c "import numpy as n; print(abs(n.load('/tmp/old.npy') - n.load('/tmp/new.npy')).max())"
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import torch

from lerobot_histat.bench.loading import load_for_eval
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.metrics.prompt_following import family_env_config
from lerobot_histat.seeds import first_seed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("prompt_root", help="a LeRobotDataset of CubeToZone demonstrations (the policy's prompts)")
    p.add_argument("out", help=".npy file for the (steps, action_dim) actions")
    p.add_argument("--steps", type=int, default=20)
    a = p.parse_args(argv)
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation

    policy, pre, post = load_for_eval(a.checkpoint)
    policy.use_prompts(a.prompt_root)
    cfg = dataclasses.replace(family_env_config(), task=CUBE_TO_ZONE.held_out[0].task, terminate_on_success=False,
                              features={}, features_map={})
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=policy.config)
    env = cfg.make_single_env(render_mode=None)
    obs, _ = env.reset(seed=first_seed("validation"))
    policy.reset()
    actions = []
    for _ in range(a.steps):
        batch = preprocess_observation({k: x[None] for k, x in obs.items()})
        batch["task"] = [env.task_description]
        with torch.inference_mode():
            action = env_post({"action": post(policy.select_action(pre(env_pre(batch))))})["action"][0].numpy()
        actions.append(action)
        obs, *_ = env.step(action)
    np.save(a.out, np.stack(actions))
    print("saved", a.out, np.stack(actions)[:2])
    return 0


if __name__ == "__main__":
    sys.exit(main())

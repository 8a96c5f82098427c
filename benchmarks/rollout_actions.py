"""The actions ``select_action`` returns over a short closed-loop CubeToZone rollout of one checkpoint, saved
to a ``.npy`` file: run it with two versions of the code (e.g. a ``git worktree`` of an older commit on
``PYTHONPATH``) and compare the files, to show that a refactor left the policy's behaviour unchanged.

    PYTHONPATH=/path/to/old/worktree python benchmarks/rollout_actions.py CKPT PROMPTS /tmp/old.npy
    python benchmarks/rollout_actions.py CKPT PROMPTS /tmp/new.npy
    python -c "import numpy as n; print(abs(n.load('/tmp/old.npy') - n.load('/tmp/new.npy')).max())"
"""
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
sys.path.insert(0, str(Path(__file__).resolve().parent))
from icl_table import load, env_config
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.envs.utils import preprocess_observation
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE as F
from lerobot_histat.seeds import first_seed
policy, pre, post = load(sys.argv[1])
policy.use_prompts(sys.argv[2])
v = F.held_out[0]
cfg = dataclasses.replace(env_config(), task=v.task, terminate_on_success=False, features={}, features_map={})
env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=policy.config)
env = cfg.make_single_env(render_mode=None)
obs, _ = env.reset(seed=first_seed("validation")); policy.reset()
acts = []
for t in range(20):
    b = preprocess_observation({k: x[None] for k, x in obs.items()}); b["task"] = [env.task_description]
    with torch.inference_mode():
        a = post(policy.select_action(pre(env_pre(b))))
    a = env_post({"action": a})["action"][0].numpy(); acts.append(a)
    obs, *_ = env.step(a)
np.save(sys.argv[3], np.stack(acts)); print("saved", sys.argv[3], np.stack(acts)[:2])

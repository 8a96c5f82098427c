#!/usr/bin/env bash
# StackOrder demonstrations: 200 per training order (4), 5 prompt demonstrations per order (all 6) on prompt
# seeds; AFTER_SUCCESS steps after the success (default: the family's, stack_order.json). Resumable: rerun it
# and the recorder tops each task up to its count. The three scripts, each logging where the next one waits:
#   mkdir -p outputs/icl_stack_general
#   nohup bash benchmarks/icl_stack_general/record.sh > outputs/icl_stack_general/record.log 2>&1 &
#   nohup bash benchmarks/icl_stack_general/train.sh > outputs/icl_stack_general/train.log 2>&1 &
#   nohup bash benchmarks/icl_stack_general/eval.sh > outputs/icl_stack_general/eval.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
O=outputs/icl_stack_general/data
eval "$(.venv/bin/python - <<'PY'
from lerobot_histat.envs.families.stack_order import STACK_ORDER as F
print(f"TRAIN_FIRST={F.train[0].task}")
print("TRAIN_REST=[" + ",".join(v.task for v in F.train[1:]) + "]")
every = list(F.variants)
print(f"ALL_FIRST={every[0]}")
print("ALL_REST=[" + ",".join(every[1:]) + "]")
print(f"TRAIN_SEED={F.seeds['train_demos']} PROMPT_SEED={F.seeds['prompt_demos']} FAMILY_AFTER={F.after_success_steps}")
PY
)"
AFTER_SUCCESS=${AFTER_SUCCESS:-$FAMILY_AFTER}
.venv/bin/lerobot-histat-record --env.type=maniskill --env.task=$TRAIN_FIRST --env.obs_type=state "--extra_tasks=$TRAIN_REST" \
  --num_episodes=200 --root=$O/train --repo_id=local/stack_train --seed=$TRAIN_SEED --num_workers=0 \
  --after_success_steps=$AFTER_SUCCESS
.venv/bin/lerobot-histat-record --env.type=maniskill --env.task=$ALL_FIRST --env.obs_type=state "--extra_tasks=$ALL_REST" \
  --num_episodes=5 --root=$O/prompts --repo_id=local/stack_prompts --seed=$PROMPT_SEED --num_workers=0 \
  --after_success_steps=$AFTER_SUCCESS
echo RECORD_DONE

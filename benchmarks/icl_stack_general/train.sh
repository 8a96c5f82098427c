#!/usr/bin/env bash
# StackOrder, the general path with the family's entity pointer options (a pick per step, two per kind), the
# CubeToZone general path's budget: HiST-AT, 2400 steps x batch 16, 16 prompt frames, 8 query steps.
set -euo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
trap 'echo "TRAIN_FAILED $(date +%T)"' ERR  # eval.sh stops waiting
while ! grep -q RECORD_DONE outputs/icl_stack_general/record.log; do sleep 15; done
echo "train start $(date +%T)"
OUT=outputs/icl_stack_general/train
if [ -f $OUT/checkpoints/last/pretrained_model/train_config.json ]; then  # resume after an interruption
  .venv/bin/lerobot-train --config_path=$OUT/checkpoints/last/pretrained_model/train_config.json --resume=true
else
  rm -rf $OUT
  .venv/bin/lerobot-train --policy.type=icrt_histat --policy.tokenizer.type=histat \
    --dataset.repo_id=local/stack_train --dataset.root=outputs/icl_stack_general/data/train --policy.device=cpu \
    --policy.push_to_hub=false --wandb.enable=false --batch_size=16 --steps=2400 --save_freq=600 --log_freq=100 \
    --num_workers=2 --output_dir=$OUT --job_name=icl_stack_general \
    --policy.max_prompt_steps=16 --policy.observation_tokens=entities --policy.n_query_steps=8 \
    --policy.prompt_memory=true --policy.entity_pointer=true \
    --policy.entity_pointer_per_step=true --policy.entity_pointer_heads=2
fi
echo "TRAIN_DONE $(date +%T)"

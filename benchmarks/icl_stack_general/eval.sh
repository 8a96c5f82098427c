#!/usr/bin/env bash
# After training: per-stage table on validation seeds (a look at the checkpoint; it gates nothing, the
# configuration was fixed before training), then on test seeds (right prompt, another
# order's prompt on its own seeds), then full length (stays done). Resumable per cell.
set -euo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
L=outputs/icl_stack_general/train.log
while ! grep -q TRAIN_DONE $L 2>/dev/null; do
  if grep -q TRAIN_FAILED $L 2>/dev/null; then echo "training failed (see $L); nothing to evaluate"; exit 1; fi
  sleep 15
done
CKPT=outputs/icl_stack_general/train/checkpoints/last/pretrained_model
P=outputs/icl_stack_general/data/prompts
T=(.venv/bin/python benchmarks/icl_stack_table.py --checkpoint $CKPT --prompt_root $P --prompt_repo_id local/stack_prompts)
"${T[@]}" --episodes 20 --seeds validation --rows right_prompt --work_dir outputs/icl_stack_general/table_validation \
  --out results/icl_stack/general_validation.json
echo "VALIDATION_DONE $(date +%T)"
"${T[@]}" --episodes 50 --seeds test --rows right_prompt,other_prompt_independent,replay \
  --work_dir outputs/icl_stack_general/table_test --out results/icl_stack/general_test.json
echo "TABLE_DONE $(date +%T)"
"${T[@]}" --episodes 50 --seeds test --rows right_prompt --full_length \
  --work_dir outputs/icl_stack_general/table_test_full --out results/icl_stack/general_full_length_test.json
.venv/bin/python benchmarks/icl_stack_picks.py --checkpoint $CKPT --prompt_root $P --prompt_repo_id local/stack_prompts \
  --seeds validation --episodes 10 --out results/icl_stack/general_picks_validation.json
echo "EVAL_DONE $(date +%T)"

#!/usr/bin/env bash
# The same StackOrder checkpoint with its gripper command snapped to open / closed at execution
# (--snap_binary_actions; policies/binary_actions.py), then CubeToZone's general-path checkpoint the same way.
# Validation first (the release traces, both ways), then the test tables. Resumable per cell.
set -euo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
CKPT=outputs/icl_stack_general/train/checkpoints/last/pretrained_model
P=outputs/icl_stack_general/data/prompts
W=outputs/icl_stack_general
T=(.venv/bin/python benchmarks/icl_stack_table.py --checkpoint $CKPT --prompt_root $P --prompt_repo_id local/stack_prompts
   --snap_binary_actions)
R=(.venv/bin/python benchmarks/icl_release_trace.py --checkpoint $CKPT --prompt_root $P --prompt_repo_id local/stack_prompts
   --episodes 5)
"${T[@]}" --episodes 20 --seeds validation --rows right_prompt --work_dir $W/table_validation_snap \
  --out results/icl_stack/general_snap_validation.json
"${R[@]}" --out results/icl_stack/release_trace_validation.json
"${R[@]}" --snap_binary_actions --out results/icl_stack/release_trace_snap_validation.json
echo "VALIDATION_DONE $(date +%T)"
"${T[@]}" --episodes 50 --seeds test --rows right_prompt,other_prompt_independent --work_dir $W/table_test_snap \
  --out results/icl_stack/general_snap_test.json
"${T[@]}" --episodes 50 --seeds test --rows right_prompt --full_length --work_dir $W/table_test_full_snap \
  --out results/icl_stack/general_snap_full_length_test.json
echo "STACK_DONE $(date +%T)"
# CubeToZone, the entity-pointer checkpoint of docs/in_context.md, run to full length
.venv/bin/python benchmarks/icl_table.py --checkpoint outputs/icl_entity_pointer/train/checkpoints/last/pretrained_model \
  --prompt_root outputs/icl_general/data/prompts --episodes 50 --seeds test --rows right_prompt --full_length \
  --snap_binary_actions --work_dir outputs/icl_entity_pointer/table_test_full_snap \
  --out results/icl/entity_pointer_snap_full_length_test.json
echo "EVAL_DONE $(date +%T)"
# CubeToZone, the checkpoint trained on demonstrations resting to the step limit (docs/in_context.md), the same way
.venv/bin/python benchmarks/icl_table.py --checkpoint outputs/icl_rest/train/checkpoints/last/pretrained_model \
  --prompt_root outputs/icl_rest/data/prompts --episodes 50 --seeds test --rows right_prompt --full_length \
  --snap_binary_actions --work_dir outputs/icl_rest/table_test_full_snap \
  --out results/icl/rest_snap_full_length_test.json
echo "REST_DONE $(date +%T)"

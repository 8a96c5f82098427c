#!/usr/bin/env bash
# Issue 42 validation runs, one after another (validation seeds 100000-100049; never test seeds).
# Each step is one benchmarks/policy_compare.py invocation; finished runs are reused on a rerun.
set -uo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
PC=(.venv/bin/python benchmarks/policy_compare.py --root outputs/act_data/PickCube-v1 --repo_id local/act_pickcube
    --steps 2500 --batch_size 16 --tokenizer histat --eval_episodes 50 --start_seed 100000 --seed 1000
    --num_workers 2 --threads 1)
COMMON='--policy.dim_model=256 --policy.dim_feedforward=1024 --policy.temporal_ensemble_coeff=0.01'
ENVMAP="--policy.normalization_mapping='{\"VISUAL\":\"MEAN_STD\",\"STATE\":\"MEAN_STD\",\"ENV\":\"MEAN_STD\",\"ACTION\":\"MEAN_STD\"}'"
R=results/act_validation
W=outputs/act_validation
DRY=${DRY:-}
ONLY=${ONLY:-}  # e.g. ONLY=cvae: only the steps whose label contains it
# A step whose results JSON exists is skipped: rerunning it would reuse the runs but rewrite their
# provenance (git, load, time) with today's.
step() {
  local label=$1 out; shift
  out=$(printf '%s\n' "$@" | grep -A1 -x -- --results | tail -1)
  if [ -n "$ONLY" ] && [[ "$label" != *"$ONLY"* ]]; then return; fi
  if [ -f "$out" ] && [ -z "$DRY" ]; then echo "=== $label: $out exists, skipped"; return; fi
  echo "=== [$(date -u +%H:%M:%S) UTC] $label"; "${PC[@]}" "$@" $DRY; echo "=== [$(date -u +%H:%M:%S) UTC] done rc=$?"
}

# 1-2. the fix: LeRobot ACT with ENV in its mapping, act_histat (HiST-AT) with its new default
step "fixed: act + ENV mapping, act_histat" --policies act,act_histat --chunk_size 8 --n_action_steps 1 --lrs 1e-4 \
  --common_args="$COMMON" --act_args="$ENVMAP" --work_dir $W/fixed --results $R/fixed.json
# 3. LeRobot ACT as shipped (ACT's own mapping: environment_state raw)
step "as shipped: act" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 \
  --common_args="$COMMON" --work_dir $W/as_shipped --results $R/as_shipped.json
# 4. cause 2: ACT's preset lr 1e-5 (with the ENV fix)
step "cause 2: act + ENV at lr 1e-5" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-5 \
  --common_args="$COMMON" --act_args="$ENVMAP" --work_dir $W/fixed --results $R/cause2_lr1e-5.json
# 5. cause 3: chunk 30 (with the ENV fix)
step "cause 3: act + ENV at chunk 30" --policies act --chunk_size 30 --n_action_steps 1 --lrs 1e-4 \
  --common_args="$COMMON" --act_args="$ENVMAP" --work_dir $W/chunk30 --results $R/cause3_chunk30.json
# 6. a variation of act_histat: lr 3e-4
step "variation: act_histat lr 3e-4" --policies act_histat --chunk_size 8 --n_action_steps 1 --lrs 3e-4 \
  --common_args="$COMMON" --work_dir $W/fixed --results $R/act_histat_lr3e-4.json
# 7. whether ACT's cVAE helps at this budget (the issue's search asks): LeRobot ACT + ENV without it
step "cvae: act + ENV, use_vae=false" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 \
  --common_args="$COMMON --policy.use_vae=false" --act_args="$ENVMAP" --work_dir $W/no_vae --results $R/no_vae.json
# 8. dropout (ACT's 0.1; our policies train without): LeRobot ACT + ENV with --policy.dropout=0
step "dropout: act + ENV, dropout 0" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 \
  --common_args="$COMMON --policy.dropout=0.0" --act_args="$ENVMAP" --work_dir $W/dropout0 --results $R/dropout0.json
# 9-10. a second training seed (1001) for the dropout comparison: the baseline (ACT's 0.1) and dropout 0
step "seed 1001: act + ENV (dropout 0.1)" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 --seed 1001 \
  --common_args="$COMMON" --act_args="$ENVMAP" --work_dir $W/seed1001 --results $R/seed1001_baseline.json
step "seed 1001: dropout: act + ENV, dropout 0" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 --seed 1001 \
  --common_args="$COMMON --policy.dropout=0.0" --act_args="$ENVMAP" --work_dir $W/seed1001_dropout0 --results $R/seed1001_dropout0.json
# 11-12. a third training seed (1002), the same pair
step "seed 1002: act + ENV (dropout 0.1)" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 --seed 1002 \
  --common_args="$COMMON" --act_args="$ENVMAP" --work_dir $W/seed1002 --results $R/seed1002_baseline.json
step "seed 1002: dropout: act + ENV, dropout 0" --policies act --chunk_size 8 --n_action_steps 1 --lrs 1e-4 --seed 1002 \
  --common_args="$COMMON --policy.dropout=0.0" --act_args="$ENVMAP" --work_dir $W/seed1002_dropout0 --results $R/seed1002_dropout0.json

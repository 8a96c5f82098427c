#!/usr/bin/env bash
# A short CUDA smoke test of what `lerobot-histat-suite --profile gpu` runs (a few minutes on one GPU):
#   1. record 2 PickCube demonstrations with the scripted expert (ManiSkill physics on the CPU)
#   2. 20 lerobot-train steps of icrt_histat (HiST-AT) on cuda with AMP
#   3. 2 lerobot-eval episodes of that checkpoint on cuda, --env.sim_backend=physx_cpu
#   4. the same 20 steps for act_histat (HiST-AT in place of ACT's cVAE encoder)
# The training options are the gpu profile's own (lerobot_histat/suite/plan.py and profiles.py), with the
# budget cut to SMOKE_STEPS steps of batch SMOKE_BATCH. Refuses to run (exit 2) where torch sees no GPU.
# Outputs under ${OUT:-outputs/gpu_smoke} (data/, train_*/, eval_*/ and a log per stage); timings per stage.
#   bash scripts/gpu_smoke.sh
#   OUT=/tmp/smoke SMOKE_EVAL_ACT=1 bash scripts/gpu_smoke.sh   # also evaluate the act_histat checkpoint
#   SMOKE_CAMERA=1 bash scripts/gpu_smoke.sh   # also cameras only: record RGB-D, train, evaluate from pixels
set -euo pipefail
cd "$(dirname "$0")/.."

BIN=${BIN:-.venv/bin}
OUT=${OUT:-outputs/gpu_smoke}
STEPS=${SMOKE_STEPS:-20}
BATCH=${SMOKE_BATCH:-16}
DEMOS=2
EVAL_EPISODES=2
SIM_BACKEND=physx_cpu  # the suite's pinned physics (Profile.sim_backend): the CPU results' physics
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled TOKENIZERS_PARALLELISM=false
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}

die() { echo "gpu_smoke: error: $*" >&2; exit 2; }
[ -x "$BIN/python" ] || die "no $BIN/python; make the venv first (make setup) or set BIN=<venv>/bin"
if ! GPU=$("$BIN/python" -c '
import sys, torch
if not torch.cuda.is_available():
    sys.exit(f"torch {torch.__version__} sees no CUDA GPU (torch.cuda.is_available() is False; CUDA build: {torch.version.cuda})")
print(torch.cuda.get_device_name(0))
'); then
  die "this smoke test needs a CUDA GPU; nothing was run"
fi

T0=$SECONDS
STAGES=()
stage() { echo; echo "=== [$(date +%H:%M:%S)] $* ==="; STAGE_T0=$SECONDS; }
done_stage() {
  local took=$((SECONDS - STAGE_T0))
  STAGES+=("$(printf '%-28s %5d s' "$1" "$took")")
  echo "--- $1 took ${took} s (total $((SECONDS - T0)) s)"
}
run() {  # run "log name" cmd...: output to the terminal and to $OUT/<log name>.log; fails loudly
  local log="$OUT/$1.log"; shift
  echo "\$ $*" | tee "$log"
  if ! "$@" 2>&1 | tee -a "$log"; then
    echo "gpu_smoke: FAILED: $* (log: $log)" >&2
    exit 1
  fi
}

echo "gpu_smoke on ${GPU}: ${DEMOS} demonstrations, ${STEPS} steps x batch ${BATCH}, ${EVAL_EPISODES} eval episodes -> ${OUT}"
mkdir -p "$OUT"
rm -rf "$OUT/data" "$OUT"/train_* "$OUT"/eval_*  # a fresh smoke every time (lerobot-train refuses an old output_dir)
ENV_ARGS=(--env.type=maniskill --env.task=PickCube-v1 --env.obs_type=state --env.sim_backend="$SIM_BACKEND")
DATA="$OUT/data/PickCube"
REPO_ID=local/gpu_smoke_PickCube
# the gpu profile's options for each policy (the suite's Run.train_args(), without the budget)
train_args() {
  "$BIN/python" - "$1" <<'PY'
import sys

from lerobot_histat.suite.plan import Run, act_histat, icrt
from lerobot_histat.suite.profiles import get_profile

config = {"icrt_histat": icrt("histat"), "act_histat": act_histat("histat")}[sys.argv[1]]
print("\n".join(Run(config, "PickCube", 1, get_profile("gpu")).train_args()))
PY
}
EVAL_SEED=$("$BIN/python" -c "from lerobot_histat.seeds import first_seed; print(first_seed('validation'))")

stage "1/4 record ${DEMOS} PickCube demonstrations (scripted expert, ${SIM_BACKEND}) -> ${DATA}"
run record "$BIN/lerobot-histat-record" "${ENV_ARGS[@]}" --num_episodes="$DEMOS" --root="$DATA" \
  --repo_id="$REPO_ID" --seed=0 --num_workers=1
done_stage record

train() {  # train <policy type>: STEPS steps on cuda with AMP -> $OUT/train_<policy type>
  local policy=$1 args
  mapfile -t args < <(train_args "$policy")
  [ "${#args[@]}" -gt 0 ] || { echo "gpu_smoke: no training options for $policy from the suite's plan" >&2; exit 1; }
  run "train_$policy" "$BIN/lerobot-train" "${args[@]}" --dataset.repo_id="$REPO_ID" --dataset.root="$DATA" \
    --policy.device=cuda --policy.use_amp=true --policy.push_to_hub=false --wandb.enable=false \
    --batch_size="$BATCH" --steps="$STEPS" --save_freq="$STEPS" --log_freq=5 --num_workers=2 --seed=1 \
    --output_dir="$OUT/train_$policy" --job_name="gpu_smoke_$policy"
  [ -f "$OUT/train_$policy/checkpoints/last/pretrained_model/model.safetensors" ] || {
    echo "gpu_smoke: lerobot-train wrote no checkpoint under $OUT/train_$policy" >&2; exit 1; }
}
evaluate() {  # evaluate <policy type>: EVAL_EPISODES lerobot-eval episodes on cuda -> $OUT/eval_<policy type>
  local policy=$1
  run "eval_$policy" "$BIN/lerobot-eval" --policy.path="$OUT/train_$policy/checkpoints/last/pretrained_model" \
    "${ENV_ARGS[@]}" --policy.device=cuda --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size="$EVAL_EPISODES" \
    --output_dir="$OUT/eval_$policy" --seed="$EVAL_SEED"
  "$BIN/python" - "$OUT/eval_$policy" <<'PY'
import sys

from lerobot_histat.suite.lerobot_cli import read_eval_info

r = read_eval_info(sys.argv[1])
print(f"lerobot-eval: {r.successes}/{r.episodes} successes (a smoke test: 20 steps learn nothing), {r.eval_seconds:.1f} s")
PY
}

stage "2/4 train icrt_histat (HiST-AT), ${STEPS} steps on cuda with AMP -> $OUT/train_icrt_histat"
train icrt_histat
done_stage "train icrt_histat"

stage "3/4 evaluate icrt_histat: ${EVAL_EPISODES} episodes with lerobot-eval on cuda (seeds from ${EVAL_SEED}, ${SIM_BACKEND})"
evaluate icrt_histat
done_stage "eval icrt_histat"

stage "4/4 train act_histat (HiST-AT), ${STEPS} steps on cuda with AMP -> $OUT/train_act_histat"
train act_histat
done_stage "train act_histat"

if [ -n "${SMOKE_EVAL_ACT:-}" ]; then
  stage "evaluate act_histat: ${EVAL_EPISODES} episodes with lerobot-eval on cuda"
  evaluate act_histat
  done_stage "eval act_histat"
fi

if [ -n "${SMOKE_CAMERA:-}" ]; then
  # Cameras only (docs/cameras.md): base + hand camera, RGB-D, 64x64; icrt_histat without the env state, the
  # paper's ResNet-18. Never run on a GPU yet (no GPU was lent when it was written).
  CAM_ENV=(--env.type=maniskill --env.task=PickCube-v1 --env.obs_type=pixels_agent_pos --env.sim_backend="$SIM_BACKEND"
           '--env.camera_names=[base_camera,hand_camera]' --env.use_depth=true --env.observation_height=64
           --env.observation_width=64)
  CAM_DATA="$OUT/data/PickCube_rgbd64"
  stage "camera: record ${DEMOS} RGB-D demonstrations -> ${CAM_DATA}"
  run record_camera "$BIN/lerobot-histat-record" "${CAM_ENV[@]}" --num_episodes="$DEMOS" --root="$CAM_DATA" \
    --repo_id=local/gpu_smoke_PickCube_rgbd64 --seed=0 --num_workers=1
  done_stage "record camera"
  stage "camera: train icrt_histat from cameras + proprioception, ${STEPS} steps on cuda with AMP"
  mapfile -t args < <(train_args icrt_histat)
  run train_camera "$BIN/lerobot-train" "${args[@]}" --policy.use_env_state=false '--policy.env_state_kept=[goal_pos]' --policy.vision_backbone=resnet18 \
    --dataset.repo_id=local/gpu_smoke_PickCube_rgbd64 --dataset.root="$CAM_DATA" --policy.device=cuda \
    --policy.use_amp=true --policy.push_to_hub=false --wandb.enable=false --batch_size="$BATCH" --steps="$STEPS" \
    --save_freq="$STEPS" --log_freq=5 --num_workers=2 --seed=1 --output_dir="$OUT/train_camera" --job_name=gpu_smoke_camera
  done_stage "train camera"
  stage "camera: evaluate from pixels, ${EVAL_EPISODES} episodes"
  run eval_camera "$BIN/lerobot-eval" --policy.path="$OUT/train_camera/checkpoints/last/pretrained_model" \
    "${CAM_ENV[@]}" --policy.device=cuda --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size="$EVAL_EPISODES" \
    --output_dir="$OUT/eval_camera" --seed="$EVAL_SEED"
  done_stage "eval camera"
fi

echo
echo "=== gpu_smoke passed on ${GPU} in $((SECONDS - T0)) s ==="
printf '%s\n' "${STAGES[@]}"

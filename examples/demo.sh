#!/usr/bin/env bash
# `make demo`: the main job end to end on a CPU machine, offline.
#   1. record scripted-expert demonstrations into a LeRobotDataset (lerobot-histat-record)
#   2. train icrt_histat with the HiST-AT tokenizer (LeRobot's own lerobot-train)
#   3. evaluate on new episodes with LeRobot's own lerobot-eval (success rate + rollout videos)
# Every knob is an environment variable (docs/demo.md); the training options are configs/icrt_histat_cpu*.args.
set -euo pipefail
cd "$(dirname "$0")/.."

ENV_TYPE=${DEMO_ENV_TYPE:-maniskill}
# Enough demonstrations to cover the task's variation (docs/demo.md: 60 PickCube demos are memorised;
# 500 reach 85% of new episodes, 800 90%). robosuite Lift episodes are about twice as long as PickCube's.
# (benchmarks/learning_curve.py reads these defaults: robosuite's first, ManiSkill's second.)
ARGS_FILES=(configs/icrt_histat_cpu.args)
if [ "$ENV_TYPE" = robosuite ]; then
  TASK=${DEMO_TASK:-Lift}
  ROBOT=${DEMO_ROBOT:-UR5e}
  EPISODES=${DEMO_EPISODES:-200}
  ARGS_FILES+=(configs/icrt_histat_cpu_lift.args)
else
  TASK=${DEMO_TASK:-PickCube-v1}
  ROBOT=${DEMO_ROBOT:-}
  EPISODES=${DEMO_EPISODES:-800}
fi
# The training options come from the configs (one place, so the demo and the docs cannot disagree); the
# knobs below override them, as later lerobot-train options win.
mapfile -t TRAIN_ARGS < <(sed -e 's/#.*//' -e 's/^[[:space:]]*//' -e 's/[[:space:]]*$//' "${ARGS_FILES[@]}" | grep -v '^$')
arg() { local v=""; for a in "${TRAIN_ARGS[@]}"; do [[ $a == "$1="* ]] && v=${a#*=}; done; echo "$v"; }
STEPS=${DEMO_STEPS:-$(arg --steps)}
BATCH=${DEMO_BATCH:-$(arg --batch_size)}
WORKERS=${DEMO_WORKERS:-$(arg --num_workers)}
# A checkpoint every SAVE_FREQ steps: benchmarks/learning_curve.py --train-dir reads the curve off them.
SAVE_FREQ=${DEMO_SAVE_FREQ:-$(arg --save_freq)}
DEVICE=${DEMO_DEVICE:-$(arg --policy.device)}
TOKENIZER=${DEMO_TOKENIZER:-$(arg --policy.tokenizer.type)}
# bfloat16 autocast on a GPU. On a CPU it is off by default: with AMX, LeRobot's training loop was no
# faster under autocast (results/BENCHMARKS.md), and the settings that learn were measured in float32;
# DEMO_AMP=true turns it on.
AMP=${DEMO_AMP:-auto}
if [ "$AMP" = auto ]; then
  if [ "$DEVICE" != cpu ]; then AMP=true; else AMP=false; fi
fi
EVAL_EPISODES=${DEMO_EVAL_EPISODES:-50}
OUT=${DEMO_OUT:-outputs/demo}
EXTRA_TRAIN_ARGS=${DEMO_TRAIN_ARGS:-}

export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
BIN=.venv/bin
# DEMO_OBS=rgb or rgbd: the policy reads cameras and proprioception only (docs/cameras.md), as on a real
# robot; the env state is still recorded but left out (except a goal no camera shows, which the env names).
OBS=${DEMO_OBS:-state}
case "$OBS" in
  state) ENV_ARGS=(--env.type="$ENV_TYPE" --env.task="$TASK" --env.obs_type=state) ;;
  rgb|rgbd)
    SIZE=${DEMO_CAMERA_SIZE:-64}
    ENV_ARGS=(--env.type="$ENV_TYPE" --env.task="$TASK" --env.obs_type=pixels_agent_pos
              --env.observation_height="$SIZE" --env.observation_width="$SIZE")
    [ "$ENV_TYPE" = maniskill ] && ENV_ARGS+=('--env.camera_names=[base_camera,hand_camera]')
    [ "$OBS" = rgbd ] && ENV_ARGS+=(--env.use_depth=true)
    mapfile -t CAMERA_POLICY_ARGS < <($BIN/python -m lerobot_histat.envs.camera_policy_args --env.type="$ENV_TYPE" \
      --env.task="$TASK")
    TRAIN_ARGS+=("${CAMERA_POLICY_ARGS[@]}" --policy.vision_backbone="${DEMO_VISION_BACKBONE:-plain_conv}") ;;
  *) echo "DEMO_OBS must be state, rgb or rgbd, got '$OBS'" >&2; exit 2 ;;
esac
[ -n "$ROBOT" ] && ENV_ARGS+=(--env.robot="$ROBOT")
NAME="${TASK}${ROBOT:+_$ROBOT}"
[ "$OBS" != state ] && NAME="${NAME}_${OBS}${SIZE}"
DATA="$OUT/data/${NAME}"
REPO_ID="local/demo_${NAME//[^A-Za-z0-9]/_}"
TRAIN_DIR="$OUT/train_${NAME}_${TOKENIZER}"
EVAL_DIR="$OUT/eval_${NAME}_${TOKENIZER}"
mkdir -p "$OUT"
T0=$SECONDS
stage() { echo; echo "=== [$(date +%H:%M:%S)] $* ==="; STAGE_T0=$SECONDS; }
done_stage() { echo "--- $1 took $((SECONDS - STAGE_T0)) s (total $((SECONDS - T0)) s)"; }

stage "1/3 record ${EPISODES} ${ENV_TYPE}:${NAME} demonstrations with the scripted expert -> ${DATA}"
# Resumable: a rerun keeps the episodes already recorded and adds only what is missing.
$BIN/lerobot-histat-record "${ENV_ARGS[@]}" --num_episodes="$EPISODES" --root="$DATA" --repo_id="$REPO_ID" --seed=0
done_stage record

stage "2/3 train icrt_histat (tokenizer=${TOKENIZER}) for ${STEPS} steps, batch ${BATCH}, on ${DEVICE} (bf16 autocast: ${AMP}) -> ${TRAIN_DIR}"
if [ -f "$TRAIN_DIR/checkpoints/last/pretrained_model/model.safetensors" ] && [ -z "${DEMO_RETRAIN:-}" ]; then
  echo "checkpoint exists; skipping training (set DEMO_RETRAIN=1 to train again)"
else
  rm -rf "$TRAIN_DIR"
  # The policy's defaults are the ones that learn (see the README); only the budget is set here.
  # shellcheck disable=SC2086
  $BIN/lerobot-train "${TRAIN_ARGS[@]}" --policy.tokenizer.type="$TOKENIZER" \
    --dataset.repo_id="$REPO_ID" --dataset.root="$DATA" \
    --policy.device="$DEVICE" --policy.use_amp="$AMP" \
    --batch_size="$BATCH" --steps="$STEPS" --save_freq="$SAVE_FREQ" \
    --num_workers="$WORKERS" --output_dir="$TRAIN_DIR" --job_name="demo_${TOKENIZER}" $EXTRA_TRAIN_ARGS \
    2>&1 | tee "$TRAIN_DIR.log"
fi
done_stage train

CKPT="$TRAIN_DIR/checkpoints/last/pretrained_model"
# Test seeds (lerobot_histat/seeds.py): no choice of the demo's defaults was made on them.
EVAL_SEED=$($BIN/python -c "from lerobot_histat.seeds import first_seed; print(first_seed('test'))")
stage "3/3 evaluate ${EVAL_EPISODES} new episodes with lerobot-eval (test seeds from ${EVAL_SEED}) -> ${EVAL_DIR}"
rm -rf "$EVAL_DIR"
$BIN/lerobot-eval --policy.path="$CKPT" "${ENV_ARGS[@]}" \
  --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size=10 --policy.device="$DEVICE" \
  --output_dir="$EVAL_DIR" --seed="$EVAL_SEED"
done_stage eval

$BIN/python - "$EVAL_DIR" "$CKPT" "$((SECONDS - T0))" "$EVAL_SEED" <<'PY'
import json, pathlib, sys

from lerobot_histat.metrics.stats import wilson

eval_dir, ckpt, total, seed = pathlib.Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
info = json.loads((eval_dir / "eval_info.json").read_text())
overall = info.get("overall", info.get("aggregated", {}))
sr = overall.get("pc_success")
n = overall.get("n_episodes")
videos = sorted(str(p) for p in eval_dir.rglob("*.mp4"))
print("\n=== demo finished in %d s (record + train + eval) ===" % total)
if sr is not None and n:
    k = round(sr * n / 100)
    lo, hi = wilson(k, n)
    print(f"success rate : {k}/{n} = {sr:.1f}% on new episodes (test seeds from {seed}; 95% Wilson interval "
          f"{100 * lo:.1f}-{100 * hi:.1f}%)")
else:
    print(f"eval summary : {overall}")
print(f"checkpoint   : {ckpt}")
print(f"eval info    : {eval_dir / 'eval_info.json'}")
print(f"rollout video: {videos[0] if videos else '(none written)'}")
PY

#!/usr/bin/env bash
# `make demo-icl`: in-context imitation where only the prompt says what to do (CubeToZone, ManiSkill3, CPU).
#   1. record expert demonstrations of the 6 training pairs, and prompt demonstrations of all 9 pairs on
#      other seeds (other layouts) -- lerobot-histat-record, on every core
#   2. train icrt_histat (HiST-AT) on the 6 training pairs -- lerobot-train
#   3. lerobot-eval on a held-out pair with a prompt from the prompt dataset (what a user does)
#   4. the table: right prompt / another pair's prompt / open-loop replay, trained vs held-out pairs, on test
#      seeds (benchmarks/icl_table.py); DEMO_ICL_BASELINES=1 also trains and adds the BC-Transformer and oracle
# The split and the seed ranges: lerobot_histat/envs/families/cube_to_zone.json. Knobs: DEMO_ICL_* below.
set -euo pipefail
cd "$(dirname "$0")/.."

EPISODES=${DEMO_ICL_EPISODES:-200}          # per training pair
PROMPT_EPISODES=${DEMO_ICL_PROMPT_EPISODES:-5}  # per pair, all nine, other seeds
# 3000 steps with 16 prompt frames (the family's max_prompt_steps, cube_to_zone.json; evenly spaced over
# the demonstration, first and last kept): 17 min of training here, what fits the demo in 45 minutes.
# Chosen on validation seeds against the first recipe, 5000 steps with 48 (a whole demonstration, 38 min):
# right prompt 50/54 trained and 49/51 held-out pairs (results/icl/prompted_demo_recipe_validation.md); both
# recipes' test-seed tables are in the README.
STEPS=${DEMO_ICL_STEPS:-3000}
BATCH=${DEMO_ICL_BATCH:-16}
EVAL_EPISODES=${DEMO_ICL_EVAL_EPISODES:-50}  # per table cell
SEEDS=${DEMO_ICL_SEEDS:-test}               # test | validation (choose settings on validation)
DEVICE=${DEMO_DEVICE:-cpu}
RECORD_WORKERS=${DEMO_ICL_RECORD_WORKERS:-0}  # 0 = every core
BASELINES=${DEMO_ICL_BASELINES:-0}
# DEMO_ICL_FAMILY=stack_order: the stacking family (three cubes, a tower order; 4 orders trained, 2 held
# out: lerobot_histat/envs/families/stack_order.json), on the general path; its table is per stage
# (benchmarks/icl_stack_table.py).
FAMILY=${DEMO_ICL_FAMILY:-cube_to_zone}
case "$FAMILY" in
  cube_to_zone) FAMILY_CONST=CUBE_TO_ZONE; DEFAULT_POINTER=1; DEFAULT_TOKENS=step; DEFAULT_OUT=outputs/demo_icl ;;
  stack_order) FAMILY_CONST=STACK_ORDER; DEFAULT_POINTER=entity; DEFAULT_TOKENS=entities
               DEFAULT_OUT=outputs/demo_icl_stack_order ;;
  *) echo "DEMO_ICL_FAMILY must be cube_to_zone or stack_order, got '$FAMILY'" >&2; exit 2 ;;
esac
OUT=${DEMO_ICL_OUT:-$DEFAULT_OUT}
EXTRA_TRAIN_ARGS=${DEMO_ICL_TRAIN_ARGS:-}
# POINTER=1 (default): the object pointer over the cubes and the zones, declared for this family (one token
# per step). DEMO_ICL_POINTER=entity: the policy's general path with nothing declared and no task-text loss:
# a set of tokens per step, one per object found from the feature names, each carrying what the prompt did
# with it (--policy.prompt_memory), and a pointer over each kind of alike objects found from the names
# (--policy.entity_pointer; docs/in_context.md, "The general path"), with the family's own options (StackOrder:
# a pick at every step, two per kind: the family's entity_pointer_args). DEMO_ICL_POINTER=0
# DEMO_ICL_TOKENS=entities: the entity tokens alone. DEMO_ICL_POINTER=0 alone: ICRT's plain path.
POINTER=${DEMO_ICL_POINTER:-$DEFAULT_POINTER}
TOKENS=${DEMO_ICL_TOKENS:-$DEFAULT_TOKENS}
case "$POINTER" in
  0|1) ;;
  entity) if [ "${DEMO_ICL_TOKENS:-entities}" != entities ]; then
            echo "DEMO_ICL_POINTER=entity reads entity tokens; drop DEMO_ICL_TOKENS=$DEMO_ICL_TOKENS" >&2; exit 2
          fi
          TOKENS=entities ;;
  *) echo "DEMO_ICL_POINTER must be 1 (declared), entity (found from the names) or 0 (none), got '$POINTER'" >&2
     exit 2 ;;
esac
if [ "$FAMILY" = stack_order ] && [ "$POINTER" = 1 ]; then
  echo "DEMO_ICL_POINTER=1 with DEMO_ICL_FAMILY=stack_order: the pointer picks one cube per group for the whole" \
       "episode, and a tower order uses the cubes in turn; use DEMO_ICL_POINTER=entity (the default for this" \
       "family: it picks at every step) or 0" >&2
  exit 2
fi
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
BIN=.venv/bin
PY=$BIN/python
mkdir -p "$OUT"
T0=$SECONDS
stage() { echo; echo "=== [$(date +%H:%M:%S)] $* ==="; STAGE_T0=$SECONDS; }
done_stage() { echo "--- $1 took $((SECONDS - STAGE_T0)) s (total $((SECONDS - T0)) s)"; }
# The family's split, seeds and options, read in one Python start (each costs about 7 s here: the package
# imports torch and LeRobot). The family's JSON holds them: lerobot_histat/envs/families/cube_to_zone.json.
# AFTER_SUCCESS: steps recorded after the env's success (the expert releases and backs off); the success
# comes as the cube is let go, so without them a demonstration shows the gripper open in its last frame or
# two, and no policy trained on them lets go (0/12 rollouts opened with 0, 2026-12-18).
# POINTER_ARGS: the object pointer over the cubes and the zones; icrt_histat picks from the prompt's frames
# (each member scored by the group's shared network: picked from the decoder state, held-out pairs got the
# named cube but a zone trained with that cube); the baselines have no prompt and pick from the decoder state.
FAMILY_VARS=$(SEEDS="$SEEDS" POINTER="$POINTER" FAMILY="$FAMILY" FAMILY_CONST="$FAMILY_CONST" $PY - <<'PY'
import importlib, os, shlex
F = getattr(importlib.import_module(f"lerobot_histat.envs.families.{os.environ['FAMILY']}"), os.environ["FAMILY_CONST"])

def sh(name, value):
    print(f"{name}={shlex.quote(str(value))}")

def sh_array(name, values):
    print(f"{name}=({' '.join(shlex.quote(v) for v in values)})")

pointer = os.environ["POINTER"] == "1"
sh("TRAIN_TASKS", ",".join(v.task for v in F.train))
sh("HELD_OUT_TASKS", ",".join(v.task for v in F.held_out))
sh("ALL_TASKS", ",".join(F.variants))
sh("N_TRAIN", len(F.train))
sh("N_ALL", len(F.variants))
sh("HELD_OUT", F.held_out[0].task)
sh("HELD_OUT_TEXT", F.held_out[0].description)
sh("TRAIN_SEED", F.seeds["train_demos"])
sh("PROMPT_SEED", F.seeds["prompt_demos"])
sh("EVAL_SEED", F.seeds[os.environ["SEEDS"]] + 50000)
sh("FAMILY_AFTER_SUCCESS", F.after_success_steps)
sh("FAMILY_PROMPT_STEPS", F.max_prompt_steps)
sh_array("POINTER_ARGS", F.policy_args(use_prompt=True) if pointer else [])
sh_array("BASELINE_POINTER_ARGS", F.policy_args(use_prompt=False) if pointer else [])
sh_array("ENTITY_POINTER_ARGS", F.entity_pointer_args)
PY
)
eval "$FAMILY_VARS"
if [ "$POINTER" = entity ]; then  # the baselines read no prompt, so no memory of one: entity tokens alone
  POINTER_ARGS=(--policy.prompt_memory=true --policy.entity_pointer=true "${ENTITY_POINTER_ARGS[@]}")
  BASELINE_POINTER_ARGS=()
  # The general path's measured recipe (docs/in_context.md, "The general path"): 2400 steps x 8 query steps
  # (8 tokens per step on CubeToZone: 16 query steps cost 2.5 s an update here). Its training alone took
  # 61 min on the 2-core CPU machine, so this path does not fit the demo's 45 minutes.
  STEPS=${DEMO_ICL_STEPS:-2400}
  POINTER_ARGS+=(--policy.n_query_steps="${DEMO_ICL_QUERY_STEPS:-8}")
fi
AFTER_SUCCESS=${DEMO_ICL_AFTER_SUCCESS_STEPS:-$FAMILY_AFTER_SUCCESS}
PROMPT_STEPS=${DEMO_ICL_PROMPT_STEPS:-$FAMILY_PROMPT_STEPS}
PROMPT_ARGS=()  # 0: the family has not chosen one, so the policy's default
[ "$PROMPT_STEPS" != 0 ] && PROMPT_ARGS=(--policy.max_prompt_steps="$PROMPT_STEPS")
if [ "$FAMILY" != cube_to_zone ] && [ "$BASELINES" = 1 ]; then
  echo "DEMO_ICL_BASELINES=1 is built for CubeToZone only (its oracle data and table)" >&2; exit 2
fi
echo "training tasks: $TRAIN_TASKS"
echo "held-out tasks: $HELD_OUT_TASKS"

record() {  # record <root> <repo_id> <episodes> <seed> <tasks> [extra args]
  local root=$1 repo=$2 n=$3 seed=$4 tasks=$5; shift 5
  local first=${tasks%%,*} rest=${tasks#*,}
  $BIN/lerobot-histat-record --env.type=maniskill --env.task="$first" --env.obs_type=state "--extra_tasks=[$rest]" \
    --num_episodes="$n" --root="$root" --repo_id="$repo" --seed="$seed" --num_workers="$RECORD_WORKERS" \
    --after_success_steps="$AFTER_SUCCESS" "$@"
}
train() {  # train <out dir> <data root> <repo_id> [extra args]
  local dir=$1 data=$2 repo=$3; shift 3
  if [ -f "$dir/checkpoints/last/pretrained_model/model.safetensors" ] && [ -z "${DEMO_RETRAIN:-}" ]; then
    echo "checkpoint exists in $dir; skipping training (DEMO_RETRAIN=1 trains again)"; return
  fi
  rm -rf "$dir"
  TRAINED_NOW=1  # new weights: the table's cells of the old ones are measured again (step 4)
  # shellcheck disable=SC2086
  $BIN/lerobot-train --policy.type=icrt_histat --policy.tokenizer.type=histat \
    --dataset.repo_id="$repo" --dataset.root="$data" --policy.device="$DEVICE" --policy.push_to_hub=false \
    --wandb.enable=false --batch_size="$BATCH" --steps="$STEPS" --save_freq="$STEPS" --log_freq=100 \
    --num_workers=2 --output_dir="$dir" --job_name=demo_icl "${PROMPT_ARGS[@]}" \
    "$@" $EXTRA_TRAIN_ARGS 2>&1 | tee "$dir.log"
}

stage "1/4 record $EPISODES demos x $N_TRAIN training tasks (seeds from $TRAIN_SEED) + $PROMPT_EPISODES prompt demos x $N_ALL tasks (seeds from $PROMPT_SEED)"
record "$OUT/data/train" local/icl_train "$EPISODES" "$TRAIN_SEED" "$TRAIN_TASKS"
record "$OUT/data/prompts" local/icl_prompts "$PROMPT_EPISODES" "$PROMPT_SEED" "$ALL_TASKS"
if [ "$BASELINES" = 1 ]; then  # the same episodes, with the pair's one-hots in the observation
  $PY benchmarks/icl_oracle_data.py --src "$OUT/data/train" --src_repo_id local/icl_train \
    --dst "$OUT/data/train_oracle" --dst_repo_id local/icl_train_oracle
fi
done_stage record

stage "2/4 train icrt_histat on the $N_TRAIN training tasks, $STEPS steps, batch $BATCH, observation tokens: $TOKENS"
train "$OUT/train_icrt" "$OUT/data/train" local/icl_train --policy.observation_tokens="$TOKENS" "${POINTER_ARGS[@]}"
if [ "$BASELINES" = 1 ]; then
  train "$OUT/train_bc" "$OUT/data/train" local/icl_train --policy.use_prompt=false \
    --policy.observation_tokens="$TOKENS" "${BASELINE_POINTER_ARGS[@]}"
  train "$OUT/train_oracle" "$OUT/data/train_oracle" local/icl_train_oracle --policy.use_prompt=false \
    --policy.observation_tokens="$TOKENS" "${BASELINE_POINTER_ARGS[@]}"
fi
done_stage train

CKPT="$OUT/train_icrt/checkpoints/last/pretrained_model"
stage "3/4 lerobot-eval on the held-out task $HELD_OUT ('$HELD_OUT_TEXT'), prompt from $OUT/data/prompts"
rm -rf "$OUT/eval_held_out"
$BIN/lerobot-eval --policy.path="$CKPT" --env.type=maniskill --env.task="$HELD_OUT" --env.obs_type=state \
  --policy.prompt_dataset_root="$OUT/data/prompts" --policy.prompt_dataset_repo_id=local/icl_prompts \
  --eval.n_episodes=10 --eval.batch_size=10 --policy.device="$DEVICE" --output_dir="$OUT/eval_held_out" \
  --seed="$EVAL_SEED"
done_stage "lerobot-eval"

stage "4/4 the table ($EVAL_EPISODES episodes per cell, $SEEDS seeds)"
TABLE=benchmarks/icl_table.py
[ "$FAMILY" = stack_order ] && TABLE=benchmarks/icl_stack_table.py  # per stage of the tower
# cells measured with weights trained before this run are kept only if nothing was trained now (the table
# refuses a cell file measured with other weights)
[ -n "${TRAINED_NOW:-}" ] && rm -rf "$OUT/table_$SEEDS"
TABLE_ARGS=(--checkpoint "$CKPT" --prompt_root "$OUT/data/prompts" --episodes "$EVAL_EPISODES" --seeds "$SEEDS"
            --work_dir "$OUT/table_$SEEDS" --out "$OUT/table_$SEEDS.json")
if [ "$BASELINES" = 1 ]; then
  TABLE_ARGS+=(--bc_checkpoint "$OUT/train_bc/checkpoints/last/pretrained_model"
               --oracle_checkpoint "$OUT/train_oracle/checkpoints/last/pretrained_model")
fi
$PY "$TABLE" "${TABLE_ARGS[@]}"
done_stage table
echo
echo "=== demo-icl finished in $((SECONDS - T0)) s; checkpoint $CKPT; table $OUT/table_$SEEDS.md ==="

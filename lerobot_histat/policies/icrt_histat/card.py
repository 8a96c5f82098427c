"""What the Hub model card of an ``icrt_histat`` policy says about itself (rendered by
:func:`lerobot_histat.policies.model_card.build_model_card`)."""

from lerobot_histat.policies.model_card import PolicyCardSpec

ICRT_HISTAT_CARD = PolicyCardSpec(
    policy_type="icrt_histat",
    title="ICRT with the {tokenizer} action tokenizer",
    summary=(
        "This is an **ICRT-style in-context imitation-learning policy** (LeRobot policy type `icrt_histat`, from "
        "the `lerobot_policy_icrt_histat` plugin) whose action tokens come from the **`{tokenizer}`** action "
        "tokenizer: {tokenizer_description}.\n\n"
        "The policy is a causal transformer over one interleaved sequence: a *prompt* demonstration of the task "
        "`[o_1, a_1, ..., o_M, a_M]` followed by the current episode (the *query*). The output at each query "
        "observation token predicts a chunk of future actions. At inference the prompt is encoded once into "
        "the key/value cache, then each new observation (and each executed action) is appended step by step, "
        "so the prompt selects which task to do."
    ),
    sections=(
        ("Prompts at inference", (
            "The checkpoint carries its prompt demonstrations (a few per task of the training dataset, in the "
            "pre-processor's `icrt_histat_context` step), so `lerobot-eval --policy.path=...` needs no dataset "
            "on disk. At `reset()` the policy picks one per environment by the task text LeRobot passes with "
            "the observation; `--policy.prompt_task`, `--policy.prompt_episode` and `--policy.prompt_sampling` "
            "override the choice. Demonstrations the checkpoint never saw (e.g. of a new task) come from any local "
            "LeRobotDataset with the same features: `lerobot-eval --policy.path=... "
            "--policy.prompt_dataset_root=<folder>`, or `policy.use_prompts(<folder>)` in Python."
        )),
    ),
    architecture_fields=(
        "d_model", "n_layers", "n_heads", "dropout", "max_seq_len", "chunk_size", "n_action_steps",
        "n_query_steps", "max_prompt_steps", "queries_per_prompt", "prompt_subsample", "use_prompt",
        "detach_action_tokens", "temporal_ensemble_coeff", "vision_backbone",
    ),
    python_class=("lerobot_histat.policies.icrt_histat", "ICRTHistatPolicy"),
    tags=("icrt", "in-context-learning"),
    citation=(
        "HiST-AT: *A Hierarchical Spatiotemporal Action Tokenizer for In-Context Imitation Learning in "
        "Robotics*. ICRT: Fu et al., *In-Context Imitation Learning via Next-Token Prediction*, 2024."
    ),
)

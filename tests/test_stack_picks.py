"""benchmarks/icl_stack_picks.py without a simulator or a trained checkpoint: the roles of the cubes per stage, the
summary's counts, the refusal of a checkpoint without a per-step pointer, and the picks the hook reads."""

from __future__ import annotations

import pytest
import torch

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
from benchmarks import icl_stack_picks as sp
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_histat.datasets.synthetic import write_synthetic_dataset
from lerobot_histat.envs.families.stack_order import STACK_ORDER
from lerobot_histat.metrics.stage_following import StageOutcome
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig
from lerobot_histat.policies.icrt_histat.rollout import interleave
from lerobot_histat.tokenizers.base import TokenizerConfig

MEMBERS = list(STACK_ORDER.cubes)  # red, green, blue


@pytest.mark.parametrize("order, stage, want", [
    (("red", "green", "blue"), 0, ("green", "red")),
    (("red", "green", "blue"), 1, ("blue", "green")),
    (("blue", "red", "green"), 0, ("red", "blue")),
    (("blue", "red", "green"), 1, ("green", "red")),
    (("green", "blue", "red"), 0, ("blue", "green")),
    (("green", "blue", "red"), 1, ("red", "blue")),
])
def test_the_cube_to_move_and_to_stand_on_per_stage(order, stage, want):
    assert sp.roles(STACK_ORDER.variant(*order).task, stage) == want


def test_each_step_is_scored_by_the_stage_its_observation_shows():
    """The pick at step t was made from the scene after step t-1: the stages shift by one step."""
    task = STACK_ORDER.variant("red", "green", "blue").task
    outcome = StageOutcome(seed=3, env_task=task, prompt_task=task, max_stages=2, stage_first_steps=[2, 4],
                           stages_at_end=2, steps_run=4, stages_per_step="0112")
    calls = [([torch.tensor([t % 3, 0]), torch.tensor([1, 1])],
              [torch.eye(3)[[t % 3, 0]], torch.eye(3)[[1, 1]]]) for t in range(6)]  # 2 envs, 6 steps run
    ep = sp.episode_picks(outcome, calls, 0, [0, 1], MEMBERS)
    assert [s["stage"] for s in ep.steps] == [0, 0, 1, 1]
    assert [s["picks"] for s in ep.steps] == [["red", "green"], ["green", "green"], ["blue", "green"],
                                              ["red", "green"]]
    assert ep.steps[2]["weights"] == [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]


def _step(stage, picks, weights=None):
    return {"stage": stage, "picks": picks, "weights": weights or [[1 / 3] * 3] * len(picks)}


def test_summary_counts_per_head_and_stage():
    rgb = STACK_ORDER.variant("red", "green", "blue").task  # stage 0: green on red; stage 1: blue on green
    brg = STACK_ORDER.variant("blue", "red", "green").task  # stage 0: red on blue; stage 1: green on red
    w = [[0.1, 0.7, 0.2], [0.6, 0.3, 0.1]]  # head 0 leans to green, head 1 to red
    episodes = [
        sp.PickEpisode(1, rgb, rgb, [_step(0, ["green", "red"], w), _step(0, ["green", "blue"], w),
                                     _step(1, ["blue", "green"], w), _step(1, ["blue", "green"], w),
                                     _step(1, ["red", "green"], w)]),
        sp.PickEpisode(2, brg, brg, [_step(0, ["red", "blue"]), _step(0, ["green", "blue"])]),  # stage 0 only
    ]
    s = sp.summarise(episodes, MEMBERS, 2)
    assert (s["episodes"], s["steps"]) == (2, 7)
    h0, h1 = s["head_0"], s["head_1"]
    assert h0["stage_0"]["steps"] == 4 and h0["stage_1"]["steps"] == 3
    # head 0 at stage 0: green (rgb's to move) twice, red (brg's to move) once, green (brg's: neither) once
    assert (h0["stage_0"]["move"]["k"], h0["stage_0"]["move"]["n"]) == (3, 4)
    assert h0["stage_0"]["stand"]["k"] == 0
    assert h0["stage_1"]["move"]["k"] == 2 and h0["stage_1"]["stand"]["k"] == 0
    # head 1: the cube to stand on (red, then blue twice for brg's blue) at stage 0; green = rgb's at stage 1
    assert h1["stage_0"]["stand"]["k"] == 3 and h1["stage_0"]["move"]["k"] == 0
    assert h1["stage_1"]["stand"]["k"] == 3 and h1["stage_1"]["move"]["k"] == 0
    lo, hi = h1["stage_1"]["stand"]["ci95"]
    assert h1["stage_1"]["stand"]["rate"] == 1.0 and 0.3 < lo < 0.5 and hi == pytest.approx(1.0)
    # mean weights: rgb's steps carry w, brg's the uniform 1/3
    assert h0["stage_0"]["move_weight"] == pytest.approx((0.7 + 0.7 + 1 / 3 + 1 / 3) / 4)
    assert h1["stage_1"]["stand_weight"] == pytest.approx(0.3)  # green, rgb's stage 1, head 1
    # only the first episode has both stages; head 0's pick moves with the stage (green -> blue), head 1's too
    # (red/blue tie at stage 0: the first seen, red -> green)
    assert (h0["changes_with_stage"]["k"], h0["changes_with_stage"]["n"]) == (1, 1)
    assert (h1["changes_with_stage"]["k"], h1["changes_with_stage"]["n"]) == (1, 1)
    steady = [sp.PickEpisode(1, rgb, rgb, [_step(0, ["red", "red"]), _step(1, ["red", "red"])])]
    assert sp.summarise(steady, MEMBERS, 2)["head_0"]["changes_with_stage"]["k"] == 0
    table = sp.markdown({"trained": s, "held_out": s}, 2)
    assert "| trained | 0 | 0 (middle on bottom) | 4 | 3/4 = 75%" in table


@pytest.mark.parametrize("options", [{}, {"entity_pointer": True}])
def test_a_checkpoint_without_a_per_step_entity_pointer_is_refused(options):
    cfg = ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, **options)
    with pytest.raises(SystemExit, match="no per-step entity pointer.*icl_picks.py"):
        sp.check_per_step(cfg)
    sp.check_per_step(ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, entity_pointer=True,
                                       entity_pointer_per_step=True))  # accepted


# -- the hook on a tiny policy (the synthetic dataset of tests/test_entity_tokens.py) -------------------------
@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("picks") / "s", "local/picks", n_tasks=2,
                                   episodes_per_task=2, episode_len=10, state_dim=4, action_dim=3, camera=None,
                                   env_state_dim=6, seed=7)


def test_the_hook_reads_each_steps_pick_of_the_latest_pointer_call(ds):
    cfg = ICRTHistatConfig(device="cpu", n_query_steps=8, chunk_size=2, n_action_steps=2, max_prompt_steps=4,
                           d_model=16, n_layers=1, n_heads=2, state_hidden_dim=16, action_proj_hidden_dim=16,
                           head_hidden_dim=16, temporal_ensemble_coeff=None, observation_tokens="entities",
                           tokenizer=TokenizerConfig.get_choice_class("mlp")(), prompt_memory=True,
                           entity_pointer=True, entity_pointer_per_step=True, entity_pointer_heads=2)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    with pytest.raises(SystemExit, match="none of them StackOrder's cubes"):  # the synthetic names e0..e5
        sp.cube_picks(policy)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    frames = LeRobotDataset(ds.repo_id, root=ds.root)
    policy.config.prompt_task = frames[0]["task"]
    policy.use_prompts(ds.root, repo_id=ds.repo_id, episodes=[0], preprocessor=pre)
    policy.eval()
    T, starts = 6, (0, 20)  # two envs: episodes 0 and 2
    obs = [pre({k: torch.stack([frames[s + t][k] for s in starts]) for k in frames[0] if k.startswith("observation.")}
               | {"task": [frames[s]["task"] for s in starts]}) for t in range(T)]
    policy.reset()
    with sp.PickRecorder(policy) as rec:
        actions = torch.stack([policy.select_action(o) for o in obs], dim=1)  # (B, T, A)
    assert "select_action" not in vars(policy) and not policy.inference_model.pointer._forward_pre_hooks
    assert len(rec.steps) == T
    # directly: the decoder state at every step from the prompt and the steps so far, then the pointer's logits
    m = policy.model
    assert m is policy.inference_model  # no EMA
    with torch.no_grad():
        p_x, p_valid, readout = policy.prompts.tokens(m, obs[0], len(starts), "cpu")
        window = {k: torch.stack([o[k] for o in obs], dim=1) for k in m.obs_encoder.keys}
        picks_at = []
        for t in range(T):
            o_tok = m.observation_tokens({k: v[:, :t + 1] for k, v in window.items()}, memory=readout.memory)
            query = o_tok[:, -1]
            if t:
                a_tok, _ = m.action_tokens(m.with_history(actions[:, :t]), t, with_losses=False)
                query = torch.cat([interleave(o_tok[:, :-1], a_tok), query], dim=1)
            h = m(query, torch.ones(query.shape[:2], dtype=torch.bool), p_x, p_valid)[:, -1]
            picks_at.append([lg.argmax(-1) for lg in m.step_pointer_logits(h, readout)])
    for t in range(T):
        chunk_step = t - t % cfg.n_action_steps  # the step of the latest pointer call
        got, weights = rec.steps[t]
        assert len(got) == 2
        for p in range(2):
            assert torch.equal(got[p], picks_at[chunk_step][p]), (t, p)
            assert torch.equal(weights[p].argmax(-1), got[p]) and torch.allclose(weights[p].sum(-1), torch.ones(2))
    # the picks are not constant (else the comparison above would say little)
    assert len({tuple(int(x) for x in picks_at[t][p]) for t in range(T) for p in range(2)}) > 1

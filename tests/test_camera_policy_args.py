"""What a camera-only policy of a task must keep: a goal that no camera shows (no simulator imported)."""

from __future__ import annotations

import pytest

from lerobot_histat.envs.camera_policy_args import camera_policy_args, main


def test_pickcube_keeps_its_hidden_goal_and_the_others_keep_nothing(capsys):
    assert camera_policy_args("maniskill", "PickCube-v1") == ["--policy.use_env_state=false",
                                                              "--policy.env_state_kept=[goal_pos]"]
    assert camera_policy_args("maniskill", "PushCube-v1") == ["--policy.use_env_state=false"]
    assert camera_policy_args("robosuite", "Lift") == ["--policy.use_env_state=false"]
    main(["--env.type=maniskill", "--env.task=PickCube-v1"])  # what examples/demo.sh reads, one per line
    assert capsys.readouterr().out.split() == camera_policy_args("maniskill", "PickCube-v1")


@pytest.mark.parametrize("env_type, task, match", [("maniskill", "PickCube-v9", "unknown ManiSkill task"),
                                                   ("gym", "PickCube-v1", "maniskill or robosuite")])
def test_bad_input_is_refused_by_name(env_type, task, match):
    with pytest.raises(SystemExit, match=match):
        camera_policy_args(env_type, task)

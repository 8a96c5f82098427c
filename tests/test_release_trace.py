"""The release measures of benchmarks/icl_release_trace.py, on hand-made traces."""

from __future__ import annotations

from benchmarks.icl_release_trace import OPEN_FINGERS, around_stage_1


def _rows(commands, fingers, mover_grasped, tcp=None):
    tcp = tcp or [[0.0, 0.0, 0.08]] * len(commands)
    return [{"gripper": c, "fingers": f, "grasped": [False, g, False], "tcp": p}
            for c, f, g, p in zip(commands, fingers, mover_grasped, tcp, strict=True)]


def test_a_release_part_way_then_a_regrasp():
    # closed while placing, +0.3 at the release (fingers barely open), closed again on the cube
    commands = [-1.0] * 5 + [0.3, 0.2] + [-0.5] * 13
    fingers = [0.04] * 5 + [0.045, 0.05] + [0.04] * 13
    grasped = [True] * 5 + [False, False] + [True] * 13
    stages = "00000" + "11" + "0" * 13
    r = around_stage_1(_rows(commands, fingers, grasped), stages, mover=1)
    assert r["first_step"] == 6 and r["max_release_command"] == 0.3
    assert not r["opened_fully"] and r["regrasped"] and r["lost_within_20"] and not r["standing_at_end"]


def test_a_clean_release_that_stays():
    commands = [-1.0] * 5 + [1.0] * 15
    fingers = [0.04] * 5 + [OPEN_FINGERS + 0.01] * 15
    stages = "00000" + "1" * 15
    r = around_stage_1(_rows(commands, fingers, [True] * 5 + [False] * 15), stages, mover=1)
    assert r["max_release_command"] == 1.0 and r["opened_fully"] and not r["regrasped"]
    assert not r["lost_within_20"] and r["standing_at_end"]
    assert around_stage_1(_rows(commands, fingers, [False] * 20), "0" * 20, mover=1) is None


def test_a_cube_dragged_off_sideways():
    # released fully, then the TCP travels in the plane at about the same height and the cube is lost
    commands = [-1.0] * 5 + [1.0] * 15
    fingers = [0.04] * 5 + [OPEN_FINGERS + 0.01] * 15
    tcp = [[0.0, 0.0, 0.08]] * 8 + [[0.01 * k, 0.0, 0.081] for k in range(1, 13)]
    stages = "00000" + "1" * 7 + "0" * 8
    r = around_stage_1(_rows(commands, fingers, [True] * 5 + [False] * 15, tcp), stages, mover=1)
    assert r["lost_after_steps"] == 7
    assert r["tcp_rise_before_loss"] == 0.001 and r["tcp_travel_before_loss"] == 0.05

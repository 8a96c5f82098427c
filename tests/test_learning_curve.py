"""benchmarks/learning_curve.py: a cached evaluation is reused only for the same command on the same weights."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

from benchmarks import learning_curve as lc


def test_eval_cache_is_keyed_by_the_weights(tmp_path, monkeypatch):
    ckpt, out = tmp_path / "checkpoints" / "000500" / "pretrained_model", tmp_path / "eval_000500"
    ckpt.mkdir(parents=True)
    runs = []

    def fake_eval(cmd, **kwargs):  # stands in for lerobot-eval: succeeds in 10 + (number of runs) episodes
        out_dir = Path(next(c for c in cmd if c.startswith("--output_dir=")).split("=", 1)[1])
        out_dir.mkdir(parents=True, exist_ok=True)
        runs.append(cmd)
        (out_dir / "eval_info.json").write_text(json.dumps({"overall": {"pc_success": 2 * (10 + len(runs)),
                                                                        "n_episodes": 50}}))

    monkeypatch.setattr(lc.subprocess, "run", fake_eval)
    a = SimpleNamespace(env_type="maniskill", task="PickCube-v1", robot=None, episodes=50, seed=100000)
    (ckpt / "model.safetensors").write_bytes(b"weights of the first run")
    assert lc.success(ckpt, a, out)["successes"] == 11
    assert lc.success(ckpt, a, out)["successes"] == 11 and len(runs) == 1  # same weights: reused
    # A retrained run writes other weights to the same checkpoint path: evaluated again, not reused.
    (ckpt / "model.safetensors").write_bytes(b"weights of the second run")
    assert lc.success(ckpt, a, out)["successes"] == 12 and len(runs) == 2

"""``--policy.push_to_hub=true``: the Hub repository lerobot-train would publish, tested offline.

LeRobot's end of training calls ``policy.push_model_to_hub(cfg, ...)`` (create_repo, save weights +
config + train config + README.md into a temp dir, ``HfApi.upload_folder``) and then
``preprocessor.push_to_hub(repo_id)`` / ``postprocessor.push_to_hub(repo_id)`` (HubMixin: create_repo +
upload_folder). We run LeRobot's real ``train()`` in this process with ``HfApi.create_repo`` and
``HfApi.upload_folder`` replaced by recorders that copy each uploaded folder (with the same
allow/ignore filters the Hub applies) into one local "repository", and with sockets blocked so any
other network call fails loudly. Then the repository must be complete, its card must say what the
policy is, which tokenizer and which dataset, and it must load with from_pretrained.
"""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import pytest
import torch
import yaml

from _integration_common import DATASET_KW, cli_args, train_in_process

REPO_ID = "histat-tests/icrt_histat_card"
TRAIN_REPO = "local/it_hub"


class _HubRecorder:
    """Stands in for the Hub: collects every upload_folder call into ``root/<repo_id>``."""

    def __init__(self, root: Path):
        self.root = root
        self.created: list[str] = []
        self.uploads: list[dict] = []

    def create_repo(self, api_self, repo_id: str, *args, **kwargs):
        from huggingface_hub import RepoUrl

        self.created.append(repo_id)
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, api_self, *, repo_id: str, folder_path, allow_patterns=None, ignore_patterns=None,
                      commit_message=None, **kwargs):
        from huggingface_hub import CommitInfo
        from huggingface_hub.utils import filter_repo_objects

        folder = Path(folder_path)
        rel = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()]
        kept = list(filter_repo_objects(rel, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns))
        dest = self.root / repo_id
        for name in kept:  # copy now: the caller's TemporaryDirectory disappears right after
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(folder / name, dest / name)
        self.uploads.append({"repo_id": repo_id, "files": sorted(kept), "message": commit_message})
        return CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/0",
                          commit_message=commit_message or "", commit_description="", oid="0")


@pytest.fixture()
def offline_hub(tmp_path, monkeypatch):
    from huggingface_hub import HfApi

    rec = _HubRecorder(tmp_path / "hub")
    monkeypatch.setattr(HfApi, "create_repo", lambda self, *a, **k: rec.create_repo(self, *a, **k))
    monkeypatch.setattr(HfApi, "upload_folder", lambda self, *a, **k: rec.upload_folder(self, *a, **k))

    def _no_network(*args, **kwargs):
        raise OSError("network access attempted during the offline Hub test (socket.connect is blocked)")

    monkeypatch.setattr(socket.socket, "connect", _no_network)
    return rec


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("hub_data") / "ds"
    # State only: the camera path is covered by test_lerobot_train_e2e.py; here it would only add
    # ResNet time.
    write_synthetic_dataset(root, TRAIN_REPO, **dict(DATASET_KW, camera=None), seed=0)
    return root


def test_push_to_hub_writes_complete_repo_with_model_card(tmp_path, dataset_root, offline_hub):
    out = tmp_path / "train_out"
    args = cli_args(dataset_root, TRAIN_REPO, out, "histat",
                    **{"policy.push_to_hub": "true", "policy.repo_id": REPO_ID})
    train_in_process(args)

    # One model upload (weights, configs, card) and one per processor, all to our repo.
    assert {u["repo_id"] for u in offline_hub.uploads} == {REPO_ID}, offline_hub.uploads
    assert len(offline_hub.uploads) == 3, offline_hub.uploads
    repo = offline_hub.root / REPO_ID
    files = {p.name for p in repo.iterdir()}
    for name in ("config.json", "model.safetensors", "train_config.json", "README.md",
                 "policy_preprocessor.json", "policy_postprocessor.json"):
        assert name in files, f"{name} missing from the uploaded repository: {sorted(files)}"
    # Processor state (normalisation stats) travels too: every file a processor json names is there.
    for proc in ("policy_preprocessor.json", "policy_postprocessor.json"):
        for step in json.loads((repo / proc).read_text())["steps"]:
            if step.get("state_file"):
                assert step["state_file"] in files, f"{proc} names {step['state_file']}, not uploaded"

    # --- the card -----------------------------------------------------------------------------
    card = (repo / "README.md").read_text()
    assert card.startswith("---\n")
    header = yaml.safe_load(card.split("---\n")[1])
    assert header["library_name"] == "lerobot"
    assert header["pipeline_tag"] == "robotics"
    assert TRAIN_REPO in header["datasets"]
    assert {"icrt_histat", "tokenizer-histat"} <= set(header["tags"]), header["tags"]
    body = card.split("---\n", 2)[2]
    assert "in-context imitation-learning policy" in body  # what the policy is
    assert "HiST-AT" in body and "`histat`" in body  # which tokenizer
    assert f"`{TRAIN_REPO}`" in body  # which dataset
    n_eps = DATASET_KW["n_tasks"] * DATASET_KW["episodes_per_task"]
    assert f"**Episodes:** {n_eps}" in body
    assert "reach goal 0" in body  # the task list
    assert "| Training steps | 3 |" in body
    assert REPO_ID in body  # usage snippet points at this repository

    # --- the repository loads like a Hub download ---------------------------------------------
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy

    policy = ICRTHistatPolicy.from_pretrained(repo, strict=True)
    assert policy.config.tokenizer.type == "histat"
    assert policy.config.repo_id == REPO_ID
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(repo))
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    local = ICRTHistatPolicy.from_pretrained(ckpt, strict=True)
    for (k, a), (k2, b) in zip(sorted(policy.state_dict().items()), sorted(local.state_dict().items())):
        assert k == k2 and torch.equal(a, b), f"uploaded weights differ from the checkpoint at {k}"


@pytest.mark.parametrize("tok", ["histat", "lipvq", "vq", "lfq", "fast", "bin", "mlp"])
def test_model_card_names_each_tokenizer(tok):
    """build_model_card on a real config of each tokenizer type, no training and no network."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_policy_config

    from lerobot_histat.policies.icrt_histat.card import ICRT_HISTAT_CARD
    from lerobot_histat.policies.model_card import TOKENIZER_DESCRIPTIONS, build_model_card

    import lerobot_policy_icrt_histat  # noqa: F401  (registers the config choices)
    from lerobot_histat.tokenizers import TokenizerConfig

    cfg = make_policy_config("icrt_histat")
    cfg.tokenizer = TokenizerConfig.get_choice_class(tok)()
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    card = str(build_model_card(cfg, "someone/some_dataset", ICRT_HISTAT_CARD))
    assert f"tokenizer-{tok}" in card
    assert f"**`{tok}`** action tokenizer: {TOKENIZER_DESCRIPTIONS[tok]}" in card
    assert "`someone/some_dataset`" in card
    assert "| `observation.state` | input | STATE | `(8,)` |" in card
    assert "| `action` | output | ACTION | `(7,)` |" in card

"""Loading a checkpoint offline from local directories, and refusing what does not fit."""

import dataclasses
import json
import shutil
import subprocess
import sys

import pytest

from app.config import FeatureMapping, StateComponent
from app.policy.loading import PolicyLoadError, load_policy
from tests.cli import run_cli


def test_from_pretrained_of_saved_tiny_checkpoint_works_offline(tiny_policy_cfg, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    loaded = load_policy(tiny_policy_cfg)
    assert type(loaded.policy).__name__ == "PI05Policy"
    assert loaded.architecture is not None
    # the randomised time conditioning survived the save/load round trip
    norm = loaded.policy.model.paligemma_with_expert.gemma_expert.model.norm
    assert norm.dense.weight.abs().sum() > 0


def copy_ckpt(tiny_dir, tmp_path):
    target = tmp_path / "ckpt"
    shutil.copytree(tiny_dir, target)
    return target


def test_mismatched_feature_mapping_is_refused(tiny_policy_cfg):
    features = tiny_policy_cfg.features
    wrong_images = dataclasses.replace(tiny_policy_cfg, features=dataclasses.replace(features, images={"top": "front"}))
    with pytest.raises(PolicyLoadError, match=r"checkpoint images are \['front', 'wrist'\]"):
        load_policy(wrong_images)
    wrong_state = dataclasses.replace(
        tiny_policy_cfg,
        features=dataclasses.replace(features, state=(StateComponent("joint_positions", 6, "rad"),)),
    )
    with pytest.raises(PolicyLoadError, match="observation.state has dimension 7, config .* adds up to 6"):
        load_policy(wrong_state)
    wrong_action = dataclasses.replace(tiny_policy_cfg, features=dataclasses.replace(features, action_dim=6))
    with pytest.raises(PolicyLoadError, match="action has dimension 7"):
        load_policy(wrong_action)
    assert isinstance(features, FeatureMapping)


@pytest.mark.parametrize("missing", ["model.safetensors", "config.json", "policy_preprocessor.json"])
def test_missing_file_is_named(tiny_dir, tiny_policy_cfg, tmp_path, missing):
    ckpt = copy_ckpt(tiny_dir, tmp_path)
    (ckpt / missing).unlink()
    cfg = dataclasses.replace(tiny_policy_cfg, checkpoint_dir=str(ckpt))
    with pytest.raises(PolicyLoadError, match=f"{ckpt / missing}: missing"):
        load_policy(cfg)


def test_missing_dirs_and_incompatible_checkpoint(tiny_dir, tiny_policy_cfg, tmp_path):
    with pytest.raises(PolicyLoadError, match="checkpoint directory not found"):
        load_policy(dataclasses.replace(tiny_policy_cfg, checkpoint_dir=str(tmp_path / "none")))
    with pytest.raises(PolicyLoadError, match="tokenizer directory not found"):
        load_policy(dataclasses.replace(tiny_policy_cfg, tokenizer_dir=str(tmp_path / "none")))
    ckpt = copy_ckpt(tiny_dir, tmp_path)
    raw = json.loads((ckpt / "config.json").read_text())
    raw["type"] = "act"
    (ckpt / "config.json").write_text(json.dumps(raw))
    with pytest.raises(PolicyLoadError, match="policy type is 'act', expected 'pi05'"):
        load_policy(dataclasses.replace(tiny_policy_cfg, checkpoint_dir=str(ckpt)))
    ckpt2 = tmp_path / "ckpt2"
    shutil.copytree(tiny_dir, ckpt2)
    (ckpt2 / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(Exception) as exc:
        load_policy(dataclasses.replace(tiny_policy_cfg, checkpoint_dir=str(ckpt2)))
    assert isinstance(exc.value, PolicyLoadError)


def test_cli_make_tiny_policy_and_bench(tmp_path):
    out = tmp_path / "tiny"
    made = run_cli("make-tiny-policy", out)  # in-process, as the bench below: no second PyTorch import
    assert made.returncode == 0, made.stderr
    assert (out / "model.safetensors").exists() and (out / "tokenizer").is_dir()
    run = [sys.executable, "-m", "app.cli"]  # the refusal comes before PyTorch is imported: a real process is cheap
    again = subprocess.run([*run, "make-tiny-policy", str(out)], capture_output=True, text=True, timeout=120)
    assert again.returncode != 0 and "--force" in again.stderr and "Traceback" not in again.stderr
    bench = run_cli("bench", "inference", "--repeats", "2", "--json", "--checkpoint", out, "--tokenizer",
                    out / "tokenizer")  # in-process: the same command, without a second PyTorch import
    assert bench.returncode == 0, bench.stderr
    result = json.loads(bench.stdout)
    assert [r["mode"].split()[0] for r in result["modes"]] == ["vanilla", "vanilla", "uad"]
    # the hook counts N expert passes for vanilla N and for UAD (no extra model calls), 1 for N=1
    assert [r["expert_passes"] for r in result["modes"]] == [10, 1, 10]
    assert all(r["expert_passes_as_expected"] for r in result["modes"]) and result["interleaved"]
    assert result["modes"][0]["step_overhead_ms"] == 0 and result["modes"][0]["step_ratio"] == 1
    missing = run_cli("bench", "inference", "--checkpoint", tmp_path / "nope")
    assert missing.returncode != 0 and missing.stderr.startswith("error: ") and "Traceback" not in missing.stderr

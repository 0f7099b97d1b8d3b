"""The paper's Cosmos Policy workflow rehearsed end to end at tiny size: the exact commands of docs/cosmos.md, in
order, with only sizes (and paths) changed.

    scvc convert cosmos-policy RELEASE/model.pt --out models/cosmos_policy_libero   (a tiny DiT in the released layout)
    scvc embed --encoder T5 --instructions configs/cosmos/libero_instructions.txt --out text/libero_t5.safetensors
    scvc render --config configs/cosmos/render_libero.yaml --latents configs/cosmos/policy_libero.yaml
    scvc fit --config configs/method.yaml --config configs/cosmos/policy_libero.yaml \\
        --config configs/cosmos/policy_libero_reference.yaml
    scvc fit ... --config configs/cosmos/policy_libero_arm.yaml                   (the method arm, from the reference)
    scvc eval --config configs/cosmos/eval_liberoplus.yaml --ckpt ARM --tasks <an official camera task>
    and the released checkpoint's own audit: write_policy_checkpoint, then scvc eval ... --mask wrist

What is changed, and only that: the released DiT (width 24, 2 blocks), the T5 encoder (width 16, 16 tokens), the
Wan VAE (random, tiny), the demonstrations (two demos of one LIBERO task written by the benchmark's environment in
the LIBERO-Cosmos-Policy layout), the image sizes (48 px renders to 32 px), steps, batch sizes, episodes; CPU
instead of 8 GPUs (so no FSDP strategy), and every path under tmp_path. :func:`tiny_variant` refuses any key the
shipped config does not have, so the rehearsal runs the shipped configs' keys.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from scvc_testing import require_extra

pytestmark = [pytest.mark.sim, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[3]
TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"  # libero_object
CAMERA_TASK = f"{TASK}_view_0_0_100_2_350_initstate_0"  # an official camera task of that base task
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
SOURCE, SIZE = 48, 32  # render and model image sizes (the release: 256 and 224)
T5_WIDTH, T5_TOKENS = 16, 24  # the release: 1024 and 512


def tiny_variant(path: Path, changes: dict[str, Any]) -> dict:
    """The YAML at ``path`` with the dotted ``changes`` applied; each must name a key the file has."""
    config = yaml.safe_load(path.read_text())
    out = copy.deepcopy(config)
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        node = out
        for key in parents:
            node = node[key]
        assert last in node, f"{path.name} has no key {dotted}: the rehearsal may change values, not add keys"
        node[last] = value
    return out


def write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def released_statistics_file(demo_file: Path, out: Path) -> Path:
    """libero_dataset_statistics.json of the demos, with the release's fields (calculate_dataset_statistics)."""
    import h5py

    with h5py.File(demo_file, "r") as f:
        actions = np.concatenate([f[f"data/{d}/actions"][()] for d in f["data"]])
        proprio = np.concatenate([f[f"data/{d}/robot_states"][()] for d in f["data"]])
    stats = {}
    for name, values in (("actions", actions), ("proprio", proprio)):
        for stat, fn in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std),
                         ("median", np.median)):
            stats[f"{name}_{stat}"] = fn(values, axis=0).tolist()
    out.write_text(json.dumps(stats, indent=4))
    return out


def test_the_papers_workflow_runs_at_tiny_size(liberoplus_paths, tmp_path):
    require_extra("diffusers", "cosmos")
    require_extra("transformers", "cosmos")
    from cosmos_release_fixtures import released_net_state, write_released_checkpoint, write_tiny_t5
    from liberoplus_testing import write_cosmos_policy_demo_file

    from scvc_lightning.cli import main
    from scvc_lightning.data.shards import load_index
    from scvc_lightning.evaluation.records import read_records
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env
    from scvc_lightning.text.cache import EmbeddingCache

    # ---- the released files, tiny: the DiT, the statistics, and the LIBERO-Cosmos-Policy demonstrations ------------
    release = tmp_path / "Cosmos-Policy-LIBERO-Predict2-2B"
    write_released_checkpoint(release / "model.pt", released_net_state(channels=16, text_dim=T5_WIDTH, seed=1))
    demos = tmp_path / "LIBERO-Cosmos-Policy" / "success_only" / "libero_object_no_noops" / f"{TASK}_demo.hdf5"
    demos.parent.mkdir(parents=True)
    env = make_liberoplus_env(TASK, image_size=SOURCE)
    try:
        write_cosmos_policy_demo_file(demos, env, num_demos=2, num_steps=24)
    finally:
        env.close()
    stats = released_statistics_file(demos, release / "libero_dataset_statistics.json")
    instructions = REPO / "configs" / "cosmos" / "libero_instructions.txt"  # the 40 LIBERO instructions
    t5 = write_tiny_t5(tmp_path / "t5-11b", instructions.read_text().split(), d_model=T5_WIDTH)

    # ---- 1. convert, 2. embed -----------------------------------------------------------------------------------------
    model_dir = tmp_path / "models" / "cosmos_policy_libero"
    assert main(["convert", "cosmos-policy", str(release / "model.pt"), "--out", str(model_dir)]) == 0
    cache_path = tmp_path / "text" / "libero_t5.safetensors"
    assert main(["embed", "--encoder", str(t5), "--instructions", str(instructions),
                 "--max-length", str(T5_TOKENS), "--out", str(cache_path)]) == 0
    cache = EmbeddingCache.load(cache_path)
    assert len(cache) == 40 and INSTRUCTION in cache and cache.width == T5_WIDTH

    # ---- 3. pairs from the LIBERO-Cosmos-Policy file, with latents ----------------------------------------------------
    render = write(tmp_path / "render.yaml", tiny_variant(REPO / "configs/cosmos/render_libero.yaml", {
        "libero_demos": [str(demos.parent.parent / "*" / "*_demo.hdf5")], "output_dir": str(tmp_path / "pairs"),
        "work_dir": str(tmp_path / "pairs_work"), "render.image_size": SIZE, "render.source_size": SOURCE,
        "episodes.num_train": 1, "episodes.num_heldout": 1, "pairs.per_episode": 4, "pairs.episodes_per_shard": 1}))
    cfg = yaml.safe_load((REPO / "configs/cosmos/policy_libero.yaml").read_text())
    policy = write(tmp_path / "policy_libero.yaml", tiny_variant(REPO / "configs/cosmos/policy_libero.yaml", {
        "trainer.accelerator": "cpu", "trainer.devices": 1, "trainer.max_steps": 2, "trainer.accumulate_grad_batches": 2,
        "trainer.strategy": "auto", "trainer.limit_val_batches": 1,
        "trainer.logger": [{**cfg["trainer"]["logger"][0], "init_args": {
            **cfg["trainer"]["logger"][0]["init_args"], "save_dir": str(tmp_path / "runs")}}],
        "model.codec.init_args": {"seed": 0},  # the tiny random Wan VAE instead of Predict2's
        "model.denoiser.init_args.pretrained": str(model_dir),
        "data.shards": str(tmp_path / "pairs"), "data.batch_size": 2, "data.heldout_batch_size": 2,
        "data.num_workers": 0, "data.shuffle_buffer": 0, "data.text_cache": str(cache_path),
        "data.normalization": str(stats)}))
    assert main(["render", "--config", str(render), "--no-progress", "--latents", str(policy)]) == 0
    index = load_index(tmp_path / "pairs")
    assert index.num_samples("train") == 4 and index.num_samples("heldout") == 4

    # ---- 4. the scene-only reference, 5. an arm from it ------------------------------------------------------------------
    reference = write(tmp_path / "reference.yaml", tiny_variant(REPO / "configs/cosmos/policy_libero_reference.yaml", {
        "trainer.logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                            "init_args": {"save_dir": str(tmp_path / "runs"), "name": "cosmos_libero_reference"}}]}))
    root = ["--trainer.default_root_dir", str(tmp_path / "runs")]
    fit = ["fit", "--config", str(REPO / "configs/method.yaml"), "--config", str(policy)]
    assert main([*fit, "--config", str(reference), *root]) == 0
    reference_ckpt = tmp_path / "runs" / "cosmos_libero_reference" / "version_0" / "checkpoints" / "last.ckpt"
    state = torch.load(reference_ckpt, map_location="cpu", weights_only=True)
    assert [f["name"] for f in state["scvc"]["block_spec"]["frames"]][2] == "scene"  # the 7 scene-only frames
    assert state["scvc"]["normalization"]["actions"]["min"] == pytest.approx(json.loads(stats.read_text())["actions_min"])
    assert state["scvc"]["trained_on"]["tasks"] == {TASK: [INSTRUCTION]}
    arm = write(tmp_path / "arm.yaml", tiny_variant(REPO / "configs/cosmos/policy_libero_arm.yaml", {
        "model.init_weights": str(reference_ckpt)}))
    assert main([*fit, "--config", str(arm), *root]) == 0
    arm_ckpt = next((tmp_path / "runs").glob("cosmos-libero-invariant-shared-matched-lambda2.0/version_0/"
                                              "checkpoints/last.ckpt"))

    # ---- 6. the arm on an official LIBERO-Plus camera task, two episodes --------------------------------------------------
    evaluation = write(tmp_path / "eval.yaml", tiny_variant(REPO / "configs/cosmos/eval_liberoplus.yaml", {
        "text_cache": str(cache_path), "image_source_size": SOURCE}))
    args = ["eval", "--config", str(evaluation), "--tasks", CAMERA_TASK, "--trials", "2", "--max-steps", "16",
            "--no-progress"]
    assert main([*args, "--ckpt", str(arm_ckpt), "--out", str(tmp_path / "eval_arm")]) == 0
    records = read_records(tmp_path / "eval_arm" / "episodes.jsonl")
    assert [r.trial for r in records] == [0, 1] and {r.bucket for r in records} == {"c3_endpoint/extrap"}
    assert all(r.extras["num_plans"] >= 1 for r in records)

    # ---- the released checkpoint's own audit: as a policy checkpoint, the wrist camera blanked -------------------------
    released = tmp_path / "models" / "cosmos_policy_libero.ckpt"
    assert main(["convert", "policy-checkpoint", "--out", str(released), "--image-size", str(SIZE),
                 "--config", str(REPO / "configs/method.yaml"), "--config", str(policy)]) == 0
    trained = torch.load(released, map_location="cpu", weights_only=True)["scvc"]["trained_on"]
    assert [f["name"] for f in torch.load(released, map_location="cpu", weights_only=True)["scvc"]["block_spec"][
        "frames"]][2:4] == ["wrist", "scene"] and TASK in str(trained)
    from safetensors.torch import load_file

    converted = load_file(str(model_dir / "diffusion_pytorch_model.safetensors"))
    written = torch.load(released, map_location="cpu", weights_only=True)["state_dict"]
    assert all(torch.equal(written[f"denoiser.transformer.{k}"], v) for k, v in converted.items())  # bit for bit
    audit = write(tmp_path / "eval_released.yaml", tiny_variant(REPO / "configs/cosmos/eval_released.yaml", {
        "text_cache": str(cache_path), "image_source_size": SOURCE}))
    assert main(["eval", "--config", str(audit), "--tasks", CAMERA_TASK, "--trials", "1", "--max-steps", "16",
                 "--mask", "wrist", "--no-progress", "--ckpt", str(released), "--out", str(tmp_path / "audit")]) == 0
    (record,) = read_records(tmp_path / "audit" / "episodes.jsonl")
    assert record.extras["mask"] == "wrist"

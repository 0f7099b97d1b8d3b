"""A tiny Cosmos3 checkpoint for the tests of the whole package on it: ``scvc fit`` of ``configs/method.yaml`` plus
``configs/cosmos3/tiny.yaml`` on the shipped shards, 2 steps on CPU, with the guard and the EMA."""

from __future__ import annotations

from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
METHOD, TINY3 = CONFIGS / "method.yaml", CONFIGS / "cosmos3" / "tiny.yaml"


def fit_overlay(path: Path, root: Path, shards: Path = REPO / "shards", max_steps: int = 2, **model) -> Path:
    """Trainer and data settings of a seconds-long CPU run (no loggers), the guard on 2 sigmas, plus ``model``."""
    cfg = {"trainer": {"accelerator": "cpu", "max_steps": max_steps, "default_root_dir": str(root), "logger": False,
                       "enable_progress_bar": False, "enable_model_summary": False, "num_sanity_val_steps": 0,
                       "val_check_interval": max_steps, "limit_val_batches": 1, "log_every_n_steps": 1,
                       "callbacks": [
                           {"class_path": "lightning.pytorch.callbacks.EMAWeightAveraging",
                            "init_args": {"decay": 0.9}},
                           {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                            "init_args": {"dirpath": str(root / "ckpt"), "save_last": True}},
                           {"class_path": "scvc_lightning.callbacks.CovariantGuard",
                            "init_args": {"sigmas": [0.5, 2.0], "max_batches": 1}}]},
           "model": {"num_sample_steps": 2, "val_action_batches": 1, **model},
           "data": {"shards": str(shards), "batch_size": 4, "num_workers": 0, "shuffle_buffer": 0}}
    path.write_text(yaml.safe_dump(cfg))
    return path


def fit_tiny_cosmos3(root: Path, **model):
    """Run the fit in this process; returns the CLI (its trainer, model and callbacks) and the last checkpoint."""
    from scvc_lightning.cli import lightning_cli

    root.mkdir(parents=True, exist_ok=True)
    overlay = fit_overlay(root / "fit.yaml", root, **model)
    cli = lightning_cli(["--config", str(METHOD), "--config", str(TINY3), "--config", str(overlay)], run=False)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    return cli, root / "ckpt" / "last.ckpt"


def word_tokenizer(directory: Path, text: str) -> int:
    """A word-level tokenizer over the words of ``text`` (and the chat and special tokens the Cosmos3 prompt uses),
    with a chat template, saved as a ``transformers`` directory; returns its vocabulary size. Nothing downloads."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = ["<unk>", "<|endoftext|>", "<|vision_start|>", "<|im_start|>", "<|im_end|>", "system", "user",
             "assistant", *dict.fromkeys(text.split())]
    backend = Tokenizer(models.WordLevel(vocab={w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="<unk>", eos_token="<|endoftext|>")
    tokenizer.chat_template = ("{% for m in messages %}<|im_start|> {{ m['role'] }} {{ m['content'] }} <|im_end|> "
                               "{% endfor %}{% if add_generation_prompt %}<|im_start|> assistant {% endif %}")
    tokenizer.save_pretrained(directory)
    return len(words)

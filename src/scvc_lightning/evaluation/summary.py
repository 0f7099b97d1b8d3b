"""The summary of an evaluation run directory: per-bucket, per-task-and-bucket and per-cell success rates.

``summary.json`` holds every rate with its Wilson 95% interval and the settings; ``summary.md`` the same as tables.
Both are rewritten from ``episodes.jsonl`` whenever an evaluation or a merge finishes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from scvc_lightning.evaluation.records import RESULTS_FILENAME, RunSummary, SuccessRate, read_records, summarise
from scvc_lightning.runs import write_atomic

SUMMARY_MD = "summary.md"
SUMMARY_JSON = "summary.json"


def _rate_dict(rate: SuccessRate) -> dict[str, float | int]:
    return {"successes": rate.successes, "trials": rate.trials, "rate": rate.rate, "low": rate.low, "high": rate.high}


def _pct(rate: SuccessRate) -> str:
    return f"{100 * rate.rate:5.1f}% [{100 * rate.low:5.1f}, {100 * rate.high:5.1f}]  ({rate.successes}/{rate.trials})"


def summary_dict(summary: RunSummary, settings: dict[str, Any]) -> dict[str, Any]:
    by_task_bucket: dict[str, dict[str, list[int]]] = {}
    for t in summary.tasks.values():
        counts = by_task_bucket.setdefault(t.env_task, {}).setdefault(t.bucket, [0, 0])
        counts[0] += t.success.successes
        counts[1] += t.success.trials
    total = [sum(b.success.successes for b in summary.buckets.values()),
             sum(b.success.trials for b in summary.buckets.values())]
    return {
        "settings": settings,
        "num_episodes": total[1],
        "overall": _rate_dict(SuccessRate.from_counts(*total)) if total[1] else None,
        "buckets": {name: {**_rate_dict(b.success), "num_tasks": b.num_tasks, "mean_task_rate": b.mean_task_rate}
                    for name, b in summary.buckets.items()},
        "env_tasks": {task: {b: _rate_dict(SuccessRate.from_counts(*c)) for b, c in sorted(buckets.items())}
                      for task, buckets in sorted(by_task_bucket.items())},
        "tasks": {tid: {"env_task": t.env_task, "camera": list(t.camera), "bucket": t.bucket,
                        **_rate_dict(t.success)} for tid, t in summary.tasks.items()},
    }


def summary_markdown(data: dict[str, Any]) -> str:
    s = data["settings"]
    mask = "none" if s["mask"] is None else f"{s['mask']} stream blanked, fill {s['fill']}"
    lines = [
        "# scvc eval summary", "",
        f"- checkpoint: `{s['ckpt']}` (weights: {s['weights']})",
        f"- trained on: {_trained_on_line(s.get('trained_on'))}",
        *([f"- buckets without a tuple among the evaluated tasks: {', '.join(s['empty_buckets'])}"]
          if s.get("empty_buckets") else []),
        *[f"- does not fit: {problem}" for problem in s.get("fit_problems") or []],
        f"- mask: {mask}",
        f"- protocol: {s['trials']} trial(s) per (task, camera) cell, base seed {s['seed']}, "
        f"{s['tuples_per_bucket'] if s['tuples_per_bucket'] is not None else 'all'} official tuple(s) per bucket",
        f"- step limits: {s['max_steps']}; open-loop steps per chunk: {s['num_execute_steps'] or 'full chunk'}",
        f"- episodes: {data['num_episodes']}; success rates with Wilson 95% intervals (episodes pooled)", "",
        "## Per bucket", "", "| bucket | tasks | success [95% CI] |", "|---|---:|---|",
    ]
    for name, b in data["buckets"].items():
        lines.append(f"| {name} | {b['num_tasks']} | {_pct(SuccessRate(**{k: b[k] for k in _RATE_KEYS}))} |")
    lines += ["", "## Per task and bucket", "", "| task | bucket | success [95% CI] |", "|---|---|---|"]
    for task, buckets in data["env_tasks"].items():
        for name, r in buckets.items():
            lines.append(f"| {task} | {name} | {_pct(SuccessRate(**r))} |")
    lines += ["", "## Per (task, camera) cell", "", "| task_id | bucket | success [95% CI] |", "|---|---|---|"]
    for tid, t in data["tasks"].items():
        lines.append(f"| {tid} | {t['bucket']} | {_pct(SuccessRate(**{k: t[k] for k in _RATE_KEYS}))} |")
    return "\n".join(lines) + "\n"


_RATE_KEYS = ("successes", "trials", "rate", "low", "high")


def _trained_on_line(record: dict[str, Any] | None) -> str:
    if record is None:
        return "not recorded in the checkpoint"
    from scvc_lightning.checkpoints import TrainedOn

    trained = TrainedOn.from_dict(record)
    texts = sorted(trained.instructions)
    return f"{trained.describe()}; instructions: {', '.join(repr(t) for t in texts[:3])}" + (
        f" and {len(texts) - 3} more" if len(texts) > 3 else "")


def write_summary(out: Path, settings: dict[str, Any]) -> tuple[dict[str, Any], str]:
    """Summarise ``out/episodes.jsonl`` into ``summary.json`` and ``summary.md``; returns both."""
    data = summary_dict(summarise(read_records(out / RESULTS_FILENAME)), settings)
    text = summary_markdown(data)
    write_atomic(out / SUMMARY_JSON, json.dumps(data, indent=1) + "\n")
    write_atomic(out / SUMMARY_MD, text)
    return data, text

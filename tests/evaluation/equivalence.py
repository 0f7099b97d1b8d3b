"""What "the same evaluation" means for the lock-step, worker and one-at-a-time paths, and a fault to plant in them.

Per episode: the same success, steps and plans, and the same per-step actions and renders. Actions: the first
chunk within 1e-5 of the chunk's largest magnitude (at least 1e-5 absolute), every later step within 2e-3: the
batched sampler rounds differently for other batch shapes (about 8 to 16 float32 ulps per plan), closed loop that
moves the simulated state by a similar relative amount, and later chunks are planned from marginally different
images. Measured on the shipped Lift reference (8 episodes of 100 steps, nominal and 25 degrees of azimuth, on 2
CPU cores): largest later-step difference 6.5e-4, first chunks 3e-6; an episode that received another lane's
chunks differs by 0.1 and more. Renders (the frames of the episode's video: what the policy saw at every step):
the first frame bitwise, later ones within a mean absolute difference of 0.5 intensity levels (of 255), and
bitwise wherever both runs stepped the same way (``exact=True``). Measured on the six episodes of
``test_batched_eval.shipped_args`` (decoded GIFs, whose palette quantisation turns a slightly moved edge into many
slightly changed pixels): batched against one at a time at most 0.05 per frame (up to 3.8% of pixels changed);
with swapped lanes 8 to 18 per episode in the median frame.

:func:`lanes_swapped` plants the fault these checks exist for: every batched plan goes to the next lane. Each
equality test also shows its check failing on a run with that fault.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pytest

FIRST_CHUNK_TOLERANCE, LATER_TOLERANCE = 1e-5, 2e-3
MAX_MEAN_ABS_DIFF = 0.5  # intensity levels of 255, per frame


def assert_actions_close(actual: np.ndarray, expected: np.ndarray, relative: float = FIRST_CHUNK_TOLERANCE) -> None:
    atol = relative * max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=atol)


def assert_same_frames(expected: Sequence[np.ndarray], actual: Sequence[np.ndarray], exact: bool,
                       where: str = "") -> None:
    """Video frames (H, 2W, 3): the left half is the render the policy saw, the right the future it predicted."""
    assert len(actual) == len(expected), f"{where}: {len(actual)} frames against {len(expected)}"
    for t, (a, b) in enumerate(zip(expected, actual)):
        seen_a, seen_b = a[:, : a.shape[1] // 2], b[:, : b.shape[1] // 2]
        if exact or t == 0:
            assert np.array_equal(seen_a, seen_b), f"{where}: frame {t} differs"
        else:
            diff = np.abs(seen_a.astype(np.int16) - seen_b.astype(np.int16)).mean()
            assert diff <= MAX_MEAN_ABS_DIFF, f"{where}: frame {t} differs by {diff:.2f} levels on average"


def assert_same_episodes(expected: Sequence, actual: Sequence, chunk: int, exact: bool = False) -> None:
    """``rollout.EpisodeResult`` lists: the contract of the module docstring, episode by episode."""
    assert len(actual) == len(expected)
    for i, (a, b) in enumerate(zip(expected, actual)):
        assert (b.success, b.steps, b.num_plans) == (a.success, a.steps, a.num_plans), f"episode {i}"
        assert_actions_close(np.stack(b.actions[:chunk]), np.stack(a.actions[:chunk]))
        assert_actions_close(np.stack(b.actions), np.stack(a.actions), relative=0 if exact else LATER_TOLERANCE)
        assert_same_frames(a.frames, b.frames, exact, f"episode {i}")


def video_frames(run: Path) -> dict[str, list[np.ndarray]]:
    """Every GIF of a run directory's ``videos/``, decoded: name -> its frames (H, 2W, 3)."""
    from PIL import Image, ImageSequence

    out = {}
    for gif in sorted((run / "videos").glob("*.gif")):
        with Image.open(gif) as image:
            out[gif.name] = [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(image)]
    return out


def records(run: Path) -> list[dict]:
    """The run's records, sorted by cell (workers append in the order jobs finish)."""
    rows = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    return sorted(rows, key=lambda r: (r["task_id"], r["trial"]))


def assert_same_runs(expected: Path, actual: Path, exact: bool = False) -> None:
    """Two ``scvc eval`` run directories: the same records, cell for cell, and the same frames in every video."""
    assert records(actual) == records(expected)
    frames_a, frames_b = video_frames(expected), video_frames(actual)
    assert sorted(frames_b) == sorted(frames_a) and frames_a, "the runs recorded other videos (or none)"
    for name in frames_a:
        assert_same_frames(frames_a[name], frames_b[name], exact, name)


def outcomes(run: Path) -> list[tuple[bool, int]]:
    return [(r["success"], r["steps"]) for r in records(run)]


@contextlib.contextmanager
def lanes_swapped(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A planted fault: every batched sampler call hands lane i the plan of lane i+1 (the last lane the first's)."""
    from scvc_lightning.evaluation.policy import SCVCPolicy

    original = SCVCPolicy.plan_batch

    def rotated(self, observations, generators):
        plans = original(self, observations, generators)
        return plans[1:] + plans[:1]

    with monkeypatch.context() as patch:
        patch.setattr(SCVCPolicy, "plan_batch", rotated)
        yield

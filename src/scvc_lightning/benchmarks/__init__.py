"""``scvc bench``: the performance figures of scvc_lightning, measured side by side in one run, as a markdown table.

    scvc bench [--quick] [--out docs/benchmarks.md] [--json rows.json] [--shards shards] [--skip render,eval]
               [--only GROUPS] [--device cpu|cuda] [--cosmos2b-batch PAIRS] [--cosmos2b-small-batch PAIRS]
    python -m scvc_lightning.benchmarks [same options]
    scvc bench --device cuda --only cosmos2b    # the Cosmos-Predict2-2B rows on one GPU (scripts/gpu_check.sh)

Rows (each measured on the current machine in this run; a row that cannot run says ``not measured: <why>``):

- training step of the method (lambda 2) over the control (lambda 0): reference denoiser at the default config
  sizes (configs/method.yaml), a synthetic batch the size of the shipped shards' (16 pairs of 64 x 64 images,
  every row a pair, the costliest case), forward + backward + AdamW; the two arms alternate in ABBA order and
  the ratio is the median of the per-round ratios, which cancels drift on a shared machine. Goal <= 1.03.
- the one batched two-branch forward + backward against two sequential ones (the same rows): time, and peak
  memory (CUDA: ``torch.cuda.max_memory_allocated``; CPU: the torch profiler's allocator high-water mark).
  Goal <= 0.9.
- both again at a larger denoiser (:data:`LARGER_DENOISER`; ``--skip large`` leaves them out).
- PairDataModule samples/s (after the epoch that starts its persistent workers) against raw tar reading of the
  same shards (goal >= 0.5) and against the training consumption (batch size / method step time; goal >= 10).
- pair rendering pairs/s against the raw render bound (:mod:`.render`), 1 and N processes.
- the Lift env step: the lean step of lock-step lanes (:mod:`scvc_lightning.sim.lean_step`) against robosuite's
  ``env.step``, the same actions from the same state.
- closed-loop evaluation episodes/min, lock-step batches against one episode at a time for the same episodes,
  with 1 worker (steady state, in this process) and N workers (spawned; the rate from the extra episodes of a run
  twice as long, so start-up cancels); untrained policy, so every episode runs to the step limit. Goal >= 2.
- the paired task bootstrap: 10,000 resamples over 1,599 tasks.
- on CUDA also: bf16-mixed step time and peak memory against float32.
- the tiny Cosmos-Predict2 denoiser (configs/cosmos/tiny.yaml, the cosmos extra): method/control step time,
  peak step memory, batched against sequential two-branch forward (:mod:`.cosmos`).
- on CUDA: Cosmos-Predict2-2B at its released sizes on Cosmos Policy's 224 px scene-only layout (:mod:`.cosmos2b`):
  the bf16-mixed training step with and without gradient checkpointing and its peak memory, the batched two-branch
  pass against two sequential ones, one action chunk's latency with the release's sampler steps, the parameter count
  and the saved activations against their estimates. ``--device cuda`` without a CUDA device is refused, in one line.

One module per group of rows: :mod:`.step` (training step, two-branch pass, bf16), :mod:`.data`, :mod:`.render`,
:mod:`.evaluation`, :mod:`.bootstrap`, :mod:`.cosmos`, :mod:`.cosmos2b`, :mod:`.liberoplus`; :mod:`.common` holds the row type and
the timing helpers, :mod:`.table` runs the rows and writes the markdown. :mod:`.data`, :mod:`.render`,
:mod:`.bootstrap`, :mod:`.data_profile` and :mod:`.eval_profile` also run alone, e.g.
``python -m scvc_lightning.benchmarks.render --help``.
"""

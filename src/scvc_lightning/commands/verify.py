"""``scvc verify shrinkage|noise-pairing|action-frame|premise``: runnable checks of the paper's claims.

Exit status: 0 when every check passes, 1 when one misses its tolerance, 2 for bad arguments, 3 when
``action-frame`` finds recorded data too poorly excited to decide (INCONCLUSIVE; the frame itself verified).
``premise`` is a measurement (exit 0 unless its arguments are bad).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from scvc_lightning.commands import fail
from scvc_lightning.data.schema import CAMERA_FIELDS
from scvc_lightning.errors import SCVCError

FRAME_CHOICES = ("invariant", "covariant", "all")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scvc verify", description=__doc__)
    sub = p.add_subparsers(dest="check", required=True)

    s = sub.add_parser("shrinkage", help="Proposition 2: R(lambda)/R(0) against the shrinkage laws")
    s.add_argument("--tier", type=int, choices=(1, 2), required=True,
                   help="1: exact pointwise minimisers (1e-9); 2: a trained own-view MLP (5 %%)")
    s.add_argument("--quick", action="store_true",
                   help="tier 2 only: a few seconds of training per cell; checks direction and order of magnitude "
                        "(tolerance QUICK_TOLERANCE in verify/trained_shrinkage.py)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--preconditioning", choices=("edm", "rectified_flow"), default="edm",
                   help="tier 1 only: the parameterisation whose loss weight the objective uses (EDM, or "
                        "Cosmos-Predict2's rectified flow); the law is the same under both")
    s.add_argument("--json", action="store_true", help='print {"cells": [...]} instead of a table')

    n = sub.add_parser("noise-pairing", help="Proposition 3: the independent-noise excess vs 2 tr Cov")
    src = n.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", action="store_true", help="a small random denoiser on random two-view targets")
    src.add_argument("--ckpt", help="an SCVCModule checkpoint written by `scvc fit` (needs --shards)")
    n.add_argument("--shards", help="shard directory (index.json) whose held-out pairs are used with --ckpt")
    n.add_argument("--split", default="heldout", choices=("heldout", "train"))
    n.add_argument("--sigmas", type=float, nargs="+", default=[0.05, 0.5, 2.0])
    n.add_argument("--num-draws", type=int, default=128)
    n.add_argument("--num-pairs", type=int, default=8)
    n.add_argument("--frames", choices=FRAME_CHOICES, default="invariant",
                   help="frames the norms run over (default: the invariant block, where the consistency term acts)")
    n.add_argument("--num-se", type=float, default=4.0, help="agreement tolerance in standard errors")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--json", action="store_true")

    a = sub.add_parser("action-frame", help="Assumption 1: stored actions vs base-frame end-effector displacements",
                       description="Fit stored actions (episode files or shards) or a random-action probe of the real "
                                   "controller (--probe TASK) against end-effector displacements. Exit 0 PASS, "
                                   "1 FAIL, 2 bad arguments, 3 INCONCLUSIVE (data too poorly excited to decide).")
    a.add_argument("paths", nargs="*", help="episode .npz files, an episodes directory, or a shard directory")
    a.add_argument("--probe", metavar="TASK", default=None,
                   help="instead of recorded data: drive robosuite TASK (e.g. Lift) with random base-frame commands")
    a.add_argument("--episodes", type=int, default=3, help="probe episodes")
    a.add_argument("--steps", type=int, default=60, help="probe steps per episode")
    a.add_argument("--seed", type=int, default=0, help="probe seed (reset seeds and commands)")
    a.add_argument("--base-yaw", type=float, nargs="+", default=[0.0], metavar="DEG",
                   help="probe: rotate the robot base about world z by each of these angles (default 0)")
    a.add_argument("--amplitude", type=float, default=0.5, help="probe: commands uniform in [-A, A] per axis")
    a.add_argument("--lag", type=int, default=0,
                   help="episode files: pair action t with the displacement over steps t+lag .. t+lag+1")
    a.add_argument("--split", choices=("train", "heldout"), default=None, help="shard split (default: all)")
    a.add_argument("--max-rotation-deg", type=float, default=None)
    a.add_argument("--max-off-diagonal", type=float, default=None)
    a.add_argument("--min-correlation", type=float, default=None,
                   help="per-axis correlation below which a weakly-excited-axis warning is printed (not a failure)")
    a.add_argument("--max-anisotropy", type=float, default=None)
    a.add_argument("--json", action="store_true")

    m = sub.add_parser("premise", help="the premise: the invariant block's conditional mean from both views, and "
                                       "Lemma 1's prediction for the method's nominal branch (a measurement)")
    m.add_argument("--control", required=True, help="a lambda-0 checkpoint (the estimate of each view's mean)")
    m.add_argument("--method", nargs="*", default=[], metavar="LAMBDA=CKPT",
                   help="method checkpoints trained from the same reference, e.g. 2=runs/.../last.ckpt")
    m.add_argument("--shards", required=True, help="shard directory whose pairs are used")
    m.add_argument("--split", choices=("train", "heldout"), default="train",
                   help="train: the pairs the consistency term acted on (default); heldout: held-out cameras")
    m.add_argument("--num-pairs", type=int, default=128)
    m.add_argument("--sigmas", type=float, nargs="*", default=None,
                   help="noise levels (default: the training schedule's quantiles over the sampler's range)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--by", choices=CAMERA_FIELDS, default=None,
                   help="also report each level per quantile group of the pairs' perturbation of this camera parameter")
    m.add_argument("--bins", type=int, default=4, help="groups of --by (default 4, of about equal size)")
    m.add_argument("--json", action="store_true")
    return p


def _premise(args: argparse.Namespace) -> int:
    from scvc_lightning.verify.premise import as_json, measure, table

    methods = {}
    for item in args.method:
        lam, _, path = item.partition("=")
        try:
            methods[float(lam)] = path
        except ValueError:
            print(f"scvc verify premise: --method takes LAMBDA=CKPT, got {item!r}", file=sys.stderr)
            return 2
    try:
        rows = measure(args.control, args.shards, methods=methods, split=args.split, num_pairs=args.num_pairs,
                       sigmas=args.sigmas, seed=args.seed, by=args.by, bins=args.bins)
    except (SCVCError, FileNotFoundError, ValueError) as exc:
        return fail("scvc verify premise", exc)
    print(json.dumps(as_json(rows), indent=1) if args.json else table(rows))
    return 0


def _shrinkage(args: argparse.Namespace) -> int:
    from scvc_lightning.verify.laws import format_table

    if args.tier == 1:
        if args.quick:
            print("scvc verify shrinkage: --quick applies to --tier 2 only (tier 1 is exact and fast)",
                  file=sys.stderr)
            return 2
        from scvc_lightning.verify.shrinkage import run_tier1

        cells = run_tier1(seed=args.seed, preconditioning=args.preconditioning)
    else:
        if args.preconditioning != "edm":
            print("scvc verify shrinkage: --preconditioning applies to --tier 1 only (tier 2 trains its own "
                  "unpreconditioned MLP)", file=sys.stderr)
            return 2
        import dataclasses

        from scvc_lightning.verify.trained_shrinkage import QUICK_TOLERANCE, Tier2Config, run_tier2

        config = Tier2Config.quick() if args.quick else Tier2Config()
        config = dataclasses.replace(config, seed=args.seed)
        cells, _ = run_tier2(config=config, tolerance=QUICK_TOLERANCE if args.quick else None)
        if args.quick:
            cells = [dataclasses.replace(c, setting=c.setting + "_quick") for c in cells]
    passed = all(c.passed for c in cells)
    if args.json:
        print(json.dumps({"cells": [c.to_json() for c in cells], "passed": passed,
                          "preconditioning": args.preconditioning}, indent=2))
    else:
        if args.tier == 1:
            print(f"loss weight w(sigma) of the {args.preconditioning} parameterisation")
        print(format_table(cells))
        print("PASS" if passed else "FAIL: a cell misses its tolerance")
    return 0 if passed else 1


def _noise_pairing(args: argparse.Namespace) -> int:
    import torch

    from scvc_lightning.verify.noise_pairing import (NoisePairingResult, RandomDenoiser, noise_pairing_check,
                                                     noise_pairing_for_module, role_mask)

    if args.num_draws < 3 or args.num_pairs < 1 or any(s <= 0 for s in args.sigmas):
        print("scvc verify noise-pairing: --num-draws must be >= 3, --num-pairs >= 1 and every sigma > 0",
              file=sys.stderr)
        return 2
    results: list[NoisePairingResult] = []
    if args.synthetic:
        from scvc_lightning.blocks import BlockSpec, FrameRole

        spec = BlockSpec.cosmos_scene_only()
        g = torch.Generator().manual_seed(args.seed)
        shape = (args.num_pairs, spec.num_frames, 4, 2, 2)
        target_0 = 0.5 * torch.randn(shape, generator=g, dtype=torch.float64)
        target_p = target_0.clone()
        cov = spec.mask((FrameRole.COVARIANT,))
        target_p[:, cov] = 0.5 * torch.randn(target_p[:, cov].shape, generator=g, dtype=torch.float64)
        net = RandomDenoiser(spec.num_frames * 16, seed=args.seed + 1).double()
        mask = role_mask(args.frames, spec)
        for sigma in args.sigmas:
            results.append(noise_pairing_check(net, net, target_0, target_p, sigma, num_draws=args.num_draws,
                                               seed=args.seed, frame_mask=mask))
        source = "synthetic random denoiser"
    else:
        if not args.shards:
            print("scvc verify noise-pairing: --ckpt needs --shards DIR (the pairs to evaluate on)", file=sys.stderr)
            return 2
        from scvc_lightning.data import schema
        from scvc_lightning.data.datamodule import PairDataModule
        from scvc_lightning.module import SCVCModule

        module = SCVCModule.load_for_inference(args.ckpt)
        dm = PairDataModule(shards=args.shards, batch_size=args.num_pairs, heldout_batch_size=args.num_pairs,
                            num_workers=0, seed=args.seed)
        if args.split == "heldout":
            dm.setup("validate")
            loader = dm.val_dataloader()
        else:
            dm.setup("fit")
            loader = dm.train_dataloader()
        if not loader:
            print(f"scvc verify noise-pairing: {args.shards} has no {args.split} shards", file=sys.stderr)
            return 1
        batch = next(iter(loader))
        try:
            results = noise_pairing_for_module(module, batch, args.sigmas, num_draws=args.num_draws, seed=args.seed,
                                               frames=args.frames)
        except ValueError as exc:
            return fail("scvc verify noise-pairing", exc, 1)
        num_pairs = int(batch[schema.IS_PAIR].bool().sum())
        source = f"checkpoint {args.ckpt}, {num_pairs} {args.split} pairs"
    passed = all(r.agrees(args.num_se) for r in results)
    if args.json:
        print(json.dumps({"source": source, "frames": args.frames, "results": [r.to_json() for r in results],
                          "passed": passed}, indent=2))
    else:
        print(f"Proposition 3 on {source}, norms over {args.frames} frames, {args.num_draws} draws per sigma")
        print(f"{'sigma':>7} {'E|D0(n)-Dp(n)|^2':>17} {'E|D0(n)-Dp(n`)|^2':>18} {'excess':>12} {'+-se':>9} "
              f"{'2 tr Cov':>12} {'+-se':>9} {'z':>7}")
        for r in results:
            print(f"{r.sigma:>7.3g} {r.shared:>17.6g} {r.independent:>18.6g} {r.gap:>12.6g} {r.gap_se:>9.3g} "
                  f"{r.two_trace_cov:>12.6g} {r.two_trace_cov_se:>9.3g} {r.z:>7.2f}")
        print("PASS: the two sides agree within Monte Carlo error" if passed
              else f"FAIL: a sigma differs by more than {args.num_se} standard errors")
    return 0 if passed else 1


def _action_frame(args: argparse.Namespace) -> int:
    import dataclasses

    from scvc_lightning.verify.action_frame import (EXIT_CODES, ActionFrameThresholds, assess, format_assessment,
                                                    format_probe, load_rows, run_probe)

    overrides = {"max_rotation_deg": args.max_rotation_deg, "max_off_diagonal_fraction": args.max_off_diagonal,
                 "min_axis_correlation": args.min_correlation, "max_anisotropy": args.max_anisotropy}
    thresholds = dataclasses.replace(ActionFrameThresholds(), **{k: v for k, v in overrides.items() if v is not None})
    if bool(args.paths) == bool(args.probe):
        print("scvc verify action-frame: give recorded data (PATHS) or --probe TASK, not both and not neither",
              file=sys.stderr)
        return 2
    if args.probe:
        try:
            results = run_probe(args.probe, num_episodes=args.episodes, num_steps=args.steps, seed=args.seed,
                                base_yaws_deg=args.base_yaw, amplitude=args.amplitude)
        except ValueError as exc:
            return fail("scvc verify action-frame", exc)
        passed = all(r.base_fit.passed(thresholds) for r in results)
        if args.json:
            print(json.dumps({"source": f"probe {args.probe}", "passed": passed, "probes": [
                {"base_yaw_deg": r.base_yaw_deg, "frames": r.frames(thresholds), "base": r.base_fit.to_json(thresholds),
                 "world": r.world_fit.to_json(thresholds)} for r in results]}, indent=2))
        else:
            print("\n\n".join(format_probe(r, thresholds) for r in results))
            print("PASS: base-frame scaled identity at every base yaw" if passed
                  else "FAIL: the commands are not a base-frame scaled identity at some base yaw")
        return 0 if passed else 1
    notes: list[str] = []
    try:
        actions, displacements, kind = load_rows(args.paths, args.split, lag=args.lag, notes=notes)
        result = assess(actions, displacements, thresholds)
    except (SCVCError, ValueError, FileNotFoundError) as exc:
        return fail("scvc verify action-frame", exc)
    if args.json:
        print(json.dumps({"source": kind, "notes": notes, "lag": args.lag, **result.to_json(thresholds)}, indent=2))
    else:
        print(f"source: {kind} ({', '.join(args.paths)})" + (f", lag {args.lag}" if args.lag else ""))
        for note in notes:
            print(f"note: {note}")
        print(format_assessment(result, thresholds))
    return EXIT_CODES[result.verdict]


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    handlers = {"shrinkage": _shrinkage, "noise-pairing": _noise_pairing, "action-frame": _action_frame,
                "premise": _premise}
    try:
        return handlers[args.check](args)
    except SCVCError as err:  # e.g. a checkpoint or shard directory a check cannot read
        return fail(f"scvc verify {args.check}", err)


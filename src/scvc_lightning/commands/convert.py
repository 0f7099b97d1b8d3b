"""``scvc convert``: another framework's checkpoint as a model directory the package loads.

    scvc convert cosmos-policy Cosmos-Policy-LIBERO-Predict2-2B/model.pt --out models/cosmos_policy_libero \\
        [--weights ema|regular] [--preset predict2-2b] [--overwrite]
    scvc convert policy-checkpoint --out models/cosmos_policy_libero.ckpt \\
        --config configs/method.yaml --config configs/cosmos/policy_libero.yaml [FIT ARGUMENTS ...]

``cosmos-policy``: the released Cosmos Policy checkpoint (Cosmos-Predict2's DiT in its training framework's layout,
keys under ``net.`` and, in a training checkpoint, ``net_ema.``), read with ``torch.load(weights_only=True)``, as a
diffusers ``CosmosTransformer3DModel`` directory (``config.json`` + safetensors) with ``scvc_conversion.json``
beside it: the source file's sha256, the weights chosen, the architecture and where each setting came from
(:mod:`scvc_lightning.convert.cosmos_policy`). The denoiser loads it with
``model.denoiser.init_args: {pretrained: DIR, subfolder: null, local_files_only: true, fps: null}``.

``policy-checkpoint``: the model a fit config builds (every argument after ``--out`` and the flags below is an
``scvc fit`` argument), written without a training step as a checkpoint ``scvc eval`` evaluates: the converted
weights with the release's normalisation statistics, latent shapes and what it was trained on
(:mod:`scvc_lightning.convert.policy_checkpoint`), e.g. to evaluate the released policy itself.
"""

from __future__ import annotations

import argparse
import json

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError


def build_parser() -> argparse.ArgumentParser:
    from scvc_lightning.convert.cosmos_policy import DEFAULT_PRESET, PRESETS

    parser = argparse.ArgumentParser(prog="scvc convert", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = parser.add_subparsers(dest="source", required=True, metavar="SOURCE")
    policy = sub.add_parser("cosmos-policy", help="the released Cosmos Policy .pt -> diffusers transformer directory",
                            description="the released Cosmos Policy .pt -> diffusers CosmosTransformer3DModel "
                                        "directory (config.json + safetensors + scvc_conversion.json)")
    policy.add_argument("checkpoint", metavar="PATH.pt", help="the released (or a training) Cosmos Policy checkpoint")
    policy.add_argument("--out", required=True, metavar="DIR", help="the transformer directory to write")
    policy.add_argument("--weights", choices=("ema", "regular"), default=None,
                        help="net_ema. (ema) or net. (regular) weights; default: ema when the checkpoint has them, "
                             "else regular")
    policy.add_argument("--preset", choices=sorted(PRESETS), default=DEFAULT_PRESET,
                        help="the network whose patch size, RoPE extrapolation and maximum size the shapes cannot "
                             f"give (default {DEFAULT_PRESET}, the released 2B network)")
    policy.add_argument("--overwrite", action="store_true", help="replace a model already in --out")
    ckpt = sub.add_parser("policy-checkpoint", help="the model of a fit config (converted weights) as a checkpoint "
                                                    "scvc eval takes, without training",
                          description="the model of `scvc fit` arguments as a checkpoint for scvc eval; every "
                                      "argument not listed here goes to the fit's configuration")
    ckpt.add_argument("--out", required=True, metavar="PATH.ckpt", help="the checkpoint to write")
    ckpt.add_argument("--image-size", type=int, default=224, help="the images the policy sees (default %(default)s, "
                                                                  "the release's)")
    ckpt.add_argument("--chunk-size", type=int, default=16, help="K of the action chunk (default %(default)s)")
    ckpt.add_argument("--overwrite", action="store_true", help="replace a checkpoint already at --out")
    return parser


def main(argv: list[str] | None = None) -> int:
    args, fit_args = build_parser().parse_known_args(argv)
    if args.source == "policy-checkpoint":
        return _policy_checkpoint(args, fit_args)
    if fit_args:
        return fail("scvc convert", SCVCError(f"unrecognized arguments: {' '.join(fit_args)}"))
    from scvc_lightning.convert.cosmos_policy import PROVENANCE_NAME, convert_checkpoint

    try:
        record = convert_checkpoint(args.checkpoint, args.out, weights=args.weights, preset=args.preset,
                                    overwrite=args.overwrite)
    except (SCVCError, ImportError) as exc:
        return fail("scvc convert", exc)
    config = record["config"]
    print(f"wrote {args.out} ({record['num_parameters'] / 1e6:.1f} M parameters, {record['weights']} weights "
          f"from {record['source_prefix']}, {', '.join(record['dtypes'])}) and {PROVENANCE_NAME}")
    print(f"  source sha256 {record['source_sha256']}")
    print(f"  network: {config['num_layers']} blocks x {config['num_attention_heads']} heads x "
          f"{config['attention_head_dim']}, text width {config['text_embed_dim']}, in/out channels "
          f"{config['in_channels']}/{config['out_channels']}, patch {config['patch_size']} (preset {record['preset']})")
    if record["differs_from_preset"]:
        print(f"  differs from the preset in: {', '.join(sorted(record['differs_from_preset']))}")
    print("  denoiser init_args: " + json.dumps(record["denoiser_init_args"]))
    return 0


def _policy_checkpoint(args: argparse.Namespace, fit_args: list[str]) -> int:
    from scvc_lightning.convert.policy_checkpoint import write_policy_checkpoint

    if not fit_args:
        return fail("scvc convert policy-checkpoint", SCVCError(
            "give the fit's configuration, e.g. --config configs/method.yaml --config configs/cosmos/policy_libero.yaml"))
    try:
        summary = write_policy_checkpoint(fit_args, args.out, image_size=args.image_size, chunk_size=args.chunk_size,
                                          overwrite=args.overwrite)
    except (SCVCError, ImportError) as exc:
        return fail("scvc convert policy-checkpoint", exc)
    print(f"wrote {args.out}")
    for key, value in summary.items():
        print(f"  {key}: {value}")
    return 0

"""``scvc convert``: another framework's checkpoint as a model directory the package loads.

    scvc convert cosmos-policy Cosmos-Policy-LIBERO-Predict2-2B/model.pt --out models/cosmos_policy_libero \\
        [--weights ema|regular] [--preset predict2-2b] [--overwrite]

``cosmos-policy``: the released Cosmos Policy checkpoint (Cosmos-Predict2's DiT in its training framework's layout,
keys under ``net.`` and, in a training checkpoint, ``net_ema.``), read with ``torch.load(weights_only=True)``, as a
diffusers ``CosmosTransformer3DModel`` directory (``config.json`` + safetensors) with ``scvc_conversion.json``
beside it: the source file's sha256, the weights chosen, the architecture and where each setting came from
(:mod:`scvc_lightning.convert.cosmos_policy`). The denoiser loads it with
``model.denoiser.init_args: {pretrained: DIR, subfolder: null, local_files_only: true, fps: null}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback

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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from scvc_lightning.convert.cosmos_policy import PROVENANCE_NAME, convert_checkpoint

    try:
        record = convert_checkpoint(args.checkpoint, args.out, weights=args.weights, preset=args.preset,
                                    overwrite=args.overwrite)
    except (SCVCError, ImportError) as exc:
        if os.environ.get("SCVC_DEBUG"):
            traceback.print_exc()
        print(f"scvc convert: {exc}", file=sys.stderr)
        return 2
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

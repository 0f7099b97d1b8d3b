"""How evaluation buckets are named and ordered for display: Table II's axis labels and row order (paper Sec. VI).

Bucket names are the protocol's ``<axis>/<region>`` strings (e.g. ``c2_azimuth/interp``). Rows follow the paper:
C2 azimuth, C1 dolly, C2 elevation, C3 endpoint, then the compound buckets and anything else, with the
nominal-camera "in-distribution preservation" row last.
"""

from __future__ import annotations

from scvc_lightning.cameras import NOMINAL_BUCKET

NOMINAL_LABEL = "in-distribution preservation"

# Display labels and paper order; buckets the protocol adds later still show up, after these, under their names.
AXIS_LABELS = {
    "c2_azimuth": "C2 azimuth",
    "c1_dolly": "C1 dolly",
    "c2_elevation": "C2 elevation",
    "c3_endpoint": "C3 endpoint",
    "compound": "compound",
}
REGION_LABELS = {
    "in_dist": "in-dist",
    "interp": "interp",
    "extrap": "extrap",
    "pm2": "±2",
    "elev_az_hole": "elev + az hole",
    "elev_az_beyond": "elev + az beyond",
}


def bucket_labels(bucket: str) -> tuple[str, str]:
    """(Axis, Bucket) display labels of a protocol bucket name."""
    if bucket == NOMINAL_BUCKET:
        return NOMINAL_LABEL, NOMINAL_BUCKET
    axis, _, region = bucket.partition("/")
    return AXIS_LABELS.get(axis, axis), REGION_LABELS.get(region, region)


def bucket_sort_key(bucket: str) -> tuple:
    """Paper order: known axes first in Table II order, regions in-dist < interp < extrap < others; nominal last."""
    if bucket == NOMINAL_BUCKET:
        return (2, 0, "", 0, "")
    axis, _, region = bucket.partition("/")
    axes = list(AXIS_LABELS)
    regions = list(REGION_LABELS)
    axis_rank = axes.index(axis) if axis in axes else len(axes)
    region_rank = regions.index(region) if region in regions else len(regions)
    return (0 if axis in axes else 1, axis_rank, axis, region_rank, region)

"""Independent references for the protocol tests: the paper's numbers written out literally, and a task-name
parser that shares no code with the package."""

from __future__ import annotations

import re
from pathlib import Path

from liberoplus_data import TASK_CLASSIFICATION as TASK_JSON  # noqa: F401  (the packaged copy, gzip)

REPO_ROOT = Path(__file__).resolve().parents[2]

_NAME = re.compile(r"_view_(\d+)_(\d+)_(\d+)_(\d+)_(\d+)_initstate_\d+$")


def raw_params(name: str) -> tuple[int, int, int, int, int]:
    """(H, V, S, ER, EV) of a task name with angles wrapped to (-180, 180], written independently of the package."""
    h, v, s, er, ev = (int(x) for x in _NAME.search(name).groups())
    return _wrap(h), _wrap(v), s, _wrap(er), _wrap(ev)


def _wrap(a: int) -> int:
    a %= 360
    return a - 360 if a > 180 else a


def paper_trained(azimuth: float, elevation: float, scale: float, yaw: float, pitch: float) -> bool:
    """The paper's Sec. V training set, spelled out with its literal numbers (independent of the YAML)."""
    h = abs(azimuth)
    return (
        h <= 62 and not (20 < h < 30)
        and elevation in (0, 8)
        and (100 <= scale <= 128 or 142 <= scale <= 175)
        and abs(yaw) in (0, 3, 5, 7) and abs(pitch) in (0, 3, 5, 7)
    )


def paper_bucket(h: float, v: float, s: float, er: float, ev: float) -> str | None:
    """The bucket of paper Sec. V / Table I for one camera, with the paper's numbers written out."""
    a = abs(h)
    if v == 15 and s == 100 and er == ev == 0:
        if 20 < a < 30:
            return "compound/elev_az_hole"
        return "compound/elev_az_beyond" if 62 < a <= 75 else "c2_elevation/extrap"
    if v == 0 and s == 100 and er == ev == 0 and h != 0:
        if 20 < a < 30:
            return "c2_azimuth/interp"
        return "c2_azimuth/extrap" if 62 < a <= 75 else "c2_azimuth/in_dist"
    if h == v == 0 and er == ev == 0 and s != 100:
        if 128 < s < 142:
            return "c1_dolly/interp"
        return "c1_dolly/extrap" if 175 < s <= 200 else "c1_dolly/in_dist"
    if h == v == 0 and s == 100:
        m = max(abs(er), abs(ev))
        return {2: "c3_endpoint/pm2", 4: "c3_endpoint/interp", 6: "c3_endpoint/interp", 8: "c3_endpoint/extrap",
                10: "c3_endpoint/extrap"}.get(m)
    return None


# Table I of the paper (nine single-axis buckets) and the text (two compound buckets of 549 - 386 = 163 tasks, and
# the six-task +-2 endpoint bucket).
PAPER_TABLE_SIZES = {
    "c2_azimuth/in_dist": 294, "c2_azimuth/interp": 49, "c2_azimuth/extrap": 100,
    "c1_dolly/in_dist": 168, "c1_dolly/interp": 46, "c1_dolly/extrap": 99,
    "c2_elevation/extrap": 386, "c3_endpoint/interp": 62, "c3_endpoint/extrap": 226, "c3_endpoint/pm2": 6,
}

"""Pair shards on disk: atomic shard writing, the shard index, normalisation statistics, verification.

A shard is a plain POSIX tar of WebDataset samples (members ``<key>.<member>``, schema in
:mod:`scvc_lightning.data.schema`). ``index.json`` next to the shards lists every complete shard with its split,
sample count, sample keys, whole-file sha256, size and per-feature running sums of the vector members. The index
is what catches the faults a tar reader passes silently (method-notes, "WebDataset facts"): a corrupted header in
mid-shard ends the archive early without an error, so only the stored ``num_samples`` (and ``keys``) reveal the
lost samples; a flipped payload byte is caught per sample by ``checksum.txt``.

Writers may finish shards concurrently (render workers, job-array tasks on one machine): a shard is written to a
unique temporary name in its directory, fsynced and then linked or renamed into place, and ``index.json`` is
rewritten under an exclusive ``fcntl`` lock with the same write-temp-then-rename step, so a reader never sees a
half-written shard or index.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import itertools
import json
import re
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Literal, Sequence

import numpy as np

from scvc_lightning.data import schema
from scvc_lightning.data.samples import SampleError, decode_sample
from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import sha256_file, write_atomic

INDEX_NAME = "index.json"
INDEX_SCHEMA_VERSION = 1
SPLITS = (schema.SPLIT_TRAIN, schema.SPLIT_HELDOUT)
REGENERATE_HINT = "regenerate the shards with `scvc render --config configs/render.yaml`"
_STAT_FIELDS = ("min", "max", "sum", "sumsq", "count")


class ShardError(SCVCError, RuntimeError):
    """A shard or the index violates the on-disk contract; the message names the path and the fix."""


# ----------------------------------------------------------------------------------------------------------------
# Writing


def _vector_rows(decoded: dict[str, Any]) -> dict[str, np.ndarray]:
    """The rows of each vector member that its statistics run over: (1, P) for proprio, (K, A) for actions."""
    return {
        schema.PROPRIO: decoded["proprio"].reshape(1, -1),
        schema.PROPRIO_FUTURE: decoded["proprio_future"].reshape(1, -1),
        schema.ACTIONS: decoded["actions"],  # (K, A): statistics per action dim, pooled over the chunk
        schema.VALUE: decoded["value"].reshape(1, 1),
    }


def _tar_bytes(samples: Sequence[dict[str, bytes]]) -> bytes:
    """A deterministic tar (fixed mtime/owner/mode) so that equal samples give an equal sha256.

    POSIX.1-2001 (pax) format: a member name longer than ustar's 100 characters (LIBERO task names reach 160) gets
    a pax extended header that webdataset's tar reader understands; every shorter ASCII name is written exactly as
    ustar writes it, so shards without long names are byte-identical to those written before the switch."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for sample in samples:
            key = sample["__key__"]
            for member in sorted(k for k in sample if not k.startswith("__")):
                data = sample[member]
                info = tarfile.TarInfo(f"{key}.{member}")
                info.size = len(data)
                info.mtime = 0
                info.mode = 0o644
                info.uname = info.gname = "scvc"
                tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def shard_stats(decoded_samples: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per-feature min / max / sum / sum of squares / count of each vector key over decoded samples (float64 sums)."""
    acc: dict[str, dict[str, Any]] = {}
    for decoded in decoded_samples:
        for name, rows in _vector_rows(decoded).items():
            rows = rows.astype(np.float64)
            if name not in acc:
                acc[name] = {"min": rows.min(0), "max": rows.max(0), "sum": rows.sum(0),
                             "sumsq": (rows ** 2).sum(0), "count": rows.shape[0]}
                continue
            a = acc[name]
            if rows.shape[1] != a["sum"].shape[0]:
                raise SampleError(f"sample {decoded['key']}: {name} has {rows.shape[1]} features, earlier samples "
                                  f"in the shard have {a['sum'].shape[0]}")
            a["min"] = np.minimum(a["min"], rows.min(0))
            a["max"] = np.maximum(a["max"], rows.max(0))
            a["sum"] = a["sum"] + rows.sum(0)
            a["sumsq"] = a["sumsq"] + (rows ** 2).sum(0)
            a["count"] += rows.shape[0]
    return {name: {k: (v.tolist() if isinstance(v, np.ndarray) else int(v)) for k, v in a.items()}
            for name, a in acc.items()}


def write_shard_atomic(path: Path, samples: Sequence[dict[str, bytes]], split: str, *,
                       overwrite: bool = False) -> dict:
    """Write ``samples`` (from :func:`~scvc_lightning.data.samples.encode_sample`) as the tar ``path`` atomically.

    Every sample is decoded and verified first (checksum, members, ``meta["split"] == split``, unique keys, equal
    feature sizes), so a shard that reaches the disk is readable. The tar goes to a unique temporary name in the
    same directory, is fsynced, then hard-linked into place (fails if ``path`` already exists) or, with
    ``overwrite=True``, renamed over it. Returns the index entry for :func:`update_index`::

        {"name", "split", "num_samples", "keys", "sha256", "num_bytes",
         "stats": {vector_key: {"min", "max", "sum", "sumsq": list[float], "count": int}}}

    Statistics run elementwise over the feature dim; for ``actions`` (K, A) each of the K rows counts once, so
    ``count`` is ``num_samples * K`` there and ``num_samples`` for the other keys.
    """
    path = Path(path)
    if split not in SPLITS:
        raise ShardError(f"split must be one of {SPLITS}, got {split!r}")
    if not path.name.endswith(".tar"):
        raise ShardError(f"shard name {path.name!r} must end in '.tar'")
    if not samples:
        raise ShardError(f"shard {path}: no samples given; a shard holds at least one sample")
    if path.exists() and not overwrite:
        raise ShardError(f"shard {path} already exists; pass overwrite=True to replace it or choose another name")
    seen: set[str] = set()
    decoded_samples = []
    for sample in samples:
        decoded = decode_sample(sample)
        key = decoded["key"]
        if key in seen:
            raise SampleError(f"sample {key}: key appears twice in shard {path.name}; keys must be unique")
        seen.add(key)
        if decoded["meta"]["split"] != split:
            raise SampleError(f"sample {key}: meta split {decoded['meta']['split']!r} differs from the shard's "
                              f"split {split!r}; train and held-out samples go to separate shards")
        decoded_samples.append(decoded)
    stats = shard_stats(decoded_samples)
    data = _tar_bytes(samples)
    try:
        write_atomic(path, data, overwrite=overwrite)  # overwrite=False: atomic create-if-absent, even concurrently
    except FileExistsError:
        raise ShardError(f"shard {path} already exists (written concurrently?); pass overwrite=True to "
                         "replace it or choose another name") from None
    return {
        "name": path.name,
        "split": split,
        "num_samples": len(samples),
        "keys": [d["key"] for d in decoded_samples],
        "sha256": hashlib.sha256(data).hexdigest(),
        "num_bytes": len(data),
        "stats": stats,
    }


# ----------------------------------------------------------------------------------------------------------------
# Index


@dataclass(frozen=True)
class ShardIndex:
    """The parsed ``index.json`` of a shard directory; entries are the dicts :func:`write_shard_atomic` returns."""

    root: Path
    schema_version: int
    shards: tuple[dict, ...]

    def entries(self, split: str | None = None) -> list[dict]:
        """Entries of ``split`` (all when None), in name order."""
        if split is not None and split not in SPLITS:
            raise ShardError(f"split must be one of {SPLITS} or None, got {split!r}")
        return [e for e in self.shards if split is None or e["split"] == split]

    def num_samples(self, split: str | None = None) -> int:
        return sum(e["num_samples"] for e in self.entries(split))

    def path(self, entry: dict) -> Path:
        return self.root / entry["name"]


@contextlib.contextmanager
def _index_lock(shard_dir: Path) -> Iterator[None]:
    with open(shard_dir / f"{INDEX_NAME}.lock", "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


def _check_entry(entry: dict, where: str) -> None:
    required = ("name", "split", "num_samples", "sha256", "num_bytes", "stats")
    missing = [k for k in required if k not in entry]
    if missing:
        raise ShardError(f"{where}: shard entry {entry.get('name', '<unnamed>')!r} lacks {missing}; {REGENERATE_HINT}")
    if entry["split"] not in SPLITS:
        raise ShardError(f"{where}: shard {entry['name']!r} has split {entry['split']!r}, expected one of {SPLITS}")
    if "keys" in entry and len(entry["keys"]) != entry["num_samples"]:
        raise ShardError(f"{where}: shard {entry['name']!r} lists {len(entry['keys'])} keys but num_samples "
                         f"{entry['num_samples']}; {REGENERATE_HINT}")


def _read_index_file(index_path: Path) -> dict:
    try:
        raw = json.loads(index_path.read_text())
    except json.JSONDecodeError as exc:
        raise ShardError(f"{index_path} is not valid JSON ({exc}); {REGENERATE_HINT}") from None
    if raw.get("schema_version") != INDEX_SCHEMA_VERSION:
        raise ShardError(f"{index_path} has schema_version {raw.get('schema_version')!r}, this version of "
                         f"scvc_lightning reads {INDEX_SCHEMA_VERSION}; {REGENERATE_HINT}")
    for entry in raw.get("shards", []):
        _check_entry(entry, str(index_path))
    return raw


def update_index(shard_dir: Path, entry: dict) -> None:
    """Add ``entry`` to ``shard_dir/index.json`` (replacing an entry of the same name), atomically and under a lock.

    Safe for concurrent writers on one machine: the read-modify-write happens under an exclusive ``flock`` on
    ``index.json.lock`` and the new index is written to a temporary file, fsynced and renamed over the old one.
    """
    shard_dir = Path(shard_dir)
    _check_entry(entry, "update_index")
    if not (shard_dir / entry["name"]).is_file():
        raise ShardError(f"update_index: shard {shard_dir / entry['name']} does not exist; write it with "
                         "write_shard_atomic before indexing it")
    shard_dir.mkdir(parents=True, exist_ok=True)
    index_path = shard_dir / INDEX_NAME
    with _index_lock(shard_dir):
        raw = _read_index_file(index_path) if index_path.exists() else {"schema_version": INDEX_SCHEMA_VERSION,
                                                                         "shards": []}
        shards = {e["name"]: e for e in raw["shards"]}
        shards[entry["name"]] = entry
        raw["shards"] = [shards[name] for name in sorted(shards)]
        write_atomic(index_path, json.dumps(raw, indent=1))


def load_index(shard_dir: Path) -> ShardIndex:
    """Read ``shard_dir/index.json``; a missing directory or index raises naming the path and the render command."""
    shard_dir = Path(shard_dir)
    if not shard_dir.is_dir():
        raise ShardError(f"shard directory {shard_dir} does not exist; {REGENERATE_HINT}, or point `shards` at an "
                         "existing shard directory")
    index_path = shard_dir / INDEX_NAME
    if not index_path.is_file():
        raise ShardError(f"{index_path} is missing, so the shards in {shard_dir} cannot be read or verified; "
                         f"{REGENERATE_HINT}")
    raw = _read_index_file(index_path)
    return ShardIndex(root=shard_dir, schema_version=raw["schema_version"],
                      shards=tuple(sorted(raw["shards"], key=lambda e: e["name"])))


# ----------------------------------------------------------------------------------------------------------------
# Normalisation statistics


def merge_stats(entries: Sequence[dict]) -> dict[str, dict[str, np.ndarray]]:
    """Pool the per-shard sums of ``entries`` into ``{key: {"min", "max", "mean", "std"}}`` (float64 arrays).

    ``std`` is the population standard deviation ``sqrt(E[x^2] - E[x]^2)`` over every pooled row. Pass the
    training entries only: held-out statistics must not leak into the normalisation.
    """
    if not entries:
        raise ShardError("merge_stats needs at least one shard entry (are there any training shards in the index?)")
    pooled: dict[str, dict[str, np.ndarray]] = {}
    for entry in entries:
        for name, s in entry["stats"].items():
            missing = [f for f in _STAT_FIELDS if f not in s]
            if missing:
                raise ShardError(f"shard {entry['name']!r}: stats of {name!r} lack {missing}; {REGENERATE_HINT}")
            cur = {k: np.asarray(s[k], dtype=np.float64) for k in _STAT_FIELDS}
            if name not in pooled:
                pooled[name] = cur
                continue
            p = pooled[name]
            if cur["sum"].shape != p["sum"].shape:
                raise ShardError(f"shard {entry['name']!r}: {name!r} has {cur['sum'].shape[0]} features, other "
                                 f"shards have {p['sum'].shape[0]}; the shards come from different configs")
            p["min"] = np.minimum(p["min"], cur["min"])
            p["max"] = np.maximum(p["max"], cur["max"])
            for k in ("sum", "sumsq", "count"):
                p[k] = p[k] + cur[k]
    out = {}
    for name, p in pooled.items():
        mean = p["sum"] / p["count"]
        var = np.maximum(p["sumsq"] / p["count"] - mean ** 2, 0.0)  # clamp the rounding of a constant feature
        out[name] = {"min": p["min"], "max": p["max"], "mean": mean, "std": np.sqrt(var)}
    return out


# ----------------------------------------------------------------------------------------------------------------
# Verification


def reference_tar_members(path: Path) -> Iterator[tuple[str, bytes]]:
    """(name, data) of every regular-file member of a shard, read with webdataset's tar iterator (Python's
    ``tarfile`` in stream mode): the reader the fast path of :func:`tar_members` must agree with, and the one it
    hands over to for anything but plain ustar members."""
    from webdataset.tariterators import tar_file_iterator

    with open(path, "rb") as stream:
        for item in tar_file_iterator(stream):
            yield item["fname"], item["data"]


class _NotPlain(Exception):
    """Raised by the fast path at anything it leaves to ``tarfile`` to judge."""


_BLOCK = 512
_ZERO_BLOCK = bytes(_BLOCK)
_COMPRESSED_MAGIC = (b"\x1f\x8b\x08", b"\x5d\x00\x00\x80", b"\xfd7zXZ")  # what tarfile's "r|*" sniffs
_SKIP_META = re.compile(r"__[^/]*__($|/)")  # webdataset's skip_meta for names like __key__
_PLAIN_FIELDS: set[bytes] = set()  # numeric header fields (mode ... mtime, devices) already seen to parse


def _octal(field: bytes) -> int:
    """A tar number field as tarfile's ``nti`` reads it (NUL-terminated ASCII octal); base-256 is not plain."""
    if field[0] in (0o200, 0o377):
        raise _NotPlain
    try:
        return int(field.split(b"\0", 1)[0].strip() or b"0", 8)
    except ValueError:
        raise _NotPlain from None


def _plain_members(stream: BinaryIO) -> Iterator[tuple[str, bytes]]:
    """The members of a tar made only of plain regular files (what :func:`write_shard_atomic` writes), parsed in
    Python without ``tarfile``'s per-member objects; raises :class:`_NotPlain` at the first header that is not
    such a member (other types, pax or GNU headers, bad checksum, truncation, a compressed or empty file), so
    that ``tarfile`` decides what it means. Ends where ``tarfile`` ends silently: at a zero block or at the end
    of the file after at least one member."""
    offset = 0
    while True:
        header = stream.read(_BLOCK)
        if offset and (not header or header == _ZERO_BLOCK):
            return
        if len(header) < _BLOCK or header == _ZERO_BLOCK or (offset == 0 and header.startswith(_COMPRESSED_MAGIC)) \
                or (offset == 0 and header[0:3] == b"BZh" and header[4:10] == b"1AY&SY"):
            raise _NotPlain
        if header[156:157] not in (b"0", b"\0"):
            raise _NotPlain
        if _octal(header[148:156]) != 256 + sum(header[:148]) + sum(header[156:]):  # chksum field as spaces
            raise _NotPlain
        numeric = header[100:124] + header[136:148] + header[329:345]
        if numeric not in _PLAIN_FIELDS:
            for start in (100, 108, 116, 136, 329, 337):
                _octal(header[start:start + 8 if start != 136 else start + 12])
            _PLAIN_FIELDS.add(numeric)
        size = _octal(header[124:136])
        name = header[:100].split(b"\0", 1)[0].decode(tarfile.ENCODING, "surrogateescape")
        prefix = header[345:500].split(b"\0", 1)[0]
        if prefix:
            name = prefix.decode(tarfile.ENCODING, "surrogateescape") + "/" + name
        if name.endswith("/"):  # a v7 directory
            raise _NotPlain
        data = stream.read(size)
        if len(data) < size:
            raise _NotPlain
        stream.read(-size % _BLOCK)
        offset += _BLOCK + size + (-size % _BLOCK)
        if not ("/" not in name and name.startswith("__") and name.endswith("__")) and not _SKIP_META.match(name):
            yield name, data


def tar_members(path: Path) -> Iterator[tuple[str, bytes]]:
    """(name, data) of every regular-file member of a shard, exactly as :func:`reference_tar_members` gives them.

    Plain ustar members (all that :func:`write_shard_atomic` writes) are parsed directly, about five times faster
    than ``tarfile``'s stream reader; at anything else (a damaged or truncated shard, other member types, pax or
    GNU headers, compression) the rest of the shard is read by the reference reader, which then yields, ends or
    raises just as it always did (``tarfile.ReadError`` for a truncated shard, a silent end at a corrupted header).
    """
    num_done = 0
    with open(path, "rb", buffering=1 << 20) as stream:
        try:
            for member in _plain_members(stream):
                yield member
                num_done += 1
            return
        except _NotPlain:
            pass
    yield from itertools.islice(reference_tar_members(path), num_done, None)


def iter_raw_samples(path: Path) -> Iterator[dict[str, Any]]:
    """Raw WebDataset samples (``__key__``, ``__url__``, member bytes) of one shard, read with :func:`tar_members`
    and grouped strictly: a member without a ``<key>.<member>`` name, a repeated member or a key whose
    members are not contiguous raises :class:`SampleError` (webdataset's ``group_by_keys`` would drop or merge).

    Truncation raises ``tarfile.ReadError``; a corrupted header in mid-shard simply ends the iteration early,
    which only a comparison with the index's ``num_samples`` reveals.
    """
    from webdataset.tariterators import base_plus_ext

    current: dict[str, Any] | None = None
    done: set[str] = set()
    url = str(path)
    for fname, data in tar_members(path):
        key, member = base_plus_ext(fname)
        if key is None:
            raise SampleError(f"shard {path}: tar member {fname!r} has no '<key>.<member>' name")
        if current is not None and key != current["__key__"]:
            done.add(current["__key__"])
            yield current
            current = None
        if current is None:
            if key in done:
                raise SampleError(f"sample {key} (shard {path}): its members are not contiguous in the tar")
            current = {"__key__": key, "__url__": url}
        if member in current:
            raise SampleError(f"sample {key} (shard {path}): member {member!r} appears twice")
        current[member] = data
    if current is not None:
        yield current


VerifyLevel = Literal["none", "counts", "full"]


@dataclass
class VerifyReport:
    """Outcome of :func:`verify_shards`: one line per problem, each naming the shard (and sample when known)."""

    level: str
    num_shards: int = 0
    num_samples: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def raise_if_failed(self) -> None:
        if self.problems:
            lines = "\n  ".join(self.problems)
            raise ShardError(f"shard verification ({self.level}) found {len(self.problems)} problem(s):\n  {lines}\n"
                             f"Fix: {REGENERATE_HINT}, or train with on_corrupt='skip' to drop the bad samples")


def verify_shards(shard_dir: Path, split: str | None = None, level: VerifyLevel = "full") -> VerifyReport:
    """Check the shards of ``split`` (all when None) against ``index.json``.

    ``level="counts"`` is cheap (a ``stat`` per shard): every indexed shard exists with the indexed byte size.
    It catches missing and truncated shards but not a same-size corruption; those are still caught while
    streaming (per-sample checksums, and each shard's sample count compared against the index).
    ``level="full"`` also hashes each file against its sha256, reads every sample, compares the count and keys
    with the index and verifies each sample with :func:`~scvc_lightning.data.samples.decode_sample` (checksum,
    members, allowed extensions). ``level="none"`` checks nothing.
    """
    if level not in ("none", "counts", "full"):
        raise ShardError(f"verify level must be 'none', 'counts' or 'full', got {level!r}")
    index = load_index(shard_dir)
    report = VerifyReport(level=level)
    if level == "none":
        return report
    for entry in index.entries(split):
        path = index.path(entry)
        report.num_shards += 1
        if not path.is_file():
            report.problems.append(f"shard {path}: listed in the index but missing on disk")
            continue
        size = path.stat().st_size
        if size != entry["num_bytes"]:
            report.problems.append(f"shard {path}: {size} bytes on disk, index says {entry['num_bytes']} "
                                   "(truncated or rewritten)")
            if level == "counts":
                continue
        if level == "counts":
            report.num_samples += entry["num_samples"]
            continue
        if sha256_file(path) != entry["sha256"]:
            report.problems.append(f"shard {path}: sha256 differs from the index (corrupted bytes)")
        keys_read = []
        try:
            for raw in iter_raw_samples(path):
                keys_read.append(raw["__key__"])
                try:
                    decode_sample(raw)
                except SampleError as exc:
                    report.problems.append(str(exc))
        except (tarfile.TarError, EOFError, SampleError) as exc:
            report.problems.append(f"shard {path}: unreadable after sample {keys_read[-1] if keys_read else None!r} "
                                   f"({type(exc).__name__}: {exc})")
        report.num_samples += len(keys_read)
        if len(keys_read) != entry["num_samples"]:
            lost = [k for k in entry.get("keys", []) if k not in set(keys_read)]
            report.problems.append(f"shard {path}: read {len(keys_read)} samples, index says {entry['num_samples']}"
                                   + (f"; lost {lost}" if lost else ""))
    return report

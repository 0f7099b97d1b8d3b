"""The data path's fast readers against their references: tar members against webdataset's tarfile reader, PNG
decoding against Pillow, ``.npy`` decoding against ``np.load``, on shipped shards and on damaged or unusual input.

Each fast reader hands anything unusual to its reference, so for every input the two must agree on what they
yield and on the exception (type and message) they end with.
"""

from __future__ import annotations

import gzip
import io
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from scvc_lightning.data.samples import (SampleError, decode_npy, decode_png, decode_png_reference, encode_npy,
                                         encode_png)
from scvc_lightning.data.shards import (_plain_members, load_index, reference_tar_members, tar_members,
                                        write_shard_atomic)
from shard_factory import make_sample

REPO = Path(__file__).resolve().parents[2]


def _outcome(read, *args) -> tuple[list, str | None]:
    """What a reader yields before it stops, and how it stops (exception type and message, or None)."""
    got = []
    try:
        for item in read(*args):
            got.append(item)
    except Exception as exc:  # noqa: BLE001 - the comparison is the point
        return got, f"{type(exc).__name__}: {exc}"
    return got, None


def _assert_same_members(path: Path) -> tuple[list, str | None]:
    fast, reference = _outcome(tar_members, path), _outcome(reference_tar_members, path)
    assert fast[0] == reference[0], f"{path.name}: members differ"
    assert fast[1] == reference[1], f"{path.name}: ends differ"
    return fast


@pytest.fixture
def small_shard(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    path = tmp_path / "train-0000.tar"
    write_shard_atomic(path, [make_sample(f"s{i:03d}", rng, kind="rollout" if i == 1 else "demo") for i in range(3)],
                       "train")
    return path


def test_shipped_shards_read_identically() -> None:
    index = load_index(REPO / "shards")
    for entry in index.entries()[:3]:
        members, end = _assert_same_members(index.path(entry))
        assert end is None and sum(name.endswith(".checksum.txt") for name, _ in members) == entry["num_samples"]
        with open(index.path(entry), "rb") as stream:  # and the fast path read all of it, handing nothing over
            assert list(_plain_members(stream)) == members


def test_damaged_shards_end_identically(small_shard: Path, tmp_path: Path) -> None:
    data = small_shard.read_bytes()
    with tarfile.open(small_shard) as tar:
        members = tar.getmembers()
    damaged = tmp_path / "damaged.tar"
    ends = set()
    # Truncation at every header start, inside headers and inside data (the reference raises ReadError or ends).
    cuts = sorted({m.offset for m in members} | {m.offset + 100 for m in members}
                  | {m.offset_data + m.size // 2 for m in members} | {0, 1, len(data) - 1024, len(data) - 1})
    for cut in cuts:
        damaged.write_bytes(data[:cut])
        ends.add(_assert_same_members(damaged)[1])
    # A garbled header (bad checksum), a garbled size field with a valid checksum, a zero block mid-archive.
    for member in members[:: max(1, len(members) // 6)]:
        garbled = bytearray(data)
        garbled[member.offset:member.offset + 512] = bytes(np.random.default_rng(member.offset).integers(
            0, 256, 512, dtype=np.uint8))
        damaged.write_bytes(bytes(garbled))
        ends.add(_assert_same_members(damaged)[1])
        zero = bytearray(data)
        zero[member.offset:member.offset + 512] = bytes(512)
        damaged.write_bytes(bytes(zero))
        ends.add(_assert_same_members(damaged)[1])
        bad_size = bytearray(data)
        bad_size[member.offset + 124:member.offset + 136] = b"9999999999\0\0"  # not octal
        header = bytes(bad_size[member.offset:member.offset + 512])
        checksum = 256 + sum(header[:148]) + sum(header[156:])
        bad_size[member.offset + 148:member.offset + 156] = f"{checksum:06o}\0 ".encode()
        damaged.write_bytes(bytes(bad_size))
        ends.add(_assert_same_members(damaged)[1])
    assert any(e and e.startswith("ReadError") for e in ends) and None in ends  # both kinds of end were met


def test_unusual_tars_read_identically(small_shard: Path, tmp_path: Path) -> None:
    with tarfile.open(small_shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]

    def write(path: Path, fmt: int, extra: list[tuple[tarfile.TarInfo, bytes]], position: int = 3) -> Path:
        items = members[:position] + extra + members[position:]
        with tarfile.open(path, "w", format=fmt) as tar:
            for info, payload in items:
                tar.addfile(info, io.BytesIO(payload) if info.isreg() else None)
        return path

    directory = tarfile.TarInfo("somedir")
    directory.type = tarfile.DIRTYPE
    meta = tarfile.TarInfo("__meta__")
    meta.size = 3
    link = tarfile.TarInfo("s000.link.txt")
    link.type, link.linkname = tarfile.SYMTYPE, "s000.meta.json"
    long_name = tarfile.TarInfo("s002." + "x" * 150 + ".txt")  # pax header (PAX) or GNU longname (GNU)
    long_name.size = 5
    cases = [write(tmp_path / "dir.tar", tarfile.USTAR_FORMAT, [(directory, b"")]),
             write(tmp_path / "meta.tar", tarfile.USTAR_FORMAT, [(meta, b"abc")], position=0),
             write(tmp_path / "link.tar", tarfile.USTAR_FORMAT, [(link, b"")]),
             write(tmp_path / "pax.tar", tarfile.PAX_FORMAT, [(long_name, b"hello")], position=len(members)),
             write(tmp_path / "gnu.tar", tarfile.GNU_FORMAT, [(long_name, b"hello")], position=len(members))]
    gz = tmp_path / "compressed.tar"
    gz.write_bytes(gzip.compress(small_shard.read_bytes()))
    empty = tmp_path / "empty.tar"
    empty.write_bytes(b"")
    prefixed = tmp_path / "prefixed.tar"  # a ustar name split into prefix + name
    with tarfile.open(prefixed, "w", format=tarfile.USTAR_FORMAT) as tar:
        info = tarfile.TarInfo("d" * 120 + "/s000.value.npy")
        info.size = 4
        tar.addfile(info, io.BytesIO(b"1234"))
    for path in cases + [gz, empty, prefixed]:
        _assert_same_members(path)
    assert _outcome(tar_members, gz)[0] == _outcome(tar_members, small_shard)[0]  # handed over, then decompressed
    assert _outcome(tar_members, prefixed)[0] == [("d" * 120 + "/s000.value.npy", b"1234")]


# ---- PNG ---------------------------------------------------------------------------------------------------------

def _png(image: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", **save)
    return buf.getvalue()


def _png_of_image(image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return buf.getvalue()


def _decode_outcome(decode, data: bytes):
    try:
        return decode(data)
    except Exception as exc:  # noqa: BLE001
        return re.sub(r"0x[0-9a-f]+", "0x?", f"{type(exc).__name__}: {exc}")  # Pillow names its BytesIO by address


def test_png_decoding_matches_pillow_on_renders_and_edge_cases(monkeypatch) -> None:
    from scvc_lightning.data.shards import iter_raw_samples

    index = load_index(REPO / "shards")
    renders = [raw[name] for entry in index.entries()[:2] for raw in list(iter_raw_samples(index.path(entry)))[:40]
               for name in raw if name.endswith(".png")]
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    edge = [encode_png(rgb), _png(rgb, compress_level=0), _png(rgb, optimize=True), _png(rgb, interlace=1),
            _png(rgb, transparency=(1, 2, 3)),  # RGB with a tRNS chunk: still mode RGB in Pillow
            _png(rng.integers(0, 256, size=(9, 9, 4), dtype=np.uint8)),  # RGBA: refused
            _png(rng.integers(0, 256, size=(9, 9), dtype=np.uint8)),  # grayscale: refused
            _png_of_image(Image.fromarray(rgb).convert("P")),  # palette: refused
            _png(rng.integers(0, 2 ** 16, size=(9, 9), dtype=np.uint16)),
            encode_png(rgb)[:200], b"not a png", encode_png(rgb)[:-20]]
    for data in renders + edge:
        fast, reference = _decode_outcome(decode_png, data), _decode_outcome(decode_png_reference, data)
        if isinstance(reference, str):
            assert fast == reference
        else:
            assert isinstance(fast, np.ndarray) and fast.dtype == np.uint8 and fast.flags.writeable
            assert np.array_equal(fast, reference) and fast.shape == reference.shape
    assert len(renders) >= 2 * 40 * 3
    # The renders really take the fast path (the reference is not consulted for them).
    from scvc_lightning.data import samples

    monkeypatch.setattr(samples, "decode_png_reference", lambda data: pytest.fail("fell back to Pillow"))
    assert all(decode_png(data).shape == (64, 64, 3) for data in renders)
    monkeypatch.undo()
    with pytest.raises(SampleError, match="expected an RGB PNG, got mode 'RGBA'"):
        decode_png(edge[5])


def _npy(array, version=None) -> bytes:
    buf = io.BytesIO()
    if version is None:
        np.save(buf, array, allow_pickle=True)
    else:
        np.lib.format.write_array(buf, np.asanyarray(array), version=version, allow_pickle=True)
    return buf.getvalue()


def test_npy_decoding_matches_numpy() -> None:
    arrays = [np.arange(12, dtype=np.float32).reshape(3, 4), np.arange(6, dtype=">f8").reshape(2, 3),
              np.asfortranarray(np.arange(12.0).reshape(3, 4)), np.float32(2.5) * np.ones(1, np.float32),
              np.array(3.0), np.zeros((0, 7), np.float32), np.arange(5, dtype=np.int64), np.array([True, False])]
    inputs = [encode_npy(a) for a in arrays] + [_npy(a) for a in arrays] + [_npy(arrays[0], version=(2, 0))]
    inputs += [_npy(np.array([{"a": 1}], dtype=object)), encode_npy(arrays[0])[:-3], encode_npy(arrays[0]) + b"xx",
               b"\x93NUMPY\x01\x00\x05\x00{'de", b"junk"]
    for data in inputs * 2:  # twice: the second time the header comes from the cache
        reference = _decode_outcome(lambda d: np.load(io.BytesIO(d), allow_pickle=False), data)
        fast = _decode_outcome(decode_npy, data)
        if isinstance(reference, str):
            assert fast == reference
        else:
            assert fast.dtype == reference.dtype and fast.shape == reference.shape
            assert np.array_equal(fast, reference) and fast.flags.writeable
            assert fast.flags.f_contiguous == reference.flags.f_contiguous
    with pytest.raises(ValueError, match="allow_pickle=False"):
        decode_npy(_npy(np.array([{"a": 1}], dtype=object)))

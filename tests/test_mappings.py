"""``scvc_lightning.mappings``: merging YAML-shaped configs and reading them as dotted keys."""

from __future__ import annotations

from scvc_lightning.mappings import deep_merge, flatten


def test_deep_merge_and_flatten():
    base = {"a": {"b": 1, "c": [1, 2]}, "d": 1}
    merged = deep_merge(base, {"a": {"c": [3], "e": {"f": 2}}, "d": {"g": 1}})
    assert merged == {"a": {"b": 1, "c": [3], "e": {"f": 2}}, "d": {"g": 1}}  # lists and scalars replaced
    merged["a"]["c"].append(4)
    assert base == {"a": {"b": 1, "c": [1, 2]}, "d": 1}  # nothing shared with the inputs
    nested = {"a": {"b": 1, "e": {}}, "l": [{"x": 1}, 2]}
    assert flatten(nested) == {"a.b": 1, "a.e": {}, "l": [{"x": 1}, 2]}
    assert flatten(nested, lists=True) == {"a.b": 1, "a.e": {}, "l.0.x": 1, "l.1": 2}

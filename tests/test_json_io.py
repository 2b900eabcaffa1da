"""json_io.write_json: the one writer of the project's JSON files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fastmvs_cli.json_io import write_json


def test_write_json_makes_values_json_ready(tmp_path):
    data = {"nan": math.nan, "inf": np.float32(np.inf), "within": {0.01: 0.5, 0.005: np.float64(0.25)},
            "n": np.int64(3), "flag": np.bool_(True), "shape": (2, 3), "xyz": np.arange(3.0), "path": Path("a/b")}
    out = write_json(tmp_path / "r.json", data)
    text = out.read_text()
    assert text.endswith("\n") and "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"nan": None, "inf": None, "within": {"0.01": 0.5, "0.005": 0.25}, "n": 3,
                                "flag": True, "shape": [2, 3], "xyz": [0.0, 1.0, 2.0], "path": "a/b"}


def test_a_write_cut_short_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    """A disk that fills up half-way through the text: the old file stays whole, the error names it."""
    import errno

    from fastmvs_cli.errors import FastMVSError

    path = write_json(tmp_path / "settings.json", {"a": 1})
    real = Path.write_text

    def half_then_full(self, text, *a, **k):
        real(self, text[: len(text) // 2], *a, **k)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", half_then_full)
    with pytest.raises(FastMVSError, match="settings.json"):
        write_json(path, {"a": 2, "b": list(range(100))})
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["settings.json"]

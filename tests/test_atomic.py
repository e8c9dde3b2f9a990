"""The ground floor's output checks and JSON normaliser (the writers: tests/test_io_safety.py)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from dvcpipe.atomic import check_output_dir, json_plain, json_safe, replaced_dir, write_json
from dvcpipe.errors import InputError


def test_check_output_dir(tmp_path):
    check_output_dir(tmp_path)
    check_output_dir(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match=r"^output .*file exists and is not a directory$"):
        check_output_dir(tmp_path / "file")
    with pytest.raises(InputError, match="exists and is not a directory"), \
            replaced_dir(tmp_path / "file", overwrite=True):
        pass


def test_json_plain_is_what_the_file_reads_back(tmp_path):
    data = {"window": (32, 32, 32), 2: np.float32(0.5), "sd": float("nan"),
            "path": Path("a/b"), "grid": np.arange(3), "flags": {True}}
    plain = json_plain(data)
    assert plain == json.loads(write_json(tmp_path / "x.json", data).read_text())
    assert plain == {"window": [32, 32, 32], "2": 0.5, "sd": None, "path": "a/b",
                     "grid": [0, 1, 2], "flags": [True]}
    assert json_safe({"x": [1.5, math.inf]}) == json_plain({"x": [1.5, math.inf]})

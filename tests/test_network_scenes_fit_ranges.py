"""The one fit-range check every decay scene's parameters go through."""

from __future__ import annotations

import pytest

from dvcpipe.errors import InputError
from dvcpipe.network.scenes import circle, ellipse, fixed_circle, sphere, two_cells


@pytest.mark.parametrize(("scene", "kw", "match"), [
    (circle, {"fit_range": (2.0, 60.0)}, r"fit_range must satisfy 1 <= lo < hi <= outer_ratio"),
    (circle, {"finite_fit_range": (0.5, 3.0)}, r"finite_fit_range must satisfy 1 <="),
    (fixed_circle, {"fit_range": (5.0, 4.0)}, r"fit_range must satisfy"),
    (ellipse, {"fit_range": (2.0, 8.0)}, r"fit_range must satisfy a1/a \(2\) < lo"),
    (sphere, {"finite_fit_range": (2.0, 11.0)}, r"finite_fit_range .* <= box_ratio/2 \(10\)"),
    (two_cells, {"fit_range": (0.5, 4.0)}, r"fit_range .* <= size/2 \(10\)"),
    (circle, {"fit_range": (2.0,)}, r"fit_range must be a pair \(lo, hi\)"),
    (circle, {"finite_fit_range": ("2", 3.0)}, r"finite_fit_range must be a pair"),
])
def test_bad_fit_range_is_an_input_error_naming_it(scene, kw, match):
    with pytest.raises(InputError, match=match):
        scene.Params(**kw)


@pytest.mark.parametrize(("scene", "kw", "lo", "hi"), [
    (circle, {"outer_ratio": 50.0}, 1.0, 50.0),
    (sphere, {"box_ratio": 20.0}, 1.0, 10.0),
    (two_cells, {"size": 20.0}, 1.0, 10.0),
    (ellipse, {"aspect": 4.0, "outer_ratio": 50.0}, 2.000001, 50.0),
])
def test_ranges_on_their_bounds_are_accepted(scene, kw, lo, hi):
    scene.Params(**kw, fit_range=(lo, hi), finite_fit_range=(lo, hi))
    with pytest.raises(InputError):
        scene.Params(**kw, fit_range=(lo, hi * 1.001))

"""`dvcpipe.dvc.Settings`: presets and overrides, physical units, the window chosen from the
data, and clear errors for volumes too small for the settings.

The automatic window is the smallest near-cubic (µm) window whose predicted random error
(Cramér–Rao bound x the measured efficiency) meets the target; the tests check the rule's
consequences (more noise -> larger window, more texture -> smaller) and that a correlation
with it meets its own prediction on a synthetic translation.
"""

import numpy as np
import pytest

from dvcpipe import synthetic as sy
from dvcpipe.dvc import (
    MIN_GRID_POINTS,
    MIN_WINDOW,
    PRESETS,
    ResolvedSettings,
    Settings,
    WindowChoice,
    correlate,
    describe_presets,
)
from dvcpipe.dvc import engine as _engine
from dvcpipe.dvc.settings import AUTO_GRID_POINTS, AUTO_MIN_EDGE, grid_points
from dvcpipe.errors import InputError


def _volume(shape, vs, *, psf=1.0, photons=200.0, density=0.05, seed=0):
    fib = sy.fibre_network(shape, vs, density=density, seed=seed)
    return fib, sy.render(fib, shape, vs, psf_sigma_um=psf, photons=photons, seed=seed + 1)


@pytest.fixture(scope="module")
def iso():
    return _volume((40, 56, 56), (1.0, 1.0, 1.0))


# ------------------------------------------------------------------ presets and overrides

def test_from_preset_overrides_and_defaults():
    s = Settings.from_preset("accurate", refine="hybrid", window_um=8.0, tolerance=None)
    assert s.interpolation == PRESETS["accurate"]["interpolation"] == "quintic"
    assert s.refine == "hybrid" and s.window_um == 8.0 and s.window is None
    assert s.tolerance == PRESETS["accurate"]["tolerance"]  # None keeps the preset's value
    assert s.preset == "accurate"
    # Every preset leaves window and spacing automatic; their targets differ.
    for name in PRESETS:
        p = Settings.from_preset(name)
        assert p.window is p.spacing is p.window_um is p.spacing_um is None
    targets = [Settings.from_preset(n).target_error for n in ("fast", "balanced", "accurate")]
    assert targets == sorted(targets, reverse=True)
    # Voxel triples are normalised; a frozen object.
    t = Settings.from_preset("fast", window=12, spacing=(3, 6, 6))
    assert t.window == (12, 12, 12) and t.spacing == (3, 6, 6)
    with pytest.raises(AttributeError):
        t.window = (8, 8, 8)
    # A unit given replaces the other unit's value; with_overrides checks like the
    # original, from a mapping or keywords, None keeping a value.
    um = t.with_overrides(window_um=5.0)
    assert um.window_um == 5.0 and um.window is None and um.spacing == (3, 6, 6)
    assert um.with_overrides({"spacing_um": 2.0, "tolerance": None}).spacing is None
    assert um.with_overrides({}) is um and um.tolerance == t.tolerance
    with pytest.raises(InputError, match="not both"):
        t.with_overrides(window=8, window_um=5.0)
    with pytest.raises(InputError, match=r"unknown setting\(s\) \['preset', 'windw'\]; "
                       r"choose from \[.*'window'"):
        t.with_overrides({"windw": 8}, preset="fast")
    with pytest.raises(InputError, match="mapping"):
        t.with_overrides([("window", 8)])
    text = describe_presets()
    for name in PRESETS:
        assert f"{name}: target {PRESETS[name]['target_error']:g} voxel" in text


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"window": MIN_WINDOW - 1}, f"at least {MIN_WINDOW}"),
        ({"window": (8, 8)}, "three ints"),
        ({"window": 8.5}, "whole voxels"),
        ({"spacing": 0}, "spacing must be at least 1"),
        ({"window": 8, "window_um": 8.0}, "not both"),
        ({"window_um": -2.0}, "window_um"),
        ({"spacing_um": "wide"}, "spacing_um"),
        ({"target_error": 0.0}, "target_error"),
        ({"passes": (2,)}, "passes"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"tolerance": -1e-3}, "tolerance"),
        ({"interpolation": "spline"}, "interpolation"),
        ({"subpixel": "centroid"}, "subpixel"),
        ({"min_quality": 2.0}, "min_quality"),
        ({"min_coverage": 1.5}, "min_coverage"),
        ({"refine": "newton"}, "refine"),
        ({"presmooth": (1.0, 2.0)}, "presmooth"),
        ({"windw": 8}, r"unknown setting\(s\) \['windw'\]"),
    ],
)
def test_bad_settings_are_input_errors(overrides, message):
    with pytest.raises(InputError, match=message):
        Settings.from_preset("balanced", **overrides)


def test_unknown_preset():
    with pytest.raises(InputError, match="unknown preset 'best'"):
        Settings.from_preset("best")


# --------------------------------------------------------------------- physical units

def test_anisotropic_voxels_give_near_cubic_windows_in_um():
    vs = (1.0, 0.4, 0.4)
    shape = (40, 160, 160)  # 40 x 64 x 64 µm
    _, ref = _volume(shape, vs, psf=(1.2, 0.4, 0.4))
    resolved, choice = Settings().resolve(ref, vs)
    wz, wy, wx = resolved.window
    assert choice.source == "automatic" and wy == wx
    # Near-cubic in µm: the edges agree within one voxel of the coarse axis.
    assert abs(wz * vs[0] - wy * vs[1]) <= vs[0]
    assert wz >= AUTO_MIN_EDGE
    assert resolved.spacing == tuple(max(1, round(w / 2)) for w in resolved.window)
    assert choice.grid_shape == tuple(grid_points(n, w, s) for n, w, s in zip(
        shape, resolved.window, resolved.spacing, strict=True))
    assert min(choice.grid_shape) >= MIN_GRID_POINTS
    # Given in µm: per axis round(value / voxel size); the spacing likewise.
    given, c = Settings(window_um=8.0, spacing_um=3.0).resolve(ref, vs)
    assert given.window == (8, 20, 20) and given.spacing == (3, 8, 8) and c.source == "µm"
    assert c.window_um == pytest.approx((8.0, 8.0, 8.0))
    # The choice prints as two lines naming the window, the error and the target.
    lines = str(choice).splitlines()
    assert len(lines) == 2 and "automatic" in lines[0] and "target 0.02" in lines[1]


# --------------------------------------------------------------- the window from the data

def test_automatic_window_grows_with_noise_and_shrinks_with_texture():
    shape, vs = (48, 64, 64), (1.0, 1.0, 1.0)
    edges = {}
    # Fewer photons: more noise for the same texture. A sharper PSF: more texture (intensity
    # gradients) for the same photons.
    for label, kw in {"bright": {}, "dim": {"photons": 50.0},
                      "sharp": {"psf": 0.7}}.items():
        _, ref = _volume(shape, vs, **kw)
        resolved, choice = Settings().resolve(ref, vs)
        assert choice.met, choice
        edges[label] = resolved.window[0]
    assert edges["dim"] > edges["bright"] > edges["sharp"]


def test_mask_leaves_its_subsets_out_of_the_prediction(iso):
    _, ref = iso
    _, free = Settings(window=12).resolve(ref, (1.0, 1.0, 1.0))
    mask = np.zeros(ref.shape, bool)
    mask[:, :, :30] = True
    _, masked = Settings(window=12).resolve(ref, (1.0, 1.0, 1.0), mask=mask)
    assert 0 < masked.n_subsets < free.n_subsets


def test_volume_too_small_names_the_option():
    vs = (2.0, 1.0, 1.0)
    ref = np.random.default_rng(0).normal(100, 5, (48, 128, 128)).astype(np.float32)
    # The old default (window 32, spacing 16) leaves 2 points along z of 48 voxels.
    with pytest.raises(InputError, match=r"window 32 voxels and spacing 16 leave 2 grid "
                       r"point\(s\) along z of a 48 voxel volume.*use --window 16 or smaller"):
        Settings(window=32, spacing=16).resolve(ref, vs)
    with pytest.raises(InputError, match=r"along z.*use --window-um 48 or smaller"):
        Settings(window_um=64.0).resolve(ref, vs)
    with pytest.raises(InputError, match="--spacing"):
        Settings(window=8, spacing=30).resolve(ref, vs)
    # Too thin for the smallest automatic window: the message gives a window that fits.
    thin = ref[:10]
    with pytest.raises(InputError, match=r"automatic window is at least 8 voxels; use "
                       r"--window 5 or smaller"):
        Settings().resolve(thin, vs)
    # correlate raises the same before any work.
    with pytest.raises(InputError, match="--window"):
        correlate(ref, ref, voxel_size=vs, window=32, spacing=16)


def test_automatic_run_recovers_a_translation_and_meets_its_prediction(iso):
    fib, ref = iso
    shape, vs = ref.shape, (1.0, 1.0, 1.0)
    shift = (0.35, -0.6, 0.2)
    dfm = sy.render(fib, shape, vs, psf_sigma_um=1.0, photons=200.0, seed=7,
                    displacement=sy.translation(shift))
    res = correlate(ref, dfm, voxel_size=vs)
    choice = res.info["settings"]["choice"]
    assert isinstance(choice, WindowChoice) and choice.source == "automatic" and choice.met
    assert res.settings.window == choice.window and res.settings.spacing == choice.spacing
    assert res.settings.window_um == choice.window_um and res.settings.voxel_size == vs
    assert res.voxel_size == vs and res.volume_shape == shape
    assert set(res.info["settings"]) == {"window_um", "spacing_um", "passes_windows",
                                         "initial", "masked", "workers", "choice"}
    assert res.converged and res.valid.mean() > 0.9 and min(res.shape) >= MIN_GRID_POINTS
    err = (res.u - np.array(shift)[:, None, None, None])[:, res.valid]
    # Bias (the mean over points) within 0.01 voxel as in test_dvc_engine. The prediction
    # is an upper estimate (EFFICIENCY is the top of the measured range): measured random
    # error (worst axis) 0.47-0.98 of it in docs/dvc.md's calibration; 10 % above allows
    # the scatter of an RMS over ~300 points, 0.3 catches a prediction far too pessimistic.
    assert np.abs(err.mean(axis=1)).max() < 0.01
    random = float(np.max(err.std(axis=1)))
    assert 0.3 * choice.predicted_error < random < 1.1 * choice.predicted_error
    # Settings object and keyword arguments give the same run; workers=1 the same numbers.
    again = correlate(ref, dfm, voxel_size=vs, settings=Settings.from_preset("balanced"),
                      workers=1)
    np.testing.assert_array_equal(again.u, res.u)
    assert again.info["settings"]["workers"] == 1


def test_settings_and_keywords_combine():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(24, 24, 24)).astype(np.float32)
    vs = (1.0, 1.0, 1.0)
    with pytest.raises(InputError, match=r"settings must be a dvcpipe\.dvc\.Settings or a "
                       r"preset name, got dict"):
        correlate(a, a, voxel_size=vs, settings={"window": 8})
    with pytest.raises(InputError, match="workers"):
        correlate(a, a, voxel_size=vs, window=8, workers=0)
    with pytest.raises(InputError, match=r"unknown setting\(s\) \['preset'\]"):
        correlate(a, a, voxel_size=vs, window=8, preset="fast")
    res = correlate(a, a, voxel_size=vs, settings=Settings.from_preset("fast", window=12),
                    window=8, max_iterations=1)
    assert res.settings.window == (8, 8, 8) and res.settings.interpolation == "linear"
    assert res.settings.preset == "fast" and res.settings.max_iterations == 1
    # A preset by name, a window in µm replacing the preset's automatic one.
    named = correlate(a, a, voxel_size=(2.0, 1.0, 1.0), settings="accurate", window_um=8.0,
                      max_iterations=1)
    assert named.settings.window == (4, 8, 8) and named.settings.interpolation == "quintic"
    assert named.info["settings"]["window_um"] == 8.0


def test_compile_notice_only_when_kernels_are_not_cached(monkeypatch, capsys):
    # Compiled in this process by now: nothing to announce.
    _engine._warm_up()
    assert _engine._kernels_cached()
    monkeypatch.setattr(_engine, "_compile_notice_given", False)
    _engine._warm_up()
    assert "compiling" not in capsys.readouterr().err
    monkeypatch.setattr(_engine, "_kernels_cached", lambda: False)
    _engine._warm_up()
    _engine._warm_up()
    err = capsys.readouterr().err
    assert err.count("compiling DVC kernels (first run only, about") == 1


def test_field_voxel_size_and_volume_shape_are_optional_and_checked():
    from dvcpipe.dvc import DisplacementField

    parts = {"grid": (np.arange(2.0),) * 3, "u": np.zeros((3, 2, 2, 2)),
             "quality": np.ones((2, 2, 2)), "valid": np.ones((2, 2, 2), bool)}
    bare = DisplacementField(**parts)
    assert bare.voxel_size is None and bare.volume_shape is None
    full = DisplacementField(**parts, voxel_size=[2, 1, 1], volume_shape=np.array([8, 9, 9]))
    assert full.voxel_size == (2.0, 1.0, 1.0) and full.volume_shape == (8, 9, 9)
    with pytest.raises(ValueError, match="voxel size"):
        DisplacementField(**parts, voxel_size=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="volume_shape"):
        DisplacementField(**parts, volume_shape=(8, 9))
    # The resolved settings carry the voxel size; a second, different one is an error.
    rs = ResolvedSettings.from_record({"window": 8, "spacing": 4, "voxel_size": (2, 1, 1)})
    typed = DisplacementField(**parts, settings=rs)
    assert typed.voxel_size == (2.0, 1.0, 1.0) and typed.settings is rs
    with pytest.raises(ValueError, match="differs"):
        DisplacementField(**parts, voxel_size=(1, 1, 1), settings=rs)
    with pytest.raises(ValueError, match="ResolvedSettings"):
        DisplacementField(**parts, settings={"window": 8})


def test_automatic_window_warns_when_the_volume_caps_it():
    # Dim, blurred and thin along z: the target needs more than the 3 grid points allow.
    shape, vs = (20, 64, 64), (1.0, 1.0, 1.0)
    _, ref = _volume(shape, vs, psf=1.5, photons=5.0)
    resolved, choice = Settings().resolve(ref, vs)
    assert not choice.met and "target NOT met" in choice.reason
    assert grid_points(shape[0], resolved.window[0], resolved.spacing[0]) >= MIN_GRID_POINTS
    assert choice.predicted_error > choice.target_error
    with pytest.warns(UserWarning, match="target NOT met"):
        correlate(ref, ref, voxel_size=vs, max_iterations=1)


def test_max_window_um_caps_the_automatic_window_below_its_floor():
    # 2.5 µm z voxels: the automatic floor of AUTO_MIN_EDGE voxels is 20 µm along z.
    shape, vs = (24, 96, 96), (2.5, 0.7, 0.7)
    _, ref = _volume(shape, vs, psf=(1.5, 0.6, 0.6))
    free, _ = Settings().resolve(ref, vs)
    assert free.window[0] == AUTO_MIN_EDGE
    capped, choice = Settings(max_window_um=12.5).resolve(ref, vs)
    # Per axis at most floor(12.5 µm / voxel): 5 along z, 17 in-plane, near-cubic.
    assert capped.window[0] == 5 and max(capped.window[1:]) <= 17
    assert capped.spacing == tuple(max(1, round(w / 2)) for w in capped.window)
    assert choice.source == "automatic"
    # Below MIN_WINDOW voxels along z the cap stops there; the target then fails and the
    # reason names the cap.
    tight, c = Settings(max_window_um=4.0).resolve(ref, vs)
    assert tight.window == (MIN_WINDOW, 5, 5)
    assert not c.met and "capped at 4 µm (max_window_um)" in c.reason
    # A given window ignores the cap; a cap must be positive.
    given, _ = Settings(max_window_um=4.0, window=(6, 20, 20)).resolve(ref, vs)
    assert given.window == (6, 20, 20)
    with pytest.raises(InputError, match="max_window_um"):
        Settings(max_window_um=0.0)


def test_resolved_settings_in_um_and_back():
    rs = ResolvedSettings.from_record({"window": [6, 20, 20], "spacing": [3, 10, 10],
                                       "voxel_size": [2.5, 0.7, 0.7], "refine": "hybrid",
                                       "preset": "fast", "choice": "ignored"})
    assert rs.window_um == pytest.approx((15.0, 14.0, 14.0))
    assert rs.spacing_um == pytest.approx((7.5, 7.0, 7.0))
    # Half a window plus a grid spacing: the box a sample between grid points depends on.
    assert rs.clearance_box_um == pytest.approx((15.0, 14.0, 14.0))
    # Unrecorded settings are the defaults; as Settings, the window is given in voxels.
    assert rs.passes == Settings().passes and rs.refine == "hybrid"
    back = rs.as_settings()
    assert back.window == rs.window and back.window_um is None and back.preset == "fast"
    _, ref = _volume((24, 48, 48), (2.5, 0.7, 0.7))
    again, _ = back.resolve(ref, rs.voxel_size)
    assert again == rs
    with pytest.raises(InputError, match="needs spacing, voxel_size"):
        ResolvedSettings.from_record({"window": 8})


def test_room_caps_the_automatic_window():
    shape, vs = (24, 96, 96), (2.5, 0.7, 0.7)
    _, ref = _volume(shape, vs, psf=(1.5, 0.6, 0.6))
    free, _ = Settings().resolve(ref, vs)
    seen = []

    def room(candidate):
        seen.append(candidate.window)
        assert candidate.spacing == tuple(max(1, round(w / 2)) for w in candidate.window)
        return max(candidate.window_um) <= 12.6

    capped, choice = Settings().resolve(ref, vs, room=room)
    assert seen[0] == free.window and max(free.window_um) > 12.6
    # The cap is lowered by one finest voxel (0.7 µm) at a time from the free window's
    # largest edge; the window chosen under it passes.
    assert capped.max_window_um == pytest.approx(max(free.window_um) - 0.7 * (
        round((max(free.window_um) - capped.max_window_um) / 0.7)))
    assert max(capped.window_um) <= 12.6 and capped.window == choice.window
    assert capped == Settings(max_window_um=capped.max_window_um).resolve(ref, vs)[0]
    # Nothing passes: the first choice stays. A given window or cap is left alone.
    assert Settings().resolve(ref, vs, room=lambda c: False)[0] == free
    given = Settings(window=(6, 20, 20)).resolve(ref, vs, room=lambda c: 1 / 0)[0]
    assert given.window == (6, 20, 20) and given.max_window_um is None
    cap = Settings(max_window_um=15.0).resolve(ref, vs, room=lambda c: 1 / 0)[0]
    assert cap.max_window_um == 15.0


def test_automatic_window_leaves_five_points_where_the_volume_allows():
    # 40 voxels along z hold 5 grid points for windows up to 13 voxels: dim images ask for
    # more, and the cap keeps 5 (the 3-point fallback is the test above).
    shape, vs = (40, 64, 64), (1.0, 1.0, 1.0)
    _, ref = _volume(shape, vs, psf=1.5, photons=5.0)
    resolved, choice = Settings().resolve(ref, vs)
    assert not choice.met
    assert choice.grid_shape[0] == AUTO_GRID_POINTS
    assert resolved.window[0] == max(w for w in range(1, 41)
                                     if grid_points(40, w, max(1, round(w / 2)))
                                     >= AUTO_GRID_POINTS)

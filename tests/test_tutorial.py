"""docs/tutorial.md runs as written: every ```python block, in order, in an empty directory."""

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "tutorial.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)


def code_blocks(text: str) -> list[str]:
    """The tutorial's code blocks; all of them must be Python so that all of them run."""
    blocks = FENCE.findall(text)
    languages = {lang for lang, _ in blocks}
    assert languages == {"python"}, f"non-Python fences in {TUTORIAL.name}: {languages}"
    return [code for _, code in blocks]


def test_fences_are_found():
    text = "a\n```python\nx = 1\n```\nb\n```python\ny = 2\n```\n"
    assert code_blocks(text) == ["x = 1\n", "y = 2\n"]


def test_tutorial_runs_and_writes_what_it_promises(tmp_path, monkeypatch):
    blocks = code_blocks(TUTORIAL.read_text(encoding="utf-8"))
    assert len(blocks) >= 8
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__tutorial__", "ROOT": str(ROOT)}
    for i, code in enumerate(blocks, start=1):
        exec(compile(code, f"{TUTORIAL.name} block {i}", "exec"), namespace)

    promised = ["timelapse.ome.tif", "run.zarr", "run_api.zarr",
                "fits/fits.csv", "fits/profiles.csv", "fits/decay.png", "fits/field.png",
                "fits/config.resolved.json", "several/fits.csv", "several/decay.png",
                *[f"several/cells/{c}/{f}" for c in ("c1", "gel_a", "gel_b")
                  for f in ("profiles.csv", "field.png")]]
    missing = [p for p in promised if not (tmp_path / p).exists()]
    assert not missing, missing
    for png in ("fits/decay.png", "several/decay.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"

    # What the text claims about the numbers. The synthetic field has n = 0.5 exactly; the
    # tutorial says the recovered n is within a few hundredths (the e2e bound is 0.05).
    fits = namespace["fits"]
    assert list(fits["cell"].astype(str)) == ["1"] and bool(fits["ok"].iloc[0])
    assert abs(float(fits["n"].iloc[0]) - 0.5) < 0.05
    # The API run and the CLI run are the same correlation of the same data.
    cli, api = namespace["fields"], namespace["api_fields"]
    # Same process, same inputs and settings: equal up to float32 round-off (NaN where the
    # cell is, in both).
    for a, b in zip(cli, api, strict=True):
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-6)
    # Several cells: the real one recovers n and is ok; the made-up points in the gel have
    # no field of their own once the real cell's is subtracted, so their fits are refused,
    # as the text says.
    several = namespace["several"].set_index("cell")
    assert list(several.index) == ["c1", "gel_a", "gel_b"]
    assert abs(float(several.loc["c1", "n"]) - 0.5) < 0.05 and several.loc["c1", "ok"]
    assert not several.loc[["gel_a", "gel_b"], "ok"].any()
    assert (several.loc[["gel_a", "gel_b"], "reason"] ==
            "1 point(s); a fit needs at least 3").all()
    # Bundled data: the published n = 0.52 (docs/decay.md).
    assert round(namespace["n_data"], 2) == 0.52
    # Microbuckling lowers the model's n, as the text says.
    assert namespace["model_n"][0.1] < namespace["model_n"][1.0]

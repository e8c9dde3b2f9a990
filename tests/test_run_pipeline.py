"""`run_pipeline` / `dvcpipe run`: dispatch on kind, path resolution, errors that name keys."""

import json
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pytest

from dvcpipe.cli import main
from dvcpipe.errors import InputError
from dvcpipe.pipelines import known_kinds, load_pipeline, run_pipeline


@dataclass(frozen=True)
class _Inner:
    data: Path
    scale: float = 1.0


@dataclass(frozen=True)
class _ProbeConfig:
    inner: _Inner
    kind: str = "probe"
    files: list[Path] = field(default_factory=list)


@pytest.fixture
def probe_kind(monkeypatch):
    """A throwaway kind ``probe`` that records what it was given and writes one file."""
    calls = []

    def run(config, out_dir, *, overwrite, scheduler, workers, progress):
        calls.append(dict(config=config, overwrite=overwrite, scheduler=scheduler,
                          workers=workers, progress=progress))
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "out.txt").write_text(config.inner.data.read_text())
        return {"scale": config.inner.scale}

    module = types.ModuleType("dvcpipe.pipelines.probe")
    module.Config = _ProbeConfig
    module.run = run
    monkeypatch.setitem(sys.modules, "dvcpipe.pipelines.probe", module)
    return calls


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_dispatch_resolves_relative_paths(tmp_path, probe_kind):
    _write(tmp_path / "cfg" / "data" / "in.txt", "hello")
    toml = _write(tmp_path / "cfg" / "p.toml", 'kind = "probe"\nfiles = ["a", "/abs/b"]\n'
                  '[inner]\ndata = "data/in.txt"\nscale = 2\n')
    out = tmp_path / "out"
    summary = run_pipeline(toml, out, workers=3, progress=False)
    assert summary == {"scale": 2.0}
    cfg = probe_kind[0]["config"]
    # Relative to the TOML's directory, not the current one.
    assert cfg.inner.data == (tmp_path / "cfg" / "data" / "in.txt").resolve()
    assert cfg.files == [(tmp_path / "cfg" / "a").resolve(), Path("/abs/b")]
    assert probe_kind[0]["workers"] == 3 and probe_kind[0]["progress"] is False
    assert (out / "out.txt").read_text() == "hello"
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert resolved == {"inner": {"data": str(cfg.inner.data), "scale": 2.0},
                        "kind": "probe", "files": [str(p) for p in cfg.files]}


def test_runs_the_decay_kind(tmp_path, bundled_table_path):
    toml = _write(tmp_path / "d.toml", f'kind = "decay"\ninput = "{bundled_table_path}"\n'
                  '[fit]\nn_boot = 20\n')
    out = tmp_path / "out"
    summary = run_pipeline(toml, out, progress=False)
    # The bundled table's published mean power (SPEC section 1), as the decay tests pin it.
    assert round(summary["n_mean"], 2) == 0.52
    assert len(pd.read_csv(out / "fits.csv")) == 6
    assert json.loads((out / "config.resolved.json").read_text())["fit"]["n_boot"] == 20


@pytest.mark.parametrize("body, message", [
    ('kind = "decay"\ninput = "x.csv"\n[fit]\nmethd = "log"\n',
     r"unknown key 'fit\.methd' \(did you mean 'fit\.method'\?\)"),
    ('kind = "decay"\ninput = "x.csv"\n[fit]\nnoise_sd = "small"\n',
     r"'fit\.noise_sd' must be a number"),
    ('input = "x.csv"\n', r"missing required key 'kind'"),
    ('kind = "decya"\n', r"unknown pipeline kind 'decya'; known: .*decay"),
    ('kind = "config"\n', r"unknown pipeline kind 'config'"),
    ('kind = 3\n', r"'kind' must be a pipeline name"),
    ('kind = "experiment"\n[input]\nstacks = []\n[paths]\nlenght_um = 5\n',
     r"unknown key 'paths\.lenght_um' \(did you mean 'paths\.length_um'\?\)"),
    ('kind = "experiment"\n[input]\nstacks = ["a.tif"]\n[paths]\nn_paths = 2.5\n',
     r"'paths\.n_paths' must be an integer"),
    ('kind = "experiment"\n[input]\nstacks = ["a.tif"]\n[[cells]]\ncentre = [1, 2]\n',
     r"'cells\[0\]\.centre' must have 3 items"),
    ('kind = "decay"\ninput = \n', r"not valid TOML"),
])
def test_bad_files_name_the_key_and_write_nothing(tmp_path, body, message):
    toml = _write(tmp_path / "bad.toml", body)
    out = tmp_path / "out"
    with pytest.raises(InputError, match=message):
        run_pipeline(toml, out)
    assert not out.exists()


def test_known_kinds_lists_modules():
    kinds = known_kinds()
    assert "decay" in kinds and "experiment" in kinds and "config" not in kinds


def test_load_pipeline_only_validates(tmp_path):
    toml = _write(tmp_path / "e.toml", 'kind = "experiment"\n[input]\nstacks = ["s/t0.tif"]\n')
    module, cfg = load_pipeline(toml)
    assert module.__name__ == "dvcpipe.pipelines.experiment"
    assert cfg.input.stacks == [(tmp_path / "s" / "t0.tif").resolve()]
    assert cfg.paths.n_paths == 8 and cfg.paths.length_um is None  # the documented defaults


def test_cli_run(tmp_path, probe_kind, capsys, monkeypatch):
    _write(tmp_path / "in.txt", "x")
    toml = _write(tmp_path / "p.toml", 'kind = "probe"\n[inner]\ndata = "in.txt"\n')
    assert main(["run", str(toml), "--out", str(tmp_path / "o"), "--workers", "2",
                 "--no-progress"]) == 0
    assert '"scale": 1.0' in capsys.readouterr().out
    assert probe_kind[0]["workers"] == 2 and probe_kind[0]["progress"] is False
    # Default output directory: results/<stem> under the current directory.
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(toml)]) == 0
    assert (tmp_path / "results" / "p" / "out.txt").exists()


def test_cli_run_bad_input_exits_2(tmp_path, capsys):
    toml = _write(tmp_path / "p.toml", 'kind = "decay"\ninput = "x.csv"\ncolour = 1\n')
    assert main(["run", str(toml), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'colour'" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
    assert main(["run", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_run_pipeline_takes_a_validated_config_and_writes_the_resolved_file(tmp_path):
    from dvcpipe.pipelines import pipeline_module
    from dvcpipe.pipelines import simulate as kind
    from dvcpipe.pipelines.config import from_mapping

    config = from_mapping(kind.Config, {
        "kind": "simulate", "scene": "tension",
        "params": {"size": 8, "connectivity": 8.0, "strains": [0.001]},
        "sweep": {"rho": [1.0]}, "plot": {"x": "rho"}})
    assert pipeline_module(config) is kind
    out = tmp_path / "out"
    summary = run_pipeline(config, out, workers=1, progress=False)
    assert summary["runs"] == 1 and summary["unconverged"] == 0
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert resolved["scene"] == "tension" and resolved["sweep"] == {"rho": [1.0]}
    # The kind itself no longer writes it: only run_pipeline does.
    kind.run(config, tmp_path / "direct", workers=1, progress=False)
    assert not (tmp_path / "direct" / "config.resolved.json").exists()
    with pytest.raises(InputError, match="kind"):
        run_pipeline({"kind": "simulate"}, tmp_path / "bad")


def test_run_pipeline_passes_kind_options_to_the_kind(tmp_path, bundled_table_path):
    # The decay kind fits a table handed over in memory (as `dvcpipe decay` builds one from
    # a displacement result) instead of reading its input: one cell only, so 1 fit row.
    from dvcpipe.io import read_decay_table
    from dvcpipe.pipelines import decay
    from dvcpipe.pipelines.config import from_mapping

    table = read_decay_table(bundled_table_path)
    one = table[table["cell"] == table["cell"].iloc[0]]
    config = from_mapping(decay.Config, {"kind": "decay", "input": str(bundled_table_path),
                                         "fit": {"n_boot": 20}})
    out = tmp_path / "out"
    run_pipeline(config, out, progress=False, table=one, echo=False)
    assert len(pd.read_csv(out / "fits.csv")) == 1
    assert json.loads((out / "config.resolved.json").read_text())["fit"]["n_boot"] == 20

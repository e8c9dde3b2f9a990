"""The run directory: free for its outputs, finished for a configuration, its one writer."""

import json
from dataclasses import dataclass, field

import pytest

from dvcpipe.errors import InputError
from dvcpipe.fit import FitOptions
from dvcpipe.io.tables import read_decay_table
from dvcpipe.pipelines import RESOLVED_CONFIG, RunDirectory, decay, run_pipeline


@dataclass(frozen=True)
class _Config:
    kind: str = "probe"
    sizes: tuple[int, ...] = (1, 2)
    noise: dict = field(default_factory=lambda: {"method": "roughness"})


def _resolve(config, summary):
    """A kind that records what its run measured (the noise) in place of what it asked."""
    return _Config(kind=config.kind, sizes=config.sizes, noise=summary["noise"])


def test_check_free(tmp_path):
    run_dir = RunDirectory(tmp_path / "new")
    run_dir.check_free(["a.csv"], overwrite=False)      # need not exist yet
    run_dir.path.mkdir()
    (run_dir.path / "a.csv").write_text("x")
    run_dir.check_free()
    run_dir.check_free(["b.csv"])
    run_dir.check_free(["a.csv"], overwrite=True)
    with pytest.raises(InputError, match=r"output exists: .*a\.csv .*--overwrite"):
        run_dir.check_free(["a.csv"])
    with pytest.raises(InputError, match="exists and is not a directory"):
        RunDirectory(run_dir.path / "a.csv").check_free()


def test_finished_is_the_record_of_this_very_configuration(tmp_path):
    run_dir = RunDirectory(tmp_path)
    assert not run_dir.finished(_Config())                      # nothing recorded
    assert run_dir.write_resolved(_Config()) == tmp_path / RESOLVED_CONFIG
    assert json.loads((tmp_path / RESOLVED_CONFIG).read_text())["sizes"] == [1, 2]
    assert run_dir.finished(_Config())
    assert not run_dir.finished(_Config(sizes=(1, 3)))
    assert run_dir.finished(_Config(), needs=[RESOLVED_CONFIG])
    assert not run_dir.finished(_Config(), needs=["fits.csv"])
    (tmp_path / RESOLVED_CONFIG).write_text('{"kind": ')       # half-written
    assert not run_dir.finished(_Config())


def test_finished_resolves_with_the_recorded_summary(tmp_path):
    run_dir = RunDirectory(tmp_path)
    measured = {"method": "roughness", "sd_um": 0.01}
    run_dir.write_resolved(_Config(noise=measured))
    assert not run_dir.finished(_Config(), _resolve)            # no summary.json
    (tmp_path / "summary.json").write_text(json.dumps({"noise": measured}))
    assert not run_dir.finished(_Config())                      # the file alone differs
    assert run_dir.finished(_Config(), _resolve)
    assert run_dir.finished(_Config(noise=measured), _resolve)
    # The record fills the noise in whatever was asked; `agrees` tells them apart.
    asked = _Config(noise={"method": "given"})
    assert run_dir.finished(asked, _resolve)

    def same_method(config, again, summary):
        return config.noise["method"] == summary["noise"]["method"]

    assert not run_dir.finished(asked, _resolve, agrees=same_method)
    assert run_dir.finished(_Config(), _resolve, agrees=same_method)
    (tmp_path / "summary.json").write_text("{}")                # of another shape
    assert not run_dir.finished(_Config(), _resolve)


def test_run_pipeline_is_the_one_writer_of_the_resolved_config(tmp_path, bundled_table_path):
    config = decay.Config(input=bundled_table_path, fit=FitOptions(n_boot=20))
    decay.run(config, tmp_path / "direct", echo=False)
    assert sorted(p.name for p in (tmp_path / "direct").iterdir()) == [
        "decay.png", "fits.csv", "summary.json"]
    run_pipeline(config, tmp_path / "run", progress=False, echo=False)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == sorted(decay.OUTPUTS)
    assert RunDirectory(tmp_path / "run").finished(config)
    # A fit into a directory of its own (as the experiment's decay/) is a run too.
    table = read_decay_table(bundled_table_path)
    decay.fit_into(tmp_path / "exp", "decay", config, table=table)
    assert sorted(p.name for p in (tmp_path / "exp" / "decay").iterdir()) == sorted(
        decay.OUTPUTS)
    assert RunDirectory(tmp_path / "exp" / "decay").finished(config)


def test_run_pipeline_refuses_a_file_as_its_directory(tmp_path, bundled_table_path):
    (tmp_path / "taken").write_text("x")
    config = decay.Config(input=bundled_table_path)
    with pytest.raises(InputError, match=r"^output .*taken exists and is not a directory$"):
        run_pipeline(config, tmp_path / "taken", progress=False, echo=False)

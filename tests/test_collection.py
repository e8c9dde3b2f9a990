"""The collection pipeline kind: a finished member is found finished and not run again.

The members here are experiments with the correlation replaced by a formula (the fixture
and data of tests/test_experiment.py); tests/test_scene_pipelines.py runs model members.
"""

import pandas as pd
import test_experiment
from test_experiment import _toml, _write_stacks

from dvcpipe.pipelines import run_pipeline

# The experiment tests' stand-in for the DVC engine, a fixture of these tests too.
fake_correlate = test_experiment.fake_correlate


def test_collection_skips_a_finished_experiment(tmp_path, fake_correlate):
    # The experiment records more than its file (the paths placed, the noise measured):
    # a collection's rerun must still recognise it as finished and correlate nothing.
    names = _write_stacks(tmp_path / "data", 3)
    member = _toml(tmp_path / "data", names)
    coll = tmp_path / "data" / "all.toml"
    coll.write_text(f'kind = "collection"\npipelines = ["{member.name}"]\n')
    run_pipeline(coll, tmp_path / "out", workers=1, progress=False)
    assert fake_correlate["calls"] == [1, 2]
    fake_correlate["calls"].clear()
    run_pipeline(coll, tmp_path / "out", workers=1, progress=False, overwrite=True)
    assert fake_correlate["calls"] == [1, 2]      # --overwrite redoes it
    fake_correlate["calls"].clear()
    run_pipeline(coll, tmp_path / "out", workers=1, progress=False)
    assert fake_correlate["calls"] == []
    table = pd.read_csv(tmp_path / "out" / "collection.csv")
    assert table["status"].tolist() == ["done before"]

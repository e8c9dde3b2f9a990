"""The simulate pipeline draws each scene's own figures, also for scenes without u(r)."""

from dvcpipe.pipelines import run_pipeline


def test_tension_sweep_writes_poisson_figure_not_decay_figure(tmp_path):
    toml = tmp_path / "t.toml"
    toml.write_text(
        'kind = "simulate"\nscene = "tension"\n'
        "[params]\nsize = 10\nconnectivity = 8.0\nstrains = [0.001, 0.05]\n"
        "[sweep]\nrho = [0.1, 1.0]\n[plot]\nx = \"rho\"\n"
    )
    out = tmp_path / "out"
    summary = run_pipeline(toml, out, workers=1, progress=False)
    assert summary["unconverged"] == 0
    assert (out / "poisson.png").stat().st_size > 5_000
    assert not (out / "n_vs_rho.png").exists()  # tension has no u(r) profile to fit
    assert (out / "runs.csv").exists() and (out / "config.resolved.json").exists()

"""The jaxslide command line: help, Experiment A output files, config errors."""

import json
import subprocess
import sys

import pytest

from jaxslide.cli import main
from jaxslide.experiments.paper_speeds import PAPER_SPEEDS, TABLE_KEYS


def test_help_documents_every_option():
    out = subprocess.run([sys.executable, "-m", "jaxslide.cli", "experiment", "paper-speeds",
                          "--help"], capture_output=True, text=True, check=True).stdout
    for option in ("--out", "--repetitions", "--seed", "--controllers", "--horizon",
                   "--substeps", "--latency-steps", "--no-plots"):
        assert option in out
    top = subprocess.run([sys.executable, "-m", "jaxslide.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "experiment" in top and "simulate" in top


def test_paper_speeds_writes_results_and_plots(tmp_path, capsys):
    rc = main(["experiment", "paper-speeds", "--out", str(tmp_path), "--repetitions", "1",
               "--horizon", "3", "--controllers", "sliding_ds", "freeze"])
    assert rc == 0
    rows = json.loads((tmp_path / "results.json").read_text())
    assert len(rows) == 2 * len(PAPER_SPEEDS)
    for row in rows:
        for key in TABLE_KEYS:
            assert key in row
    assert {r["controller"] for r in rows} == {"sliding_ds", "freeze"}
    for name in ("force_vs_time.png", "paths.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    assert "42.74" in capsys.readouterr().out  # the paper's numbers are printed beside ours


def test_simulate_reports_config_errors(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scenarios]\ncount = 4\n[controller.gains]\nforce_limit = 99.0\n")
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert "force_limit = 99.0" in capsys.readouterr().err


def test_simulate_writes_metrics(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scenarios]\ncount = 6\n[simulation]\nhorizon = 1.0\n")
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert len(data["per_scenario"]["peak_force"]) == 6


def test_bad_repetitions_is_rejected():
    with pytest.raises(SystemExit):
        main(["experiment", "paper-speeds", "--out", "x", "--repetitions", "0"])


def test_version():
    out = subprocess.run([sys.executable, "-m", "jaxslide", "--version"], capture_output=True,
                         text=True, check=True).stdout
    assert out.startswith("jaxslide ") and out.split()[1][0].isdigit()


@pytest.mark.parametrize("command", [
    ["simulate", "--config", "missing.toml"], ["sensitivity", "--config", "missing.toml"],
    ["tune", "--config", "missing.toml"],
    ["experiment", "paper-speeds", "--horizon", "0.01", "--controllers", "none", "--no-plots"]])
def test_a_bad_out_is_refused_before_any_work(command, tmp_path, capsys):
    """--out that is a file or lies under one: one line, exit 2, before the command starts
    (the config file named does not exist: had the command started, that would be the
    error; the experiment would fail only after simulating)."""
    afile = tmp_path / "afile"
    afile.write_text("")
    for out, message in ((afile, "is a file, not a folder"),
                         (afile / "sub", f"lies under {afile}, which is a file, not a folder")):
        assert main(command + ["--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.strip() == f"jaxslide: error: --out {out}: {message}", err


def test_a_file_output_that_is_a_folder_is_refused(tmp_path, capsys):
    assert main(["estimator", "predict", "--weights", "w.npz", "--input", "log.csv",
                 "--out", str(tmp_path)]) == 2
    assert "is a folder; give a file name" in capsys.readouterr().err


def test_a_file_output_under_a_file_names_the_whole_path(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    out = afile / "est.csv"
    assert main(["estimator", "predict", "--weights", "w.npz", "--input", "log.csv",
                 "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"jaxslide: error: --out {out}: lies under {afile}, which is a file, not a folder")

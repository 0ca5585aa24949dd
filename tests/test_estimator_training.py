"""Training (optax, checkpoints, resume), Table I evaluation, offline prediction on logs and
the estimator command line, on the small calibration config."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from jaxslide.cli import main
from jaxslide.estimation import dataset as ds
from jaxslide.estimation import evaluate, lstm, predict, train
from jaxslide.config import ConfigError, SVRConfig, load_train_config, train_config_from_dict

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_estimator_training")

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "configs" / "calibration_small.toml"
#: Statistics of the raw baseline against a direct NumPy computation (float32 data).
STAT_TOLERANCE = 1e-4


def _config(epochs=3, svr_samples=300, **training):
    return train_config_from_dict(
        {"data": {"calibration": str(SMALL)},
         "training": {"epochs": epochs, "batch_size": 128, "steps_per_call": 40, **training},
         "svr": {"max_samples": svr_samples}})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("trained")
    summary = train.train(_config(), out, progress=False)
    return out, summary


@pytest.mark.slow
def test_training_writes_its_outputs_and_learns(trained):
    out, summary = trained
    for name in ("lstm.npz", "svr_Fx.npz", "svr_Fy.npz", "svr_Tz.npz", "history.json",
                 "config.json", "checkpoint.npz", "data/train.npz", "data/test_fast.npz"):
        assert (out / name).is_file(), name
    history = json.loads((out / "history.json").read_text())
    assert len(history) == 3 and summary["epochs"] == 3
    assert history[-1]["train_loss"] < 0.5 * history[0]["train_loss"]
    assert "trained by jaxslide" in lstm.weights_source(out / "lstm.npz")
    assert set(summary["svr_kernel_scales"]) == {"fx", "fy", "mz"}
    assert set(summary["svr_kernel_scales"].values()) <= set(SVRConfig().kernel_scales)
    # Even a short training beats the raw sensor on the held-out test sets (the bypass and
    # the lag are learnable).
    splits = ds.load_splits(out / "data")
    tests = {k: v for k, v in splits.items() if k.startswith("test_")}
    rows = evaluate.evaluate(tests, evaluate.model_functions(lstm.load_weights(out / "lstm.npz")),
                             timing=False)
    std = {(r["model"], r["axis"]): r["std"] for r in rows if r["split"] == "test"}
    assert std[("lstm", "F_x")] < 0.8 * std[("raw", "F_x")]
    assert std[("lstm", "M_z")] < 0.8 * std[("raw", "M_z")]


@pytest.mark.slow
def test_resume_continues_to_the_same_result(tmp_path, monkeypatch):
    config = _config(epochs=2, svr_samples=0)
    straight = tmp_path / "straight"
    train.train(config, straight, progress=False)

    interrupted = tmp_path / "interrupted"
    real_save = train.save_checkpoint

    def save_then_crash(*args, **kwargs):
        real_save(*args, **kwargs)
        raise KeyboardInterrupt  # the machine goes down after the first epoch's checkpoint

    monkeypatch.setattr(train, "save_checkpoint", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        train.train(config, interrupted, progress=False)
    monkeypatch.setattr(train, "save_checkpoint", real_save)
    assert not (interrupted / "lstm.npz").exists()
    train.train(config, interrupted, resume=True, progress=False)

    a = lstm.to_arrays(lstm.load_weights(straight / "lstm.npz"))
    b = lstm.to_arrays(lstm.load_weights(interrupted / "lstm.npz"))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert (json.loads((straight / "history.json").read_text())[-1]["train_loss"]
            == json.loads((interrupted / "history.json").read_text())[-1]["train_loss"])

    with pytest.raises(ValueError, match="different config"):
        train.train(_config(epochs=3, svr_samples=0), interrupted, resume=True, progress=False)


def test_training_config_errors(tmp_path):
    cases = [
        ({"training": {"epochs": 0}}, "training.epochs = 0"),
        ({"training": {"learning_rate": "fast"}}, "training.learning_rate"),
        ({"training": {"learnig_rate": 1e-3}}, "unknown field"),
        ({"svr": {"nu": 2.0}}, "svr.nu = 2.0"),
        ({"data": {"calibration": "a.toml", "directory": "d"}}, "give one of"),
        ({"data": {"matlab": 3}}, "data.matlab"),
        ({"training": {"learning_rate": 1e-4, "final_learning_rate": 1e-3}},
         "must not exceed"),
        ({"svr": {"kernel_scales": []}}, "svr.kernel_scales"),
        ({"svr": {"kernel_scales": [1.0, 0.0]}}, r"svr.kernel_scales\[1\]"),
    ]
    for table, message in cases:
        with pytest.raises(ConfigError, match=message):
            train_config_from_dict(table)
    with pytest.raises(ConfigError, match="not found"):
        load_train_config(tmp_path / "absent.toml")


def _write_mat(path, rng, tests=4, length=300):
    """A MATLAB struct array (1, tests) in the paper's layout."""
    names = ([f"{k}_measured" for k in ("Fx", "Fy", "Fz", "Mx", "My", "Mz")]
             + [f"{k}_applied" for k in ("Fx", "Fy", "Mz")])
    struct = np.empty((1, tests), dtype=[(n, object) for n in names])
    for i in range(tests):
        applied = np.cumsum(rng.normal(size=(length, 3)), 0) * [3.0, 2.0, 0.3]
        measured = np.zeros((length, 6))
        measured[:, [0, 1, 5]] = 0.8 * applied
        measured[:, 2:5] = rng.normal(size=(length, 3)) * 0.1
        for j, n in enumerate(names[:6]):
            struct[0, i][n] = measured[:, j:j + 1]
        for j, n in enumerate(names[6:]):
            struct[0, i][n] = applied[:, j:j + 1]
    scipy.io.savemat(path, {"training_data_struct": struct})


def test_training_on_matlab_files(tmp_path, rng):
    _write_mat(tmp_path / "lab.mat", rng)
    (tmp_path / "est.toml").write_text(
        '[data]\nmatlab = ["lab.mat"]\n[training]\nepochs = 1\nbatch_size = 64\n'
        '[svr]\nmax_samples = 0\n')
    config = load_train_config(tmp_path / "est.toml")
    summary = train.train(config, tmp_path / "out", progress=False)
    assert summary["samples"] == {"train": 900, "validation": 300}  # 3 : 1 tests of 300
    assert (tmp_path / "out" / "lstm.npz").is_file()


@pytest.mark.slow
def test_evaluate_rows_and_json(trained, tmp_path):
    out, _ = trained
    splits = ds.load_splits(out / "data")
    rows = evaluate.evaluate({"test_fast": splits["test_fast"]},
                             evaluate.model_functions(lstm.load_weights(out / "lstm.npz")))
    raw = [r for r in rows if r["model"] == "raw"]
    data = splits["test_fast"]
    error = data.measured[:, [0, 1, 5]] - data.applied
    for k, r in enumerate(raw):
        assert r["axis"] == evaluate.AXES[k] and r["samples"] == data.measured.shape[0]
        assert abs(r["mean"] - error[:, k].mean()) <= STAT_TOLERANCE * (1 + abs(error[:, k].mean()))
        assert abs(r["std"] - error[:, k].std()) <= STAT_TOLERANCE * error[:, k].std()
        assert r["time_per_sample_ms"] is None
    assert all(r["time_per_sample_ms"] > 0 for r in rows if r["model"] == "lstm")
    evaluate.write_json(tmp_path / "t.json", rows)
    loaded = json.loads((tmp_path / "t.json").read_text())
    assert isinstance(loaded, list) and len(loaded) == 6
    assert {"model", "split", "axis", "mean", "std", "time_per_sample_ms"} <= set(loaded[0])
    text = evaluate.format_table(rows)
    assert "test_fast" in text and "time/sample" in text


@pytest.mark.slow
def test_predict_log_pads_like_the_robot(trained, tmp_path, rng):
    out, _ = trained
    weights = lstm.load_weights(out / "lstm.npz")
    log = (rng.normal(size=(40, 6)) * [30, 30, 3, 3, 3, 5]).astype(np.float32)
    estimates = predict.predict_log(weights, log)
    padded = np.concatenate([np.zeros((5, 6), np.float32), log])
    expected = np.asarray(lstm.predict(weights, np.stack([padded[i:i + 6] for i in range(40)])))
    np.testing.assert_allclose(estimates, expected, rtol=1e-5, atol=1e-4)

    csv = tmp_path / "log.csv"
    np.savetxt(csv, log, delimiter=",", header="fx,fy,fz,mx,my,mz", comments="")
    assert main(["estimator", "predict", "--weights", str(out / "lstm.npz"), "--input", str(csv),
                 "--out", str(tmp_path / "est.csv")]) == 0
    back = np.loadtxt(tmp_path / "est.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(back, estimates, rtol=1e-5, atol=1e-4)
    np.save(tmp_path / "log.npy", log)
    assert main(["estimator", "predict", "--weights", str(out / "lstm.npz"), "--input",
                 str(tmp_path / "log.npy"), "--out", str(tmp_path / "est.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "est.npy"), estimates, rtol=1e-6, atol=1e-5)


def test_predict_rejects_bad_logs(tmp_path, capsys):
    bad_rows = tmp_path / "bad.csv"
    bad_rows.write_text("1,2,3,4,5,6\n1,2,3,4,5\n")
    with pytest.raises(predict.LogError, match="bad.csv:2: expected 6"):
        predict.read_log(bad_rows)
    bad_value = tmp_path / "nan.csv"
    bad_value.write_text("1,2,3,4,5,6\n1,2,nan,4,5,6\n")
    with pytest.raises(predict.LogError, match="sample 1 .* not finite"):
        predict.read_log(bad_value)
    np.save(tmp_path / "shape.npy", np.zeros((10, 5)))
    with pytest.raises(predict.LogError, match=r"expected shape \(N, 6\)"):
        predict.read_log(tmp_path / "shape.npy")
    with pytest.raises(predict.LogError, match="expected a .npy or .csv"):
        predict.read_log(tmp_path / "log.txt")
    one_bad = tmp_path / "one.csv"  # a single sample with a bad value is not a header
    one_bad.write_text("1,2,x,4,5,6\n")
    with pytest.raises(predict.LogError, match="one.csv:1: not a number in '1,2,x,4,5,6'"):
        predict.read_log(one_bad)
    header_only = tmp_path / "header.csv"
    header_only.write_text("fx,fy,fz,mx,my,mz\n")
    with pytest.raises(predict.LogError, match="header.csv: the log is empty"):
        predict.read_log(header_only)
    not_npy = tmp_path / "text.npy"
    not_npy.write_text("1,2,3,4,5,6\n")
    with pytest.raises(predict.LogError, match="text.npy: not a NumPy array file") as e:
        predict.read_log(not_npy)
    assert "pickle" not in str(e.value)
    assert main(["estimator", "predict", "--weights", str(tmp_path / "none.npz"), "--input",
                 str(bad_rows), "--out", str(tmp_path / "o.csv")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_evaluate_and_experiment_with_lstm(trained, tmp_path, capsys):
    out, _ = trained
    table = tmp_path / "table.json"
    assert main(["estimator", "evaluate", "--data", str(out / "data"), "--weights",
                 str(out / "lstm.npz"), "--svr", str(out / "svr"), "--json", str(table),
                 "--no-timing"]) == 0
    rows = json.loads(table.read_text())
    assert {r["model"] for r in rows} == {"raw", "svr", "lstm"}
    assert {r["split"] for r in rows} >= {"train", "validation", "test", "test_impulse"}
    assert main(["experiment", "paper-speeds", "--out", str(tmp_path / "a"), "--repetitions", "1",
                 "--horizon", "1.0", "--controllers", "sliding_ds", "--no-plots",
                 "--estimators", "ideal", "lstm", "--estimator-weights",
                 str(out / "lstm.npz")]) == 0
    results = json.loads((tmp_path / "a" / "results.json").read_text())
    assert [r["estimator"] for r in results] == ["ideal"] * 4 + ["lstm"] * 4
    assert main(["experiment", "paper-speeds", "--out", str(tmp_path / "b"), "--no-plots",
                 "--estimators", "lstm"]) == 2
    assert "needs --estimator-weights" in capsys.readouterr().err

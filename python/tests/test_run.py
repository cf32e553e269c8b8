"""Model.run, simulate, jacobian, analyze: the same answers as the command
line, bit for bit, with the documented shapes and dtypes."""

import io
import json

import numpy as np
import pandas as pd
import pytest

import calc
from conftest import REFERENCE, ROOT, cli


def test_reference_run_is_calc_run_json_byte_for_byte(monkeypatch):
    monkeypatch.chdir(ROOT)
    out = cli("run", "models/space_stable_18pos.cal", "--format", "json").stdout
    result = calc.load("models/space_stable_18pos.cal").run()
    assert result.ok
    # The text itself, and the object serialised again with the same key order.
    assert result.to_json() == out
    assert json.dumps(result.to_dict()) == json.dumps(json.loads(out))
    assert list(result.to_dict().keys()) == list(json.loads(out).keys())


def test_load_by_relative_path_is_the_same_model(monkeypatch):
    monkeypatch.chdir(ROOT)
    m = calc.load("models/space_stable_18pos.cal")
    out = cli("run", "models/space_stable_18pos.cal", "--format", "json", "--stage", "coarse").stdout
    assert m.run(stage="coarse").to_json() == out


def test_estimates_frame(reference):
    r = reference.run(stage="fine")
    est = r.estimates
    assert list(est.columns) == ["stage", "name", "value", "sigma", "unit", "value_si", "sigma_si"]
    assert set(est["stage"]) == {"coarse", "fine"}
    for c in ["value", "sigma", "value_si", "sigma_si"]:
        assert est[c].dtype == np.float64
    d = r.to_dict()
    coarse = next(s for s in d["stages"] if s["name"] == "coarse")
    assert len(est[est["stage"] == "coarse"]) == len(coarse["params"])


def test_covariance_is_labelled_and_matches_the_sigmas(reference):
    r = reference.run(stage="coarse")
    cov = r.covariance("coarse")
    est = r.estimates
    names = list(est["name"])
    assert list(cov.index) == names and list(cov.columns) == names
    a = cov.to_numpy()
    assert a.dtype == np.float64 and a.shape == (len(names), len(names))
    np.testing.assert_allclose(a, a.T, rtol=1e-9, atol=0)
    np.testing.assert_allclose(np.sqrt(np.diag(a)), est["sigma_si"].to_numpy(), rtol=1e-12)


def test_simulate_is_calc_simulate(reference):
    df = reference.simulate("coarse")
    text = cli("simulate", "models/space_stable_18pos.cal", "--stage", "coarse").stdout
    want = pd.read_csv(io.StringIO(text), dtype={"label": str})
    assert list(df.columns) == list(want.columns)
    assert df["pass"].dtype == np.int64
    assert df["N[x] (m/s^2)"].dtype == np.float64
    assert list(df["label"]) == list(want["label"])
    for c in df.columns:
        if c != "label":
            assert np.array_equal(df[c].to_numpy(dtype=np.float64), want[c].to_numpy(dtype=np.float64)), c


def test_own_data_as_frame_or_dict_of_arrays_means_the_data_file(reference, tmp_path):
    df = reference.simulate("coarse", seed=5)
    # Perturbed so that the run on the data differs from the simulated one.
    df["N[x] (m/s^2)"] = df["N[x] (m/s^2)"] + 1e-5
    path = tmp_path / "coarse.csv"
    df.to_csv(path, index=False, float_format="%.17g")
    want = cli("run", "models/space_stable_18pos.cal", "--stage", "coarse", "--format", "json",
               "--data", f"coarse={path}").stdout
    assert reference.run(data={"coarse": df}, stage="coarse").to_json() == want
    arrays = {c: df[c].to_numpy() for c in df.columns}
    a = reference.run(data={"coarse": arrays}, stage="coarse").estimates
    b = reference.run(data={"coarse": df}, stage="coarse").estimates
    pd.testing.assert_frame_equal(a, b)
    # Bare names are in the model's declared units, as in a data file.
    bare = df.rename(columns=lambda c: c.split(" (")[0])
    pd.testing.assert_frame_equal(reference.run(data={"coarse": bare}, stage="coarse").estimates, b)


def test_set_overrides_a_constant(reference):
    a = reference.run(stage="coarse").to_dict()
    b = reference.run(stage="coarse", set={"coarse_dwell": "80 s"}).to_dict()
    out = cli("run", "models/space_stable_18pos.cal", "--stage", "coarse", "--format", "json",
              "--set", "coarse_dwell=80 s").stdout
    assert a != b
    assert json.dumps(b) == json.dumps(json.loads(out))


def test_jacobian_is_calc_jacobian(reference):
    J, rows, cols = reference.jacobian("coarse")
    want = json.loads(cli("jacobian", "models/space_stable_18pos.cal", "--stage", "coarse", "--format", "json").stdout)
    assert J.dtype == np.float64 and J.shape == (len(rows), len(cols))
    assert rows == want["rows"] and cols == want["columns"]
    assert np.array_equal(J.reshape(-1), np.array(want["values"], dtype=np.float64))


def test_analyze_is_calc_analyze(reference):
    want = json.loads(cli("analyze", "models/space_stable_18pos.cal", "--stage", "coarse", "--format", "json").stdout)
    assert json.dumps(reference.analyze("coarse")) == json.dumps(want)


def test_residuals_frame(reference):
    r = reference.run(stage="coarse")
    res = r.residuals("coarse")
    assert list(res.columns) == ["label", "t", "component", "unit", "residual", "sigma", "measured", "fitted"]
    assert res["residual"].dtype == np.float64
    # The last pass: the stage repeats once (`repeat`), 18 positions each.
    sim = reference.simulate("coarse")
    assert len(res) == 3 * int((sim["pass"] == sim["pass"].max()).sum())
    assert np.isfinite(res["residual"]).all()


def test_repr_html(reference):
    r = reference.run(stage="coarse")
    h = r._repr_html_()
    assert "<table" in h and "dK[x]" in h and "coarse" in h
    assert "coarse" in repr(r)


def test_recordings_read_from_given_files_as_calc_run_recording():
    path = "tests/data/imucal_ferraris/annotated_session.csv"
    model = calc.load(ROOT / "models" / "peers" / "imucal_ferraris.cal")
    want = cli("run", "models/peers/imucal_ferraris.cal", "--recording", f"session={path}", "--format", "json").stdout
    assert model.run(recordings={"session": ROOT / path}).to_json() == want
    with pytest.raises(calc.DataError, match="no recording `sesion`"):
        model.run(recordings={"sesion": ROOT / path})
    with pytest.raises(calc.DataError):
        model.run(recordings={"session": ROOT / "no" / "such.csv"})

"""Bad input raises calc.ModelError or calc.DataError with the rendered
diagnostic as the message and the structured ones in .diagnostics; it
never crashes the interpreter."""

import numpy as np
import pytest

import calc

GOOD = (
    "param b = 0 m/s^2 show mg\n"
    "control k : 1\n"
    "measure y : m/s^2 = k * 9.8 m/s^2 + b noise 1 mg at 1 Hz\n"
    'schedule s (k) dwell 1 s { "up": (1)  "down": (-1) }\n'
    "stage fit on s { observe y  estimate b }\n"
)


def test_syntax_error_is_a_model_error_with_diagnostics():
    with pytest.raises(calc.ModelError) as e:
        calc.loads("param b = 0 m/s^2\nstage s { nonsense }\n")
    assert "<string>:2:11" in str(e.value)
    d = e.value.diagnostics
    assert d and d[0]["kind"] == "syntax" and d[0]["primary"]["line"] == 2
    assert isinstance(e.value, calc.CalcError)


def test_missing_file():
    with pytest.raises(calc.ModelError) as e:
        calc.load("no/such/model.cal")
    assert "cannot read" in str(e.value)


def test_unknown_override_and_bad_value():
    m = calc.loads(GOOD)
    with pytest.raises(calc.ModelError) as e:
        m.run(set={"nosuch": "1"})
    assert "nosuch" in str(e.value)
    with pytest.raises(calc.ModelError):
        calc.loads("const g = 9.8 m/s^2\n" + GOOD, set={"g": "9.8 m"})


def test_unknown_stage_suggests():
    m = calc.loads(GOOD)
    with pytest.raises(calc.DataError) as e:
        m.run(stage="fitt")
    assert "did you mean `fit`" in str(e.value)
    with pytest.raises(calc.DataError):
        m.simulate("nosuch")
    with pytest.raises(calc.DataError):
        m.jacobian("nosuch")


def test_bad_data_frames():
    m = calc.loads(GOOD)
    good = {"label": ["up", "down"], "y": np.array([9.8196133, -9.7803867])}
    r = m.run(data={"fit": good})
    b = r.estimates.set_index("name").loc["b"]
    assert abs(b["value"] - 2.0) < 1e-6 and b["unit"] == "mg"
    cases = [
        ({"label": ["up", "down"], "yy": np.array([1.0, 2.0])}, "y"),
        ({"label": ["up", "sideways"], "y": np.array([1.0, 2.0])}, "sideways"),
        ({"label": ["up", "down"], "y": np.array([np.nan, 2.0])}, "NaN"),
        ({"label": ["up", "down"], "y": np.array(["a", "b"])}, "not numeric"),
        ({"label": ["up"], "y": np.array([1.0, 2.0])}, "rows"),
        ({"label": ["up", "down"], "y (s)": np.array([1.0, 2.0])}, "y"),
    ]
    for frame, word in cases:
        with pytest.raises(calc.DataError) as e:
            m.run(data={"fit": frame})
        assert word in str(e.value), (frame, str(e.value))
    with pytest.raises(TypeError):
        m.run(data={"fit": 3})


def test_mc_arguments():
    m = calc.loads(GOOD)
    with pytest.raises(calc.DataError):
        m.mc(0)
    with pytest.raises(calc.DataError):
        m.mc(4, shard=(4, 4))
    with pytest.raises(calc.DataError):
        m.mc(4, shard=(0, 0))
    with pytest.raises(calc.DataError):
        calc.mc_merge([])

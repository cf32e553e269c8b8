"""calc from Python: load a ``.cal`` model, simulate, run on your own data,
read estimates, covariances and residuals, analyse, and run Monte Carlo
studies, in one process or sharded over a cluster.

Everything here is the calc library itself (a Rust extension, ``calc._native``)
doing what the ``calc`` command line does: ``Model.run(...).to_json()`` is the
text ``calc run --format json`` prints, byte for byte, and a frame handed to
``Model.run`` means exactly what the same data file means to ``calc run
--data``. Numbers cross between Rust and Python as numpy arrays.

>>> import calc
>>> model = calc.load("models/space_stable_18pos.cal")
>>> result = model.run(stage="coarse")
>>> result.estimates.head()                                  # doctest: +SKIP
"""

from __future__ import annotations

import html
import json
import os
from collections.abc import Mapping
from typing import Any, Iterable, Optional, Sequence, Union

import numpy as np

from . import _native
from ._errors import CalcError, DataError, ModelError

__all__ = [
    "CalcError",
    "DataError",
    "ModelError",
    "Model",
    "Result",
    "McPart",
    "McResult",
    "load",
    "loads",
    "mc_merge",
    "mc_shard",
]

__version__ = _native.__version__

PathLike = Union[str, "os.PathLike[str]"]


def _pandas():
    import pandas

    return pandas


def _pairs(set: Optional[Mapping[str, str]]) -> list[tuple[str, str]]:
    """``set={"lat": "45 deg"}`` as the (name, text) pairs calc takes."""
    if not set:
        return []
    return [(str(k), str(v)) for k, v in set.items()]


def load(path: PathLike, set: Optional[Mapping[str, str]] = None) -> "Model":
    """Reads and checks the model in ``path`` and the files it imports.

    ``set`` overrides constants as ``calc run --set`` does
    (``{"lat": "45 deg"}``). Raises :class:`ModelError` with every
    diagnostic if the model has errors.
    """
    return Model(_native.load(os.fspath(path), _pairs(set)))


def loads(
    text: str, name: str = "<string>", dir: PathLike = ".", set: Optional[Mapping[str, str]] = None
) -> "Model":
    """A model from text; its imports resolve against ``dir``."""
    return Model(_native.loads(text, name, os.fspath(dir), _pairs(set)))


def _frame(stage: str, frame: Any) -> tuple:
    """A pandas DataFrame or a mapping of arrays, with the column names of a
    data file (``label``, ``pass``, ``t``, controls, ``N[x]``, ``sigma N[x]``,
    each optionally with its unit: ``N[x] (m/s^2)``), as calc's native
    frame: header, numeric columns as one float64 array, labels."""
    if isinstance(frame, Mapping):
        header = [str(k) for k in frame.keys()]
        get = lambda k: np.asarray(frame[k])  # noqa: E731
    elif hasattr(frame, "columns"):
        header = [str(c) for c in frame.columns]
        keys = list(frame.columns)
        get = lambda k: frame[keys[header.index(k)]].to_numpy()  # noqa: E731
    else:
        raise TypeError(f"the data for stage `{stage}`: expected a pandas DataFrame or a dict of arrays")
    labels = None
    numeric = []
    length = None
    for h in header:
        col = get(h)
        if col.ndim != 1:
            raise DataError(f"the data for stage `{stage}`: column `{h}` is not one-dimensional")
        if length is None:
            length = len(col)
        elif len(col) != length:
            raise DataError(f"the data for stage `{stage}`: column `{h}` has {len(col)} rows, not {length}")
        if h == "label":
            labels = [str(x) for x in col.tolist()]
        else:
            try:
                numeric.append(np.asarray(col, dtype=np.float64))
            except (TypeError, ValueError):
                raise DataError(f"the data for stage `{stage}`: column `{h}` is not numeric") from None
    n = length or 0
    values = np.column_stack(numeric) if numeric else np.empty((n, 0))
    return (stage, header, np.ascontiguousarray(values, dtype=np.float64), labels)


class Model:
    """A checked calibration model (:func:`load`, :func:`loads`)."""

    def __init__(self, native: "_native.Model"):
        self._native = native

    def _with(self, set: Optional[Mapping[str, str]]) -> "_native.Model":
        return self._native.with_set(_pairs(set)) if set else self._native

    @property
    def name(self) -> str:
        """The model's name."""
        return self._native.name

    @property
    def stages(self) -> list[str]:
        """The stages, in order."""
        return self._native.stages

    def __repr__(self) -> str:
        return f"<calc.Model {self.name!r}: stages {', '.join(self.stages)}>"

    def run(
        self,
        data: Optional[Mapping[str, Any]] = None,
        recordings: Optional[Mapping[str, PathLike]] = None,
        seed: Optional[int] = None,
        set: Optional[Mapping[str, str]] = None,
        stage: Optional[str] = None,
    ) -> "Result":
        """Runs the stages in order, as ``calc run`` does.

        ``data`` maps a stage to its measurements (a DataFrame or a dict of
        numpy arrays with the columns of its data file, as
        :meth:`simulate` returns them); the other stages simulate theirs.
        ``recordings`` maps a recording to the file to read it from.
        ``seed`` replaces the model's, ``set`` overrides constants, and
        ``stage`` stops after that stage. A stage that does not converge
        ends the run; ``Result.ok`` says so.
        """
        frames = [_frame(str(s), f) for s, f in (data or {}).items()]
        recs = [(str(k), os.fspath(v)) for k, v in (recordings or {}).items()]
        native = self._with(set)
        return Result(native.run(frames, recs, seed, stage), native)

    def simulate(self, stage: str, seed: Optional[int] = None, set: Optional[Mapping[str, str]] = None):
        """The data ``stage`` would see (``calc simulate --stage``) as a
        DataFrame with the data file's columns and units: what
        :meth:`run` takes back as ``data={stage: frame}``."""
        header, numeric, names, labels = self._with(set).simulate(stage, seed)
        pd = _pandas()
        cols: dict[str, Any] = {}
        for h in header:
            if h == "label":
                cols[h] = np.array(labels, dtype=object)
            else:
                v = numeric[:, names.index(h)]
                cols[h] = v.astype(np.int64) if h == "pass" else v
        return pd.DataFrame(cols, columns=header)

    def jacobian(
        self,
        stage: str,
        at: str = "truth",
        times: Optional[Sequence[float]] = None,
        set: Optional[Mapping[str, str]] = None,
    ) -> tuple[np.ndarray, list[str], list[str]]:
        """The derived Jacobian of a stage's residuals (``calc jacobian``):
        a float64 array (rows by parameters, SI per SI), the row labels and
        the column labels. ``at`` is ``"truth"`` or ``"initial"``;
        ``times`` (s) are the samples of a time-series stage."""
        t = None if times is None else np.asarray(times, dtype=np.float64)
        values, rows, cols, _, _, _ = self._with(set).jacobian(stage, at, t)
        return values, rows, cols

    def analyze(
        self, stage: Optional[str] = None, at: str = "truth", set: Optional[Mapping[str, str]] = None
    ) -> dict:
        """What the stages can and cannot determine: ``calc analyze --format
        json`` as a dict (``{"model", "stages": [...]}``)."""
        return json.loads(self._with(set).analyze(stage, at))

    def mc(
        self,
        trials: int,
        seed: Optional[int] = None,
        shard: Optional[tuple[int, int]] = None,
        stage: Optional[str] = None,
        threads: Optional[int] = None,
        set: Optional[Mapping[str, str]] = None,
    ) -> Union["McResult", "McPart"]:
        """Monte Carlo (``calc mc``): ``trials`` runs on independent noise
        against the truth and the Cramer-Rao bounds.

        Without ``shard``, the :class:`McResult`. With ``shard=(i, n)``
        (``i`` from 0), only that shard's trials, as an :class:`McPart`;
        :func:`mc_merge` of the ``n`` parts equals the single run bit for
        bit.
        """
        if shard is not None:
            i, n = shard
            shard = (int(i), int(n))
        text = self._with(set).mc(int(trials), seed, stage, threads, shard)
        return McPart(text) if shard is not None else McResult(text)


class Result:
    """What a run gave: ``to_dict()`` is ``calc run --format json``."""

    def __init__(self, native: "_native.Run", model: "_native.Model"):
        self._native = native
        self._model = model

    @property
    def ok(self) -> bool:
        """Whether every stage converged and fitted."""
        return self._native.ok

    def to_json(self) -> str:
        """The text ``calc run --format json`` prints."""
        return self._native.json()

    def to_dict(self) -> dict:
        """The ``calc run --format json`` object, keys in its order."""
        return json.loads(self._native.json())

    @property
    def estimates(self):
        """Every estimate as a DataFrame: stage, name, value, sigma, unit
        (display units; NaN where a stage has no sigma), value_si, sigma_si."""
        stages, names, value, sigma, unit, value_si, sigma_si = self._native.estimates()
        return _pandas().DataFrame(
            {
                "stage": stages,
                "name": names,
                "value": value,
                "sigma": sigma,
                "unit": unit,
                "value_si": value_si,
                "sigma_si": sigma_si,
            }
        )

    def covariance(self, stage: str):
        """The covariance (SI) of a stage's estimates as a DataFrame labelled
        by parameter on both axes (``.to_numpy()`` for the array), or None
        where the stage has none (rank deficient, not converged)."""
        c = self._native.covariance(stage)
        if c is None:
            return None
        names, matrix = c
        return _pandas().DataFrame(matrix, index=names, columns=names)

    def residuals(self, stage: str):
        """A stage's residuals at its estimates, one row per row and
        component: label, t (s), component, unit (SI), residual, sigma,
        measured, fitted (SI; NaN where there is none)."""
        labels, times, names, units, res, sig, meas, fit = self._native.residuals(stage)
        rows, comps = res.shape
        return _pandas().DataFrame(
            {
                "label": np.repeat(np.array(labels, dtype=object), comps),
                "t": np.repeat(times, comps),
                "component": np.tile(np.array(names, dtype=object), rows),
                "unit": np.tile(np.array(units, dtype=object), rows),
                "residual": res.reshape(-1),
                "sigma": sig.reshape(-1),
                "measured": meas.reshape(-1),
                "fitted": fit.reshape(-1),
            }
        )

    def __repr__(self) -> str:
        return self._native.text()

    def _repr_html_(self) -> str:
        d = self.to_dict()
        est = self.estimates
        parts = [f"<h4>{html.escape(str(d.get('model', '')))}</h4>"]
        for st in d.get("stages", []):
            name = str(st.get("name", st.get("stage", "")))
            status = html.escape(str(st.get("status", "")))
            parts.append(f"<p><b>{html.escape(name)}</b>: {status}</p>")
            sub = est[est["stage"] == name][["name", "value", "sigma", "unit"]]
            parts.append(sub.to_html(index=False, escape=True, float_format=lambda x: f"{x:.6g}"))
        return "\n".join(parts)


class McResult:
    """A Monte Carlo report: ``to_dict()`` is ``calc mc --format json``."""

    def __init__(self, text: str):
        self._text = text

    def to_json(self) -> str:
        """The text ``calc mc --format json`` prints."""
        return self._text

    def to_dict(self) -> dict:
        return json.loads(self._text)

    @property
    def params(self):
        """Per estimated parameter: stage, name, unit, truth, target, crlb,
        bias, rms, mean_sigma, efficiency, efficiency_about_target,
        target_kind, scale (all SI; ``scale`` is SI per display unit)."""
        return _pandas().DataFrame(self.to_dict()["params"])

    def __repr__(self) -> str:
        d = self.to_dict()
        return f"<calc.McResult {d['model']!r}: {d['trials']} trials, {d['failed']} failed, {d['poor_fit']} poor fits>"

    def _repr_html_(self) -> str:
        d = self.to_dict()
        head = (
            f"<p>{html.escape(str(d['model']))}: {d['trials']} trials, "
            f"{d['failed']} failed, {d['poor_fit']} poor fits</p>"
        )
        cols = ["stage", "name", "unit", "bias", "rms", "mean_sigma", "crlb", "efficiency", "efficiency_about_target"]
        return head + self.params[cols].to_html(index=False, escape=True, float_format=lambda x: f"{x:.4g}")


class McPart:
    """One shard's part of a Monte Carlo run (``calc mc --shard I/N --out``):
    the same file format, so parts from Python and from the command line
    merge together."""

    def __init__(self, text: str):
        self._text = text
        d = json.loads(text)
        self.shard: tuple[int, int] = (d["shard"]["index"], d["shard"]["count"])
        self.trials: int = d["trials"]
        self.model: str = d["model"]

    def to_json(self) -> str:
        return self._text

    def save(self, path: PathLike) -> None:
        """Writes the part file ``calc mc merge`` reads."""
        with open(path, "w", encoding="utf-8") as f:
            f.write(self._text + "\n")

    @staticmethod
    def load(path: PathLike) -> "McPart":
        with open(path, encoding="utf-8") as f:
            text = f.read()
        try:
            return McPart(text)
        except (ValueError, KeyError, TypeError):
            raise DataError(f"`{os.fspath(path)}` is not a part of a `calc mc --shard` run") from None

    def __repr__(self) -> str:
        return f"<calc.McPart {self.model!r}: shard {self.shard[0]}/{self.shard[1]} of {self.trials} trials>"


def mc_merge(parts: Iterable[Union[McPart, PathLike]]) -> McResult:
    """The report of the run whose shards ``parts`` are (:class:`McPart`
    objects or part files), equal bit for bit to the single-process run.
    Parts of different models, seeds or trial counts, and missing or
    repeated shards, raise :class:`DataError`."""
    texts = []
    for k, p in enumerate(parts):
        if isinstance(p, McPart):
            texts.append((f"part {k} (shard {p.shard[0]}/{p.shard[1]})", p.to_json()))
        else:
            with open(p, encoding="utf-8") as f:
                texts.append((os.fspath(p), f.read()))
    return McResult(_native.mc_merge(texts))


def mc_shard(
    path: PathLike,
    trials: int,
    shard: tuple[int, int],
    seed: Optional[int] = None,
    stage: Optional[str] = None,
    threads: Optional[int] = None,
    set: Optional[Mapping[str, str]] = None,
) -> McPart:
    """Loads the model in ``path`` and runs one shard of its Monte Carlo
    study: the task a cluster worker runs (a plain function of picklable
    arguments, importable wherever calc is installed)."""
    return load(path, set=set).mc(trials, seed=seed, shard=shard, stage=stage, threads=threads)

"""Type stubs of the calc package (see calc/__init__.py for the docs)."""

import os
from collections.abc import Iterable, Mapping
from typing import Any, Optional, Union

import numpy as np
import numpy.typing as npt
import pandas as pd

from ._errors import CalcError as CalcError
from ._errors import DataError as DataError
from ._errors import ModelError as ModelError

__version__: str

PathLike = Union[str, os.PathLike[str]]
Frame = Union[pd.DataFrame, Mapping[str, npt.ArrayLike]]

def load(path: PathLike, set: Optional[Mapping[str, str]] = ...) -> Model: ...
def loads(
    text: str, name: str = ..., dir: PathLike = ..., set: Optional[Mapping[str, str]] = ...
) -> Model: ...
def mc_merge(parts: Iterable[Union[McPart, PathLike]]) -> McResult: ...
def mc_shard(
    path: PathLike,
    trials: int,
    shard: tuple[int, int],
    seed: Optional[int] = ...,
    stage: Optional[str] = ...,
    threads: Optional[int] = ...,
    set: Optional[Mapping[str, str]] = ...,
) -> McPart: ...

class Model:
    @property
    def name(self) -> str: ...
    @property
    def stages(self) -> list[str]: ...
    def run(
        self,
        data: Optional[Mapping[str, Frame]] = ...,
        recordings: Optional[Mapping[str, PathLike]] = ...,
        seed: Optional[int] = ...,
        set: Optional[Mapping[str, str]] = ...,
        stage: Optional[str] = ...,
    ) -> Result: ...
    def simulate(self, stage: str, seed: Optional[int] = ..., set: Optional[Mapping[str, str]] = ...) -> pd.DataFrame: ...
    def jacobian(
        self,
        stage: str,
        at: str = ...,
        times: Optional[npt.ArrayLike] = ...,
        set: Optional[Mapping[str, str]] = ...,
    ) -> tuple[npt.NDArray[np.float64], list[str], list[str]]: ...
    def analyze(
        self, stage: Optional[str] = ..., at: str = ..., set: Optional[Mapping[str, str]] = ...
    ) -> dict[str, Any]: ...
    def mc(
        self,
        trials: int,
        seed: Optional[int] = ...,
        shard: Optional[tuple[int, int]] = ...,
        stage: Optional[str] = ...,
        threads: Optional[int] = ...,
        set: Optional[Mapping[str, str]] = ...,
    ) -> Union[McResult, McPart]: ...

class Result:
    @property
    def ok(self) -> bool: ...
    def to_json(self) -> str: ...
    def to_dict(self) -> dict[str, Any]: ...
    @property
    def estimates(self) -> pd.DataFrame: ...
    def covariance(self, stage: str) -> Optional[pd.DataFrame]: ...
    def residuals(self, stage: str) -> pd.DataFrame: ...
    def _repr_html_(self) -> str: ...

class McResult:
    def to_json(self) -> str: ...
    def to_dict(self) -> dict[str, Any]: ...
    @property
    def params(self) -> pd.DataFrame: ...
    def _repr_html_(self) -> str: ...

class McPart:
    shard: tuple[int, int]
    trials: int
    model: str
    def to_json(self) -> str: ...
    def save(self, path: PathLike) -> None: ...
    @staticmethod
    def load(path: PathLike) -> McPart: ...

"""The exceptions calc raises: the rendered diagnostics as the message, the
structured ones (as ``calc check --format json`` gives them) in
``.diagnostics``."""

import json


class CalcError(Exception):
    """A failure of calc, with its diagnostics."""

    def __init__(self, rendered: str, diagnostics_json: str = "[]"):
        super().__init__(rendered)
        self.rendered = rendered
        self.diagnostics = json.loads(diagnostics_json)


class ModelError(CalcError):
    """The model (its text, its imports, ``set=`` overrides) has errors."""


class DataError(CalcError):
    """Data, recordings, Monte Carlo parts or a request (an unknown stage)
    are wrong; the command line's exit code 2."""

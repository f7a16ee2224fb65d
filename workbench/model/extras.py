"""Optional extras: features whose packages a plain install leaves out.

``uwb-workbench[cluster]`` brings Dask (``uwb-compare --scheduler``) and
``uwb-workbench[report]`` matplotlib (``uwb-compare --report``); ``make`` installs both.
"""

from __future__ import annotations

import importlib.util

from workbench.model.errors import WorkbenchError


class MissingExtraError(WorkbenchError):
    """A feature needs an optional package that is not installed."""


def require_extra(module: str, extra: str, feature: str) -> None:
    """Return if ``module`` can be imported; raises MissingExtraError naming the extra."""
    if importlib.util.find_spec(module) is None:
        raise MissingExtraError(
            f"{feature} needs {module}, which is not installed: "
            f"pip install 'uwb-workbench[{extra}]'"
        )

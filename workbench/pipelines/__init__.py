"""Pipelines: epoch assembly, measurement builders, and the method registry.

A method is a choice per layer (clock model, pair builder, solver, gates) with
default parameters; :data:`METHODS` names them and :func:`run_method` runs one.
"""

from __future__ import annotations

from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import PipelineOutput
from workbench.pipelines.registry import (
    METHODS,
    Layer,
    Method,
    configure,
    get_method,
    method_label,
    run_method,
)

__all__ = [
    "METHODS",
    "Layer",
    "Method",
    "MethodConfig",
    "PipelineOutput",
    "configure",
    "get_method",
    "method_label",
    "run_method",
]

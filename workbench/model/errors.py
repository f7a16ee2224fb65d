"""The workbench's exceptions: one base class, one subclass per failure."""

from __future__ import annotations


class WorkbenchError(Exception):
    """Base of every error the workbench raises on purpose; a CLI prints it as one line."""


class SurveyError(WorkbenchError):
    """A site survey file is missing, malformed, or inconsistent."""


class ScenarioError(WorkbenchError):
    """A simulator scenario file is malformed or inconsistent."""


class LogFormatError(WorkbenchError):
    """A file is not MCAP, not a uwb-workbench log, or of an unsupported format version."""


class MethodError(WorkbenchError):
    """An unknown method, a bad variant config, or a log without what a method needs."""


class ImportFormatError(WorkbenchError):
    """A foreign recording cannot be imported."""


class SolverError(WorkbenchError, ValueError):
    """Solver inputs have the wrong shape, are not finite, or name an unknown choice."""


class TwrError(MethodError):
    """Base of the TWR errors: bad ranging input, solver input or configuration."""


class GeometryError(TwrError, SolverError):
    """Anchors or ranges that cannot give a fix (too few anchors, bad shapes, non-finite values)."""


class CalibrationError(TwrError):
    """A range calibration cannot be fitted (no truth, too few distances, a bad stations file)."""


class TrackError(MethodError):
    """A tracker's input or configuration is invalid."""


class OutputOptionsError(WorkbenchError, ValueError):
    """A live output option is out of range (a capacity below 1, reconnect delays disordered)."""

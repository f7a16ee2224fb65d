"""The recorder's exceptions: one base class (a WorkbenchError), one subclass per failure."""

from __future__ import annotations

from workbench.model.errors import WorkbenchError


class RecorderError(WorkbenchError):
    """Base of every error the recorder raises on purpose; the CLI prints it as one line."""


class PortError(RecorderError):
    """A port argument is malformed or names something that can never be a serial port."""

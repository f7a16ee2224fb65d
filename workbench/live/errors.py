"""The live output's exceptions: one base class (a WorkbenchError), one subclass per failure."""

from __future__ import annotations

from workbench.model.errors import WorkbenchError


class LiveOutputError(WorkbenchError):
    """Base of every error the live output raises on purpose; a CLI prints it as one line."""


class MqttUrlError(LiveOutputError, ValueError):
    """An ``--mqtt`` URL is malformed, names an unknown host, or asks for what is unsupported."""


class FixTableError(LiveOutputError, ValueError):
    """A batch of fixes lacks columns of the estimates table (docs/methods.md)."""

"""The one exception family pwconvert raises for problems a user can fix.

The CLI turns each into a one-paragraph message and an exit code; library users catch `PWConvertError`.
Every message names the file, the field and the fix.
"""

from __future__ import annotations


class PWConvertError(Exception):
    """Base class: a problem with the user's input or environment, not a bug in pwconvert."""

    exit_code = 2


class ManifestError(PWConvertError):
    """The manifest is missing, unreadable, or does not match the schema or the environment."""


class AgentError(PWConvertError):
    """The agent checkpoint cannot be loaded, trusted, or split into encoder and head."""


class EnvironmentSpecError(PWConvertError):
    """The gymnasium environment cannot be made or does not fit the agent."""


class ExportError(PWConvertError):
    """The exported ONNX graph does not reproduce the torch model."""


class BundleError(PWConvertError):
    """A bundle directory cannot be read or written."""


class ValidationFailed(PWConvertError):
    """A bundle failed one or more validation checks."""

    exit_code = 1

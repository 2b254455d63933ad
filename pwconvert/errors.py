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


class NoLinearHead(AgentError):
    """The agent's output is not one final linear layer, and no agent.latent says where to split it."""

    def __init__(self, message: str, suggestion: str | dict[str, int] | None) -> None:
        super().__init__(message)
        self.suggestion = suggestion
        """The module whose output every path to the agent's output passes through, nearest the output, if any
        (or `{"output": M}`: element M of a tuple output)."""


class EnvironmentSpecError(PWConvertError):
    """The gymnasium environment cannot be made or does not fit the agent."""


class ExportError(PWConvertError):
    """The exported ONNX graph does not reproduce the torch model."""


class BundleError(PWConvertError):
    """A bundle directory cannot be read or written."""


class ValidationFailed(PWConvertError):
    """A bundle failed one or more validation checks."""

    exit_code = 1

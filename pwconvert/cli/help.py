"""How `--help` reads: `Usage: pwconvert wrap [OPTIONS] AGENT MANIFEST`, flags without Typer's `<bool>` metavar."""

from __future__ import annotations

from typing import Any

from typer.core import TyperCommand, TyperGroup


def _plain_metavars(params: list[Any]) -> None:
    """Help shows a flag with no metavar (Typer would show `<bool>`) and an argument by its upper-case name."""
    for param in params:
        if param.param_type_name == "argument" and param.metavar is None:
            param.metavar = param.name.upper()
        elif getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""


class _PlainMetavars:
    """Mixed into Typer's command and group classes: their parameters and --help get plain metavars."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _plain_metavars(self.params)

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)
        if option is not None:
            _plain_metavars([option])
        return option


class Command(_PlainMetavars, TyperCommand):
    """A command whose help reads `Usage: pwconvert wrap [OPTIONS] AGENT MANIFEST` and shows flags without `<bool>`."""

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name == "argument":  # AGENT, [OBS]: Typer writes {agent}
                pieces.append(param.metavar if param.required else f"[{param.metavar}]")
            else:
                pieces.extend(param.get_usage_pieces(ctx))
        return pieces


class Group(_PlainMetavars, TyperGroup):
    """The top-level `pwconvert`: --version and --help without `<bool>`."""

"""The `pwconvert` command line: `console` (the entry point and its interrupt handling), `app` (the Typer commands)."""

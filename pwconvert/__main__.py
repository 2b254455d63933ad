"""`python -m pwconvert`: the same command as the `pwconvert` console script."""

from pwconvert.cli.console import entry

if __name__ == "__main__":
    entry()

"""The `d4d` command line: `main` plus one module per subcommand."""

from datasets4d.cli.main import main

__all__ = ["main"]

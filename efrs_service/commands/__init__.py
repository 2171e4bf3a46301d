"""Subcommands of `efrs`: one module each, each with `register(subparsers)`."""

"""Shared CLI plumbing: one-line errors with exit code 2 for the library's own errors."""

from __future__ import annotations

import functools
import sys

import typer

from m23d_infer.errors import M23DError

#: Exit code of a command that stopped on a user error.
USER_ERROR_EXIT = 2


def fail(message: str) -> "typer.Exit":
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=USER_ERROR_EXIT)


def refuse_existing(path, force: bool) -> None:
    """Stop with a user error when ``path`` is a file already there and ``--force`` was not given."""
    if not force and (path.is_file() or path.is_symlink()):
        raise fail(f"{path} exists; pass --force to replace it, or pick another file with -o")


def user_errors(fn):
    """Turn M23DError, a file-system OSError and a missing optional dependency into a one-line message + exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except M23DError as exc:
            raise fail(str(exc)) from None
        except ModuleNotFoundError as exc:
            if exc.name in ("torch", "onnx", "skimage"):
                raise fail(
                    f"this command needs {exc.name}: pip install 'm23d[train]' (after `pip install torch==2.13.0`)"
                ) from None
            raise
        except OSError as exc:  # a file system refusal (permission, a folder where a file goes, disk full)
            where = f"{exc.filename}: " if exc.filename else ""
            raise fail(f"{where}{exc.strerror or exc}") from None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            sys.exit(130)

    return wrapper

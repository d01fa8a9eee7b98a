"""What the command-line entry points (`train/`, `eval/`) share: the error exit and optional plots."""

from __future__ import annotations

import sys


def run(main, errors=(ValueError,)) -> None:
    """`sys.exit(main())`, with an error of the given types (ConfigError and CheckpointError are
    ValueErrors) printed as `error: ...` and exit status 2 instead of a traceback."""
    try:
        sys.exit(main())
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def pyplot(path: str):
    """matplotlib.pyplot on the Agg backend, or None (with a note that `path` is not drawn) where
    matplotlib is not installed (a bare GPU image: the JSON is the result, the plot a view of it)."""
    try:
        import matplotlib
    except ImportError:
        print(f"matplotlib not installed: {path} not drawn", file=sys.stderr)
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt

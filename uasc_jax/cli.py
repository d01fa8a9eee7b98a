"""What the command-line entry points (`train/`, `eval/`) share: the error exit and optional plots."""

from __future__ import annotations

import sys


def run(main, errors=(ValueError,)) -> None:
    """`sys.exit(main())`, with an error of the given types (ConfigError and CheckpointError are
    ValueErrors) printed as `error: ...` and exit status 2 instead of a traceback."""
    commit()  # pinned at the start (see commit)
    try:
        sys.exit(main())
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def parser(prog: str, doc: str):
    """The ArgumentParser of an entry point: `python -m prog`, its module docstring's first paragraph
    as the description and the whole docstring as the epilog of `--help`."""
    import argparse

    return argparse.ArgumentParser(prog=f"python -m {prog}", description=doc.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter, epilog=doc)


def summary_errorbars(summaries):
    """(y, yerr) for matplotlib's errorbar from interval summaries [{"mean", "ci": [low, high]}] (`stats.summary`):
    nan where a mean is missing, no bar where an interval is."""
    import numpy as np

    nan = float("nan")
    y = np.array([nan if v["mean"] is None else v["mean"] for v in summaries], float)
    lo = np.array([nan if v["ci"][0] is None else v["ci"][0] for v in summaries], float)
    hi = np.array([nan if v["ci"][1] is None else v["ci"][1] for v in summaries], float)
    return y, np.nan_to_num(np.maximum([y - lo, hi - y], 0.0))


def save_figure(plt, fig, path: str, dpi: int = 90) -> None:
    """tight_layout, save to path, close."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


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


def trials_per_scenario(value, backend: str, cpu: int, gpu: int) -> int:
    """A `--trials-per-scenario` value: a positive integer, or "auto": `cpu` on a CPU backend, `gpu` on an
    accelerator (backend: `jax.default_backend()`); errors name the flag and the value."""
    if str(value).strip().lower() == "auto":
        return cpu if backend == "cpu" else gpu
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"--trials-per-scenario {value!r}: expected a positive integer or 'auto'") from None
    if n < 1:
        raise ValueError(f"--trials-per-scenario {n} must be >= 1")
    return n


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1 (the error names the value)."""
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def run_child(argv: list[str], timeout_s: float | None = None, cwd: str | None = None):
    """Runs `python ARGV` in a fresh process (a measurement that must not share this one's caches):
    (its last stdout line parsed as JSON, or None if it failed; wall seconds; "" or "(exit N):" and its
    stderr's tail)."""
    import json
    import subprocess
    import sys
    import time

    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=cwd, timeout=timeout_s)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        return None, wall, f"(exit {p.returncode}):\n{p.stderr[-2000:]}"
    return json.loads(p.stdout.strip().splitlines()[-1]), wall, ""


def child_json(argv: list[str], what: str, cwd: str | None = None) -> dict:
    """`run_child`'s JSON; a failed child raises SystemExit naming `what` with its exit status and stderr's tail."""
    out, _, err = run_child(argv, cwd=cwd)
    if out is None:
        raise SystemExit(f"{what} failed {err}")
    return out


def write_json(path: str, obj) -> None:
    """Writes obj as JSON atomically (a temporary file, then a rename: never a half-written result)."""
    import json
    import os

    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def write_npz(path: str, arrays: dict) -> None:
    """Writes arrays into a compressed .npz atomically (a temporary file, then a rename), as write_json."""
    import os

    import numpy as np

    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def recorded_path(path: str) -> str:
    """`path` as a result file records it: relative to the repository root when it lies inside it (a path
    another clone of the repository also has), else absolute."""
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    full = os.path.abspath(path)
    return os.path.relpath(full, root) if os.path.commonpath([full, root]) == root else full


_COMMIT: list = []  # HEAD as first read by this process


def commit() -> str | None:
    """The checkout's short commit hash when this process first asked, or None outside a git checkout.
    Entry points ask at their start (`run`, `cache.enable_compilation_cache`), so a result written after
    an hour records the code that ran, not a commit made meanwhile. UASC_COMMIT overrides it (a GPU machine's
    copy of the working tree can carry another .git than the checkout's: put UASC_COMMIT=<the sending
    checkout's commit> in the command, as `scripts/gpu_suite.sh` says)."""
    import os
    import subprocess

    if not _COMMIT and os.environ.get("UASC_COMMIT"):  # a copy of the tree whose .git is not the checkout's
        _COMMIT.append(os.environ["UASC_COMMIT"])
    if not _COMMIT:
        try:
            head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                  cwd=os.path.dirname(os.path.abspath(__file__)), timeout=10).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            head = None
        _COMMIT.append(head)
    return _COMMIT[0]


def matmul_precision() -> str:
    """JAX's default precision of float32 dots in this process (`uasc_jax` sets `highest`, see its __init__)."""
    import jax

    return str(jax.config.jax_default_matmul_precision or "default")


def meta(argv, seed=None, wall_s=None, command: str | None = None, **extra) -> dict:
    """Run metadata for every output JSON: command ("python -m " + argv, or `command` for a script),
    seed, commit, date, machine, device, wall time (s)."""
    import datetime
    import os
    import platform

    import jax

    dev = jax.devices()[0]
    return {"command": command or "python -m " + " ".join(argv), "seed": seed, "commit": commit(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": {"host": platform.node(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
                        "jax_device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
                        "matmul_precision": matmul_precision()},
            "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
            "wall_s": None if wall_s is None else round(float(wall_s), 1), **extra}


class Progress:
    """A progress bar (tqdm where installed, else a line per update on stderr)."""

    def __init__(self, total: int, desc: str, unit: str = "chunk"):
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr)
        except ImportError:
            self.bar = None
        self.total, self.desc = total, desc

    def update(self, done: int, label: str = "", total: int | None = None) -> None:
        """Shows `done` of the total (`total`: a new total, for work whose size is known only once it runs)."""
        if total is not None:
            self.total = total
            if self.bar is not None:
                self.bar.total = total
        if self.bar is not None:
            self.bar.n = done
            self.bar.set_postfix_str(label, refresh=False)
            self.bar.refresh()
        else:
            print(f"{self.desc}: {done}/{self.total} {label}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

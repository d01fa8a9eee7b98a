"""Merges the benchmark.json files of several `eval.benchmark` calls into one (a GPU session's device time
comes in calls of at most ten minutes, so one size or part per call).

    python scripts/merge_benchmarks.py --out eval/results/benchmark_h100.json A.json B.json ... \
        [--table2 T.json ...] [--extra-profile P.json ...] [--note TEXT]

Per-size dicts (`bare`, `closed_loop`, `ratio`, `compile_s`) are united; a size in two inputs is refused.
Scalars (`mem_per_env_bytes`, its breakdown, `cpu_mujoco_steps_per_s`, `profile`) come from the input with
the largest timed size; `table2_wall_s` and `intent_train_s` from the input that has them. `--table2` adds a
`--table2-child` output (a `gpu_suite.sh targets` or `coldstart` run) under `table2_child`; `--extra-profile`
adds another input's profile under `profile_<envs>`. Every input's command, commit, date, device and
precision are kept under `sources`; inputs of different commits or precisions are refused. `meta` holds the
merge's own command line, the inputs' commit, date and device, and every input's command (`inputs`: file, role,
command; an input's own `meta` is read first, its top-level keys otherwise), so eval/results/'s provenance check
(tests/test_results_meta.py) holds after a rerun; an input's `meta` is not copied into `table2_child`."""

from __future__ import annotations

import argparse
import json
import shlex
import sys

PER_SIZE = ("bare", "compile_s")
PER_LOOP_SIZE = ("closed_loop", "ratio")
LARGEST = ("mem_per_env_bytes", "mem_breakdown_per_env_bytes", "mem_per_env_source", "cpu_mujoco_steps_per_s",
           "cpu_threads", "profile")


def _load(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: not a readable benchmark.json ({e})") from None


def _prov(d: dict, key: str):
    """An input's provenance field: its `meta`'s if it has one, else its top-level key."""
    meta = d.get("meta") if isinstance(d.get("meta"), dict) else {}
    return meta.get(key, d.get(key))


def _input(path: str, d: dict, role: str) -> dict:
    row = {"file": path, "role": role, "command": _prov(d, "command")}
    if isinstance(d.get("meta"), dict) and d["meta"].get("meta_reconstructed"):
        row["input_meta_reconstructed"] = True
    return row


def merge(docs: dict[str, dict]) -> dict:
    """docs: {path: benchmark.json}; the merged benchmark.json (see the module docstring)."""
    for key in ("commit", "matmul_precision"):
        vals = {d.get(key) for d in docs.values()}
        if len(vals) > 1:
            raise SystemExit(f"inputs differ in {key}: {sorted(map(str, vals))}")
    out: dict = {k: {} for k in PER_SIZE + PER_LOOP_SIZE}
    owner: dict = {}
    for path, d in docs.items():
        for k in PER_SIZE:
            for size, v in d.get(k, {}).items():
                if size in out[k]:
                    raise SystemExit(f"{k} at {size} envs is in {owner[k, size]} and {path}")
                out[k][size], owner[k, size] = v, path
        for k in PER_LOOP_SIZE:
            for loop, per in d.get(k, {}).items():
                out[k].setdefault(loop, {}).update(per)
    timed = [(max(map(int, d["bare"])), p) for p, d in docs.items() if d.get("bare")]
    base = docs[max(timed)[1]] if timed else next(iter(docs.values()))
    for k in LARGEST:
        if k in base:
            out[k] = base[k]
    for d in docs.values():
        for k in ("table2_wall_s", "intent_train_s", "intent_train_command"):
            if k in d:
                out[k] = d[k]
    for k in ("device", "commit", "matmul_precision", "date", "scene", "physics_steps_per_env", "solver_iterations",
              "ls_iterations", "max_contact_points", "cone", "implicit_damping", "contacts", "fast_compile"):
        if k in base:
            out[k] = base[k]
    out["command"] = "python scripts/merge_benchmarks.py (the inputs' commands under sources)"
    out["sources"] = [{"file": p, **{k: d.get(k) for k in ("command", "commit", "date", "device", "matmul_precision")},
                       "sizes": sorted(d.get("bare", {}), key=int)} for p, d in docs.items()]
    out["meta"] = {"command": "python scripts/merge_benchmarks.py " + shlex.join(docs),
                   **{k: _prov(base, k) for k in ("commit", "date", "device", "matmul_precision")},
                   "inputs": [_input(p, d, "benchmark") for p, d in docs.items()]}
    return {k: v for k, v in out.items() if v != {}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("inputs", nargs="+", help="benchmark.json files of eval.benchmark calls")
    ap.add_argument("--out", required=True, help="merged benchmark.json to write")
    ap.add_argument("--table2", action="extend", nargs="+", default=[], metavar="JSON",
                    help="a --table2-child output (gpu_suite.sh targets/coldstart) to keep under table2_child")
    ap.add_argument("--extra-profile", action="extend", nargs="+", default=[], metavar="JSON",
                    help="a benchmark.json whose profile is kept under profile_<envs>")
    ap.add_argument("--note", default=None, help="a line kept under note (e.g. which calls shared a machine)")
    a = ap.parse_args(argv)
    out = merge({p: _load(p) for p in a.inputs})
    meta = out.pop("meta")
    meta["command"] = "python scripts/merge_benchmarks.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    if a.note:
        out["note"] = a.note
    for p in a.extra_profile:
        doc = _load(p)
        prof = doc.get("profile")
        if not prof:
            raise SystemExit(f"{p}: has no profile")
        out[f"profile_{prof['envs']}"] = {**prof, "file": p}
        meta["inputs"].append(_input(p, doc, "extra_profile"))
    if a.table2:
        children = [(p, _load(p)) for p in a.table2]
        out["table2_child"] = [{**{k: v for k, v in d.items() if k != "meta"}, "file": p} for p, d in children]
        meta["inputs"] += [_input(p, d, "table2_child") for p, d in children]
    out["meta"] = meta
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {a.out}: sizes {sorted(out.get('bare', {}), key=int)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

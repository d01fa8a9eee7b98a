"""Where the Table II protocol's program is big: StableHLO op counts of its init and chunk by source.

Traces `protocol.make_chunk_fns` for one forward trial of Ours (the program does not depend on the batch
size) and counts the StableHLO ops of each function by the file (and, for the chunk, the line) of the
innermost frame each op was traced from; ops without a location (JAX's own, e.g. vmap's broadcasts) count as
'?'. A size probe for the compile time, not a timing: XLA's CSE folds repeated identical ops later.

    python scripts/protocol_hlo_ops.py [--top 25]
"""

from __future__ import annotations

import argparse
import collections
import re
import time


def _file_line(locs: dict, tag: str, depth: int = 0) -> str:
    """'path:line' of a #locN alias (following nested aliases), '?' if none names a Python file."""
    v = locs.get(tag, "")
    m = re.search(r'"([^"]+\.py)":(\d+)', v)
    if m:
        path = re.sub(r".*site-packages/", "", m.group(1))
        return re.sub(r".*?/(uasc_jax|eval|train|scripts|tests)/", r"\1/", path) + ":" + m.group(2)
    m = re.search(r"(#loc\d+)", v)
    return _file_line(locs, m.group(1), depth + 1) if m and depth < 20 else "?"


def op_counts(lowered) -> tuple[int, collections.Counter, collections.Counter]:
    """(ops, {file: ops}, {file:line: ops}) of a jax Lowered's StableHLO."""
    text = lowered.compiler_ir("stablehlo").operation.get_asm(enable_debug_info=True)
    locs = dict(re.findall(r"^(#loc\d+) = loc\((.*)\)$", text, re.M))
    files, lines, n = collections.Counter(), collections.Counter(), 0
    for line in text.splitlines():
        if "= stablehlo." in line or line.strip().startswith("stablehlo."):
            n += 1
            m = re.search(r"loc\((#loc\d+)\)\s*$", line)
            where = _file_line(locs, m.group(1)) if m else "?"
            lines[where] += 1
            f = where.rsplit(":", 1)[0]
            files["/".join(f.split("/")[:3])] += 1
    return n, files, lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--top", type=int, default=25, help="rows of each table (default %(default)s)")
    args = ap.parse_args(argv)

    import uasc_jax  # noqa: F401  (the package's precision setting)
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models import checkpoint as ck

    env = sc.course_env(protocol.CHUNK_S)
    ts = sc.trial_set(["forward"], 1, protocol.operator_set("heldout"), 0)
    params = sh.stack_params([protocol._entry_params("Ours", ck.load_default("full"), None, None)])
    m_b, axes = sc.course_model(env, ts)
    init, chunk = protocol.make_chunk_fns(env, sh.SharedController(env, "full"), axes,
                                          int(round(protocol.CHUNK_S * env.cfg.rates.map_hz)))
    t = time.perf_counter()
    li = init.lower(params, m_b, *sc.trial_inputs(ts))
    t_init = time.perf_counter() - t
    t = time.perf_counter()
    lc = chunk.lower(params, m_b, *li.out_info)
    t_chunk = time.perf_counter() - t
    for name, low, secs in (("init", li, t_init), ("chunk", lc, t_chunk)):
        n, files, lines = op_counts(low)
        print(f"{name}: {n} StableHLO ops (traced in {secs:.1f} s)")
        for k, v in files.most_common(args.top):
            print(f"  {v:7d}  {k}")
        if name == "chunk":
            print("chunk by line:")
            for k, v in lines.most_common(args.top):
                print(f"  {v:7d}  {k}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

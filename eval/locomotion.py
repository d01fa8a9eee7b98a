"""Benchmark of the locomotion layer alone: velocity tracking per terrain, terrain-aware vs nominal
footholds on the same seeds and commands. Writes DIR/locomotion.json."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from uasc_jax.cache import enable_compilation_cache
from uasc_jax.config import PULL_DIRS, TERRAINS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.locomotion", description=__doc__)
    ap.add_argument("--out", default="out/locomotion", help="output directory (default: %(default)s)")
    ap.add_argument("--envs", type=int, default=8, help="environments per terrain (default: %(default)s)")
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds (default: %(default)s)")
    ap.add_argument("--terrain", default="all", help=f"one of {list(TERRAINS)}, a comma-separated list of them, or 'all'")
    ap.add_argument("--pull", type=float, default=0.0,
                    help="handle pull (N), starting at min(2 s, --seconds / 2) into the run (default 0: none)")
    ap.add_argument("--pull-dir", default="lateral", choices=PULL_DIRS,
                    help="pull direction in the base frame: lateral (+y), forward (+x), backward (-x) or random "
                         "(drawn per env) (default: %(default)s)")
    ap.add_argument("--pull-s", type=float, default=0.5, help="pull duration (s, default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    enable_compilation_cache()
    from uasc_jax.loco_eval import evaluate

    terrains = TERRAINS if args.terrain == "all" else tuple(args.terrain.split(","))
    bad = [t for t in terrains if t not in TERRAINS]
    if bad:
        ap.error(f"--terrain {bad[0]!r} is not allowed: expected one of {list(TERRAINS)}, a comma list, or 'all'")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    print(f"locomotion: {len(terrains)} terrain(s) x {args.envs} envs x {args.seconds} s, both foothold modes",
          file=sys.stderr)
    if args.pull < 0 or args.pull_s <= 0:
        ap.error(f"--pull {args.pull} / --pull-s {args.pull_s}: expected a force >= 0 and a duration > 0")
    res = evaluate(terrains, args.envs, args.seconds, args.seed, args.pull, pull_dir=args.pull_dir,
                   pull_s=args.pull_s, progress=lambda m: print(f"  done: {m} ({time.time() - t0:.0f} s)", file=sys.stderr))
    from uasc_jax.cli import meta, write_json

    doc = dict(res)
    doc["units"] = {"falls": "envs", "v_err": "m/s", "w_err": "rad/s", "slip_rate": "slipped / support phases",
                    "m_stab_cm": "cm"}
    doc["meta"] = meta(["eval.locomotion"] + list(sys.argv[1:] if argv is None else argv), seed=args.seed,
                       wall_s=time.time() - t0, pull_n=args.pull, pull_dir=args.pull_dir, pull_s=args.pull_s)
    write_json(str(out / "locomotion.json"), doc)
    print(f"{'terrain':12s} {'mode':14s} {'falls':>5s} {'v_err':>6s} {'w_err':>6s} {'slip':>6s} {'m_stab':>7s}")
    for t, modes in res.items():
        for mode, r in modes.items():
            print(f"{t:12s} {mode:14s} {r['falls']:>3d}/{r['envs']:<2d}{r['v_err']:6.3f} {r['w_err']:6.3f} "
                  f"{r['slip_rate']:6.3f} {r['m_stab_cm']:6.2f}cm")
    print(f"wrote {out / 'locomotion.json'} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

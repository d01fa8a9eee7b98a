"""eval/results/ carries its provenance: every JSON has a top-level `meta` (command, commit, date), every file is
named in eval/results/README.md, scripts/merge_benchmarks.py writes a `meta` so a rerun keeps it, and no result or
shipped model records a path of the machine that wrote it."""

import json
import os
import re
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "eval", "results")
README = os.path.join(RESULTS, "README.md")
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import merge_benchmarks as mb  # noqa: E402


def _files():
    """Every file under eval/results/ (relative, '/'-separated), README.md itself excepted."""
    out = []
    for d, dirs, names in os.walk(RESULTS):
        dirs[:] = sorted(x for x in dirs if x != "__pycache__")
        for n in sorted(names):
            rel = os.path.relpath(os.path.join(d, n), RESULTS).replace(os.sep, "/")
            if rel != "README.md":
                out.append(rel)
    return out


JSONS = [f for f in _files() if f.endswith(".json")]


def test_there_are_results():
    assert len(JSONS) > 10


@pytest.mark.parametrize("rel", JSONS)
def test_every_json_has_meta_with_command_commit_and_date(rel):
    with open(os.path.join(RESULTS, rel)) as f:
        doc = json.load(f)
    assert isinstance(doc, dict), f"{rel}: top level is {type(doc).__name__}, not an object"
    meta = doc.get("meta")
    assert isinstance(meta, dict), f"{rel}: no top-level meta object"
    for key in ("command", "commit", "date"):
        assert isinstance(meta.get(key), str) and meta[key].strip(), f"{rel}: meta.{key} missing or empty"
    if meta.get("meta_reconstructed"):
        assert isinstance(meta.get("source"), str) and meta["source"].strip(), \
            f"{rel}: a reconstructed meta must say where it came from (meta.source)"


def test_every_file_is_named_in_the_results_readme():
    """A file is named by its path relative to eval/results/ in backticks, or by a folder above it (`dir/`)."""
    with open(README) as f:
        text = f.read()
    missing = []
    for rel in _files():
        parts = rel.split("/")
        folders = ["/".join(parts[:i]) + "/" for i in range(1, len(parts))]
        if not any(f"`{name}`" in text for name in [rel] + folders):
            missing.append(rel)
    assert not missing, f"not named in eval/results/README.md: {missing}"


def test_merge_writes_meta_with_the_inputs_commands(tmp_path):
    base = {"commit": "abc1234", "matmul_precision": "highest", "date": "2026-12-22", "device": "NVIDIA H100"}
    a = tmp_path / "a.json"
    a.write_text(json.dumps({**base, "bare": {"16384": 3e6}, "command": "bench 16384",
                             "profile": {"envs": 16384, "kernels_per_step": 600}}))
    p = tmp_path / "p.json"
    p.write_text(json.dumps({**base, "bare": {"768": 8e5}, "command": "bench 768",
                             "profile": {"envs": 768, "kernels_per_step": 499}}))
    t = tmp_path / "t.json"  # a --table2-child output: provenance only in its (reconstructed) meta
    t.write_text(json.dumps({"walls_s": [69.0], "commit": "abc1234",
                             "meta": {"command": "child 30", "commit": "abc1234", "date": "2026-12-22",
                                      "meta_reconstructed": True, "source": "s"}}))
    out = tmp_path / "out.json"
    assert mb.main([str(a), "--out", str(out), "--extra-profile", str(p), "--table2", str(t)]) == 0
    d = json.loads(out.read_text())
    m = d["meta"]
    assert m["command"].startswith("python scripts/merge_benchmarks.py ") and str(a) in m["command"]
    assert (m["commit"], m["date"], m["device"]) == ("abc1234", "2026-12-22", "NVIDIA H100")
    assert [(i["role"], i["command"]) for i in m["inputs"]] == [
        ("benchmark", "bench 16384"), ("extra_profile", "bench 768"), ("table2_child", "child 30")]
    assert m["inputs"][2]["input_meta_reconstructed"] is True
    assert "meta" not in d["table2_child"][0]  # the child's meta is summarised under meta.inputs, not copied


def _json_strings(node):
    if isinstance(node, str):
        yield node
    elif isinstance(node, dict):
        for v in node.values():
            yield from _json_strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _json_strings(v)


# an absolute path into some checkout of this repository (its top-level folders), e.g. /home/me/uasc/out/m
IN_A_CHECKOUT = re.compile(r"^/\S*/(out|uasc_jax|eval|train|assets|scripts)/")


def test_shipped_files_record_no_path_of_the_machine_that_wrote_them():
    """A result or a shipped model records a file of the repository by its path inside the repository
    (`cli.recorded_path`): an absolute path of the writer's checkout means nothing in another clone."""
    from uasc_jax.cli import recorded_path

    assert recorded_path(os.path.join(ROOT, "out", "x", "model")) == os.path.join("out", "x", "model")
    assert recorded_path(os.path.dirname(ROOT)) == os.path.dirname(ROOT)  # outside: absolute
    defaults = os.path.join(ROOT, "uasc_jax", "models", "defaults")
    paths = [os.path.join(RESULTS, r) for r in JSONS]
    paths += [os.path.join(d, n) for d, _, names in os.walk(defaults) for n in names if n.endswith(".json")]
    bad = []
    for p in paths:
        with open(p) as f:
            doc = json.load(f)
        bad += [(os.path.relpath(p, ROOT), s) for s in _json_strings(doc) if IN_A_CHECKOUT.match(s)]
    assert not bad, bad

"""Copy a trained, evaluated run into zoo/<row>: the files `danctl eval --run` needs and its
test500 result, with the machine's absolute paths made relative (data/<dataset>, runs/<run>).

    python scripts/zoo_add.py runs/A4__e2e__s0            # -> zoo/A4
    python scripts/zoo_add.py runs/A4__e2e__s1            # -> zoo/A4__s1 (another seed of the row)

Refuses a run without eval_test500/ over all 500 test envs, and an existing zoo/<row> unless
--replace is given (the old one is then removed only after the new one is complete). Then
rewrite what is built from zoo/ (tests check both):

    danctl table 'zoo/*' --csv benchmarks/results/zoo.csv
    danctl table 'zoo/*' --layout pairs --write README.md --block headline
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

ZOO = Path(__file__).resolve().parents[1] / "zoo"
FILES = ("config.json", "best.pt", "metrics.csv")
EVAL = ("episodes.csv", "summary.json")


def _relative(node, paths: dict[str, str]):
    """Every path in ``paths`` (relative or absolute) to its replacement, and every other absolute
    path in a JSON tree (an arch file, a vision run) to its file name."""
    if isinstance(node, dict):
        return {k: _relative(v, paths) for k, v in node.items()}
    if isinstance(node, list):
        return [_relative(v, paths) for v in node]
    if isinstance(node, str) and node in paths:
        return paths[node]
    if isinstance(node, str) and node.startswith("/"):
        return Path(node).name
    return node


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--row", help="zoo folder name (default: the run's arch id, <id>__s<seed> for a seed other than 0)")
    ap.add_argument("--replace", action="store_true", help="replace an existing zoo/<row>")
    a = ap.parse_args(argv)
    cfg = json.loads((a.run / "config.json").read_text())
    summary = json.loads((a.run / "eval_test500" / "summary.json").read_text())
    if summary.get("split") != "test500" or summary.get("scale", {}).get("eval_envs") != 500:
        sys.exit(f"zoo_add: error: {a.run}/eval_test500 is not an evaluation on all 500 test envs")
    seed = cfg["config"].get("seed", 0)
    row = a.row or (cfg["spec"]["id"] if seed == 0 else f"{cfg['spec']['id']}__s{seed}")
    dest = ZOO / row
    if dest.exists() and not a.replace:
        sys.exit(f"zoo_add: error: {dest} exists (pass --replace)")
    ZOO.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{row}.", dir=ZOO))
    try:
        for f in FILES:
            shutil.copyfile(a.run / f, tmp / f)
        (tmp / "eval_test500").mkdir()
        for f in EVAL:
            shutil.copyfile(a.run / "eval_test500" / f, tmp / "eval_test500" / f)
        # the run under its default name, however its directory was spelled
        run = f"runs/{cfg.get('derived', {}).get('run_name') or Path(cfg['config']['out']).name}"
        # the dataset and the run as given (relative or absolute) and as resolved in the record
        data = f"data/{Path(cfg['config']['data']).name}"
        cfg = _relative(cfg, {cfg["config"]["data"]: data, cfg.get("data", {}).get("path"): data,
                              cfg["config"]["out"]: run, cfg.get("derived", {}).get("out"): run})
        (tmp / "config.json").write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
        summary["run"] = run
        (tmp / "eval_test500" / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        if dest.exists():
            shutil.rmtree(dest)
        tmp.rename(dest)
        dest.chmod(0o755)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    size = sum(p.stat().st_size for p in dest.rglob("*") if p.is_file())
    print(f"wrote {dest.relative_to(ZOO.parent)}: {size / 1024:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

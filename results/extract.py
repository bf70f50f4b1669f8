#!/usr/bin/env python3
"""One headline line (JSON) per finished run directory, for results/*.jsonl.

    python3 results/extract.py --commit 2454786 --machine "AMD EPYC (Zen 3, family 25 model 1), 2 vCPU" \
        runs/point-nav-seed20 runs/point-nav-seed21 >> results/headline.jsonl

Reads RUN_DIR/summary.json, RUN_DIR/config.toml and, when the run has them,
RUN_DIR/baselines/summary.json. results/README.md documents the fields.
"""
import argparse, json, pathlib, sys, tomllib


def counts(ev):
    return {k: ev[k] for k in ("episodes", "violation_episodes", "success_episodes")}


def line(run, commit, machine, baselines_commit=None):
    s = json.loads((run / "summary.json").read_text())
    if not s.get("completed"):
        sys.exit(f"{run}: the run did not complete")
    cfg = tomllib.loads((run / "config.toml").read_text())
    out = {
        "env": s["env"],
        "seed": cfg["seed"],
        "eval_seed": cfg["eval"]["seed"],
        "commit": commit,
        "machine": machine,
        "transport": cfg["transport"],
        "wall_seconds": round(s["wall_seconds"], 1),
        "zero_shot_eval": counts(s["zero_shot_eval"]),
        "final_eval": counts(s["final_eval"]),
    }
    b = run / "baselines" / "summary.json"
    if b.is_file():
        out["baselines"] = [dict(name=x["name"], **counts(x["eval"])) for x in json.loads(b.read_text())]
        if baselines_commit and baselines_commit != commit:
            out["baselines_commit"] = baselines_commit
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--commit", required=True)
    p.add_argument("--machine", required=True)
    p.add_argument("--baselines-commit", help="the commit the baselines ran at, when not --commit")
    p.add_argument("runs", nargs="+", type=pathlib.Path)
    a = p.parse_args()
    for r in a.runs:
        print(json.dumps(line(r, a.commit, a.machine, a.baselines_commit), ensure_ascii=False))

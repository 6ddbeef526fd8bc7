"""Tune the runtime's matching settings (``MatchingConfig``) of a trained model on val, running its graph once.

    python -m m23d.bench.tune_matching --model model.onnx --val datasets/synth-v1/metadata/val.pkl --every 6 \\
        --set coarse_topk=2,3,5 --set fine_topk=1,2 --set pnp_reprojection_px=4,8 --out tune.json

The graph's outputs depend only on the image and the cloud, not on the matching settings, so
they are computed once per pair (first pass) and re-used for every combination of the ``--set``
values (the full grid). Each combination is scored with the published metrics
(``m23d_infer.evaluate``) and the table is sorted by RR, then IR. Tune on val, report on test.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import sys
import time

from m23d.bench.report import check_writable, text_table, write_results
from m23d_infer.config import parse_matching_settings


class _CachedGraph:
    """Wraps a MatcherGraph: the outputs of each distinct input are computed once."""

    def __init__(self, graph) -> None:
        self.graph, self.info, self.cache = graph, graph.info, {}

    def run(self, inputs):
        h = hashlib.sha1()
        for name in sorted(inputs):
            h.update(name.encode())
            h.update(inputs[name].tobytes())
        key = h.hexdigest()
        if key not in self.cache:
            self.cache[key] = self.graph.run(inputs)
        return self.cache[key]


def run(args) -> dict:
    from m23d_infer import Registrar
    from m23d_infer.evaluate import evaluate

    grid = parse_matching_settings(args.set)
    reg = Registrar(args.model, num_threads=args.threads, cloud_cache=0)  # the graph's whole outputs are kept
    reg.graph = _CachedGraph(reg.graph)
    base = reg.config
    names = list(grid)
    rows = []
    combos = list(itertools.product(*(grid[n] for n in names))) or [()]
    for i, values in enumerate(combos):
        setting = dict(zip(names, values))
        reg.config = base.with_matching(**setting)
        t0 = time.perf_counter()
        report = evaluate(args.val, reg, every=args.every, limit=args.limit, progress=(i == 0))
        rows.append(
            {
                "setting": setting,
                "mean": report.mean.to_dict(),
                "seconds": time.perf_counter() - t0,
                "correspondences": sum(p.num_correspondences for p in report.pairs) / max(len(report.pairs), 1),
            }
        )
        print(
            f"[tune] {i + 1}/{len(combos)} {setting}: RR {100 * report.mean.rr:.1f} IR {100 * report.mean.ir:.1f}",
            file=sys.stderr,
            flush=True,
        )
    rows.sort(key=lambda r: (-r["mean"]["rr"], -r["mean"]["ir"]))
    return {
        "model": str(args.model),
        "val": str(args.val),
        "every": args.every,
        "limit": args.limit,
        "model_matching": dataclasses.asdict(base.matching),
        "results": rows,
    }


def format_table(results: dict) -> str:
    names = list(results["results"][0]["setting"]) if results["results"] else []
    head = names + ["corr", "IR %", "FMR %", "RR %", "RRE deg", "RTE m"]
    body = []
    for r in results["results"]:
        m = r["mean"]
        body.append(
            [str(r["setting"][n]) for n in names]
            + [
                f"{r['correspondences']:.0f}",
                f"{100 * m['ir']:.1f}",
                f"{100 * m['fmr']:.1f}",
                f"{100 * m['rr']:.1f}",
                f"{m['rre_deg']:.2f}",
                f"{m['rte_m']:.3f}",
            ]
        )
    return text_table(head, body)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True)
    p.add_argument("--val", required=True, help="metadata pickle (tune on val, never on test)")
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=v1,v2", help="MatchingConfig values to try")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default="tune_matching.json")
    args = p.parse_args(argv)
    check_writable(args.out)
    results = run(args)
    write_results(results, args.out, format_table(results))


if __name__ == "__main__":
    main()
